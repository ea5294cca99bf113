"""Property tests: invariance to the global frame, PDMS in [0, 1], zero multipliers give PDMS 0."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from r2se.data.synthetic import plan_set, straight_road
from r2se.sim.scorer import MetricCache
from tests.conftest import load_parity, PARITY_FILES
from tests.scenes import transform_scene

SCENE, CASES = load_parity(PARITY_FILES[2])  # the junction scene
PLANS = np.array([c["poses"] for c in CASES])
BASE = MetricCache(SCENE).score(PLANS)

SLOW = settings(max_examples=12, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


@SLOW
@given(st.floats(-np.pi, np.pi), st.floats(-5e3, 5e3), st.floats(-5e3, 5e3))
def test_rigid_transform_leaves_scores_unchanged(theta, tx, ty):
    moved = MetricCache(transform_scene(SCENE, theta, tx, ty)).score(PLANS)
    for k in ("NC", "DAC", "TTC", "C", "DDC"):
        np.testing.assert_array_equal(getattr(moved, k), getattr(BASE, k), err_msg=k)
    np.testing.assert_allclose(moved.EP, BASE.EP, atol=1e-6)
    np.testing.assert_allclose(moved.PDMS, BASE.PDMS, atol=1e-6)


@SLOW
@given(st.integers(0, 10_000), st.floats(0.0, 20.0))
def test_pdms_in_unit_interval_and_zero_multiplier_means_zero(seed, v0):
    scene = straight_road(seed=seed % 7, n_agents=12, ego_speed=v0)
    plans = plan_set(64, seed=seed, v0=v0)
    plans[::9] *= 3.0  # wild ones too
    t = MetricCache(scene).score(plans)
    assert np.all((t.PDMS >= 0) & (t.PDMS <= 1))
    for k in ("NC", "DAC", "TTC", "EP", "C", "DDC"):
        assert np.all((getattr(t, k) >= 0) & (getattr(t, k) <= 1)), k
    zero = (t.NC == 0) | (t.DAC == 0)
    assert np.all(t.PDMS[zero] == 0)
    assert np.all(t.EP[zero] == 0)


def test_candidate_scores_do_not_depend_on_siblings():
    # Reference normalisation (NAVSIM pdm_score): scoring a candidate alone or among others is equal.
    cache = MetricCache(SCENE)
    alone = np.array([cache.score(PLANS[i:i + 1]).PDMS[0] for i in range(0, len(PLANS), 7)])
    np.testing.assert_allclose(alone, BASE.PDMS[::7], atol=1e-12)


def test_batch_normalisation_is_against_the_best_candidate():
    from r2se.sim.subscores import ScorerConfig

    t = MetricCache(SCENE, ScorerConfig(ep_normalization="batch")).score(PLANS)
    r = BASE.raw_progress_m * BASE.NC * BASE.DAC
    best = max(r.max(), MetricCache(SCENE).reference_raw_progress_m)
    np.testing.assert_allclose(t.EP, r / best, atol=1e-12)
