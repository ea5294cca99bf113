import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from r2se.data.geometry import absolute_to_relative, box_corners, relative_to_absolute, wrap_angle

coord = st.floats(-1e4, 1e4)
ang = st.floats(-10, 10)


@settings(max_examples=100)
@given(coord, coord, ang, st.lists(st.tuples(coord, coord, ang), min_size=1, max_size=5))
def test_se2_round_trip(x, y, h, rel):
    origin = np.array([x, y, h])
    rel = np.array(rel)
    back = absolute_to_relative(origin, relative_to_absolute(origin, rel))
    np.testing.assert_allclose(back[:, :2], rel[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(back[:, 2] - rel[:, 2]), 0.0, atol=1e-9)


def test_box_corners_by_hand():
    # box at (1, 2) heading 90 deg, half-length 2, half-width 1: FL = (0, 4), RL = (0, 0), RR = (2, 0), FR = (2, 4)
    c = box_corners(np.array(1.0), np.array(2.0), np.array(np.pi / 2), 2.0, 1.0)
    np.testing.assert_allclose(c, [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)


def test_relative_to_absolute_by_hand():
    out = relative_to_absolute(np.array([10.0, 0.0, np.pi / 2]), np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(out, [[10.0, 1.0, np.pi / 2]], atol=1e-12)
