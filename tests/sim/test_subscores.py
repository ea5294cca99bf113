"""Hand-computed cases for every sub-score and for the aggregation."""

import numpy as np
import pytest
from scipy.signal import savgol_filter

from r2se.sim.pdms import aggregate, ep_against_reference, normalized_progress
from r2se.sim.scorer import MetricCache
from r2se.sim.subscores import _savgol, project_on_polyline
from tests.scenes import agent, road_scene, straight_plan


def score(scene, *plans):
    return MetricCache(scene).score(np.array(plans))


def test_free_road_constant_speed_is_perfect():
    # 10 m/s for 4 s = 40 m, exactly the reference: NC = DAC = TTC = C = EP = 1.
    t = score(road_scene(), straight_plan(10.0))
    assert (t.NC[0], t.DAC[0], t.TTC[0], t.C[0], t.EP[0], t.PDMS[0]) == (1, 1, 1, 1, 1, 1)
    assert t.raw_progress_m[0] == pytest.approx(40.0, abs=1e-9)


def test_head_on_collision_is_at_fault():
    # An oncoming car in the ego lane, 60 m ahead at 10 m/s: the gap closes at 20 m/s and the
    # front bumpers meet at t ~ (60 - 2.4 - 4.049) / 20 = 2.7 s; NC = 0 (vehicle), TTC = 0, PDMS = 0.
    oncoming = agent("oncoming", 60.0, 1.75, vx=-10.0, heading=np.pi)
    t = score(road_scene([oncoming]), straight_plan(10.0))
    assert t.NC[0] == 0.0 and t.TTC[0] == 0.0 and t.PDMS[0] == 0.0


def test_parked_car_ahead_is_at_fault():
    # A parked vehicle (speed 0) 25 m ahead in the ego lane: driving on at 10 m/s hits it -> NC 0.
    t = score(road_scene([agent("parked", 25.0, 1.75)]), straight_plan(10.0))
    assert t.NC[0] == 0.0 and t.PDMS[0] == 0.0


def test_cone_gives_half_nc_and_halved_ep():
    # A cone (static, not an agent) at x = 40 in the lane. The reference plan (8 m/s; simulated
    # from the ego's 10 m/s it covers ~34 m) stops short of it: clean, r_ref = p_ref. The candidate
    # (10 m/s, 40 m) hits it: at-fault collision with a non-agent -> NC = 0.5; v1.1 multiplies the
    # raw progress by NC, so EP = 0.5 * 40 / p_ref (= 0.585 for p_ref = 34.19), TTC = 0 and
    # PDMS = 0.5 * (5 * 0 + 5 * EP + 2 * 1) / 12.
    cone = agent("cone", 40.0, 1.75, typ="traffic_cone", length=0.5, width=0.5)
    t = score(road_scene([cone], v0=10.0, reference_speed=8.0), straight_plan(10.0))
    assert t.NC[0] == 0.5
    assert t.TTC[0] == 0.0
    assert 32.0 < t.reference_raw_progress_m < 36.0
    assert t.EP[0] == pytest.approx(0.5 * 40.0 / t.reference_raw_progress_m)
    assert t.C[0] == 1.0
    assert t.PDMS[0] == pytest.approx(0.5 * (5 * 0 + 5 * t.EP[0] + 2 * 1) / 12)


def test_rear_end_by_follower_is_not_at_fault():
    # A faster follower (16 m/s) hits the ego (10 m/s) from behind: the object is behind (> 150 deg)
    # at the first overlap, so NC stays 1. NAVSIM's TTC compares the ego box moved 0.9 s ahead
    # with the object 0.9 s later but measures the angle from the *unmoved* rear axle: the
    # follower's centre is then already ahead of it (< 30 deg), so TTC = 0, as in NAVSIM.
    follower = agent("follower", -12.0, 1.75, vx=16.0)
    t = score(road_scene([follower]), straight_plan(10.0))
    assert t.NC[0] == 1.0 and t.TTC[0] == 0.0
    # a follower at the ego's speed never closes the gap: both stay 1
    t = score(road_scene([agent("follower", -12.0, 1.75, vx=10.0)]), straight_plan(10.0))
    assert t.NC[0] == 1.0 and t.TTC[0] == 1.0


