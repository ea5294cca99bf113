"""benchmarks/policy_pool.py: the pooled policy's choice, by hand."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

from policy_pool import pooled_choice  # noqa: E402


def test_pooled_choice_hand_values():
    # scene 0: the generalist is sure of plan 0 (log 0.9 vs log 0.05), the specialist mildly prefers plan 1
    # scene 1: the generalist's top two are a near-tie, the specialist prefers plan 2
    gen = np.log([[0.90, 0.05, 0.05], [0.40, 0.38, 0.22]])
    spec = np.log([[0.30, 0.50, 0.20], [0.30, 0.10, 0.60]])
    assert pooled_choice(gen, spec, 0.0).tolist() == [0, 0]  # the generalist
    assert pooled_choice(gen, spec, 1.0).tolist() == [1, 2]  # the specialist
    # w = 0.5: scene 0: 0.5 (log .9 + log .3) = -0.654 > 0.5 (log .05 + log .5) = -1.845 -> plan 0
    #          scene 1: plan 0 -1.060, plan 1 -1.635, plan 2 -1.013 -> plan 2
    assert pooled_choice(gen, spec, 0.5).tolist() == [0, 2]
    with pytest.raises(ValueError, match="pool weight 1.5"):
        pooled_choice(gen, spec, 1.5)
