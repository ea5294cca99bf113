"""Bad candidates: a clear error for a wrong shape; NaN / inf / divergent plans score 0 with a reason."""

import numpy as np
import pytest

from r2se.sim.rollout import PlanError
from r2se.sim.scorer import MetricCache
from tests.conftest import load_parity, PARITY_FILES

SCENE, CASES = load_parity(PARITY_FILES[0])


@pytest.mark.parametrize("shape", [(8, 2), (3, 7, 3), (2, 8, 3, 1), (0,)])
def test_wrong_shape_is_an_error(shape):
    with pytest.raises(PlanError, match=r"\[M, 8, 3\]"):
        MetricCache(SCENE).score(np.zeros(shape))


def test_non_finite_candidates_score_zero_with_reason():
    plans = np.array([c["poses"] for c in CASES[:4]])
    bad = plans.copy()
    bad[1, 3, 0] = np.nan
    bad[2, 0, 2] = np.inf
    bad[3, 5, 1] = 1e300  # finite, but the simulation overflows
    cache = MetricCache(SCENE)
    good = cache.score(plans)
    t = cache.score(bad)
    assert t.reason[:3] == ["", "non_finite_pose", "non_finite_pose"]
    assert t.reason[3] == "implausible_pose"  # 1e300 m in 4 s: rejected before it can overflow the simulation
    for i in (1, 2):
        assert all(getattr(t, k)[i] == 0.0 for k in ("NC", "DAC", "TTC", "EP", "C", "PDMS"))
    assert t.PDMS[0] == good.PDMS[0]  # the valid candidate is unaffected
    assert np.all(np.isfinite(t.PDMS))


def test_single_plan_shape_accepted():
    t = MetricCache(SCENE).score(np.array(CASES[0]["poses"]))
    assert len(t) == 1


def test_empty_candidates_are_an_error():
    with pytest.raises(PlanError, match="no candidates"):
        MetricCache(SCENE).score(np.zeros((0, 8, 3)))


def test_chunked_scoring_equals_one_block():
    """Scoring in chunks (bounded memory) gives the same numbers as one block (to float rounding: the
    vectorised kernels may sum in another order for another block size), reasons included."""
    plans = np.array([c["poses"] for c in CASES])
    plans = np.concatenate([plans, plans[:3] * 1.1])
    plans[2, 4, 0] = np.nan
    plans[5, 1, 1] = 5e3  # implausible
    cache = MetricCache(SCENE)
    one, many = cache.score(plans, chunk=len(plans)), cache.score(plans, chunk=3)
    for k in ("NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS"):
        np.testing.assert_allclose(getattr(one, k), getattr(many, k), rtol=0, atol=1e-12)
    assert one.reason == many.reason and one.reason[2] == "non_finite_pose" and one.reason[5] == "implausible_pose"