def test_corner_off_the_road_fails_dac():
    # Drift 2 m to the right: the right corners (y = -1.1485 + 0.25 ...) leave the road (y < 0).
    t = score(road_scene(), straight_plan(10.0, lateral=-2.0))
    assert t.DAC[0] == 0.0 and t.PDMS[0] == 0.0 and t.EP[0] == 0.0


def test_stop_from_speed_fails_comfort():
    # "Stand still" from 8 m/s: the simulated decel peaks at about -5.5 m/s^2; the whole-horizon
    # quadratic fit of a_x leaves (-4.05, 2.40) -> C = 0. A gentle 1 m/s^2 brake stays comfortable.
    scene = road_scene(v0=8.0)
    t = score(scene, np.zeros((8, 3)), straight_plan(8.0, accel=-1.0))
    assert t.C[0] == 0.0
    assert t.C[1] == 1.0


def test_ep_5m_rule():
    # Reference and candidate both standing still (< 5 m progress): EP = 1 for a clean candidate.
    scene = road_scene(v0=0.0, reference_speed=0.0)
    t = score(scene, straight_plan(0.0, accel=0.5))  # 4 m in 4 s
    assert t.raw_progress_m[0] < 5.0
    assert t.EP[0] == 1.0


def test_reference_that_collides_is_masked():
    # The reference drives into a parked car (its NC = 0), so its progress is masked and a clean
    # slow candidate (2 m/s, 8 m) is normalised by itself: EP = 1.
    scene = road_scene([agent("parked", 30.0, 1.75)], v0=10.0, reference_speed=10.0)
    cache = MetricCache(scene)
    assert cache.reference_metrics["NC"] == 0.0
    t = cache.score(np.array([straight_plan(2.0)]))
    assert t.NC[0] == 1.0
    assert t.EP[0] == 1.0


def test_aggregation_by_hand():
    nc, dac, ttc, ep, c = (np.array(v, dtype=float) for v in ([1, 1, 0.5, 0], [1, 1, 1, 1], [1, 0, 1, 1],
                                                               [0.8, 1, 0.5, 1], [1, 1, 0, 1]))
    got = aggregate(nc, dac, ttc, ep, c)
    want = [(5 + 4 + 2) / 12, (0 + 5 + 2) / 12, 0.5 * (5 + 2.5 + 0) / 12, 0.0]
    np.testing.assert_allclose(got, want)


def test_progress_normalisation_by_hand():
    # group [reference 40 m clean, candidate 30 m clean, candidate 50 m collided]
    ep = normalized_progress(np.array([40.0, 30.0, 50.0]), np.array([1.0, 1.0, 0.0]))
    np.testing.assert_allclose(ep, [1.0, 0.75, 0.0])
    # all below 5 m: 1 where the multiplier is positive
    np.testing.assert_allclose(normalized_progress(np.array([3.0, 1.0]), np.array([1.0, 0.0])), [1.0, 0.0])
    # against the reference alone: a candidate beyond the reference gets 1
    np.testing.assert_allclose(ep_against_reference(np.array([30.0, 60.0]), np.array([1.0, 1.0]), 40.0, 1.0),
                               [0.75, 1.0])


@pytest.mark.parametrize("window,poly,deriv", [(41, 2, 0), (8, 2, 0), (41, 2, 1), (5, 2, 1), (5, 3, 2)])
def test_savgol_operator_equals_scipy(window, poly, deriv, rng):
    y = rng.normal(size=(7, 41))
    want = savgol_filter(y, window, poly, deriv=deriv, delta=0.1, axis=-1)
    np.testing.assert_allclose(_savgol(y, window, poly, deriv, 0.1), want, atol=1e-9)


def test_projection_equals_shapely(rng):
    import shapely

    for _ in range(5):
        line = np.cumsum(rng.normal(size=(60, 2)) * 3.0, axis=0)
        pts = rng.uniform(line.min(0) - 10, line.max(0) + 10, size=(300, 2))
        ls = shapely.LineString(line)
        want = shapely.line_locate_point(ls, shapely.points(pts))
        np.testing.assert_allclose(project_on_polyline(pts, line), want, atol=1e-9)
