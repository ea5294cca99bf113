"""The vectorised scorer equals the plain loop-based one (shapely polygons, NAVSIM's loops)."""

import numpy as np
import pytest

from r2se.data.synthetic import plan_set, straight_road
from r2se.sim.plain import plain_scores
from r2se.sim.scorer import MetricCache
from tests.conftest import PARITY_FILES, load_parity

KEYS = ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS")


def compare(cache, plans):
    fast = cache.score(plans)
    plain = plain_scores(cache, plans)
    for k in KEYS:
        np.testing.assert_allclose(getattr(fast, k), [p[k] for p in plain], atol=1e-9, err_msg=k)


def test_dense_synthetic_scene_many_candidates():
    # 25k+ corner points: the grid path of the map layers is used
    scene = straight_road(seed=3, n_agents=24, extra_static=4)
    plans = plan_set(80, seed=5)
    cache = MetricCache(scene)
    big = np.concatenate([plans, plan_set(400, seed=6)])
    fast_big = cache.score(big)
    plain = plain_scores(cache, plans)
    for k in KEYS:
        np.testing.assert_allclose(getattr(fast_big, k)[:80], [p[k] for p in plain], atol=1e-9, err_msg=k)


@pytest.mark.parametrize("i", range(3))
def test_parity_scenes(i):
    scene, cases = load_parity(PARITY_FILES[i])
    compare(MetricCache(scene), np.array([c["poses"] for c in cases[::3]]))
