"""Paired bootstrap and AUROC against hand-computed values."""

import numpy as np
import pytest

from r2se.eval.stats import (auroc, chance_to_resolve, design_se, detectable_effect, paired_bootstrap, routes_needed,
                             seeds_needed, variance_components)


def test_paired_bootstrap_constant_and_mean():
    r = paired_bootstrap(np.full((3, 50), 0.02))
    assert abs(r["mean"] - 0.02) < 1e-12 and abs(r["lo"] - 0.02) < 1e-12 and abs(r["hi"] - 0.02) < 1e-12
    assert r["n"] == 150
    d = np.array([[1.0, 0.0, 0.0, 0.0]])
    r = paired_bootstrap(d, n_boot=20000, seed=1)
    assert r["mean"] == 0.25 and r["lo"] == 0.0 and r["hi"] >= 0.5  # one of four scenes: CI spans 0 ... 0.5+


def test_paired_bootstrap_mask_counts_cells():
    d = np.array([[1.0, 3.0], [5.0, 7.0]])
    m = np.array([[True, False], [True, True]])
    assert paired_bootstrap(d, m)["mean"] == (1 + 5 + 7) / 3
    assert np.isnan(paired_bootstrap(d, np.zeros_like(m))["mean"])


def test_auroc_hand_values():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == 0.75  # the sklearn doc example
    assert auroc(np.array([1.0, 1.0]), np.array([1, 0])) == 0.5  # a tie counts 1/2
    assert np.isnan(auroc(np.array([1.0]), np.array([1])))


def test_paired_bootstrap_groups_resample_whole_logs():
    # two logs: log a has three scenes of +1, log b one scene of -1. The mean counts scenes: (3 - 1) / 4.
    d = np.array([[1.0, 1.0, 1.0, -1.0]])
    g = np.array(["a", "a", "a", "b"])
    r = paired_bootstrap(d, groups=g, n_boot=4000, seed=0)
    assert r["mean"] == 0.5 and r["n"] == 4
    # a resample draws two logs: {a, a} -> 1, {b, b} -> -1, {a, b} -> (3 - 1) / 4 = 0.5; nothing else
    assert r["lo"] == -1.0 and r["hi"] == 1.0
    by_scene = paired_bootstrap(d, n_boot=4000, seed=0)
    assert by_scene["lo"] > -1.0  # four independent scenes: all four drawn as log b has chance 1/256
    with pytest.raises(ValueError, match="one label per scene"):
        paired_bootstrap(d, groups=g[:3])


def test_paired_bootstrap_resample_seeds():
    # seed 0 gains +1 on every scene, seed 1 loses 1: over scenes alone the interval is the point 0,
    # over seeds too it reaches both seeds' values (a resample of two seeds {0, 0} or {1, 1}).
    d = np.array([[1.0] * 6, [-1.0] * 6])
    fixed = paired_bootstrap(d, n_boot=2000, seed=3)
    assert fixed["mean"] == 0.0 and fixed["lo"] == 0.0 and fixed["hi"] == 0.0
    both = paired_bootstrap(d, n_boot=2000, seed=3, resample_seeds=True)
    assert both["mean"] == 0.0 and both["lo"] == -1.0 and both["hi"] == 1.0
    # with one seed, resampling seeds changes nothing
    one = np.array([[0.0, 1.0, 0.0, 1.0]])
    assert paired_bootstrap(one, resample_seeds=True)["mean"] == 0.5


def test_variance_components_hand_values():
    # seed means 1.5, 4.5; route means 2, 4; grand mean 3. MS_seed = 2 (2.25 + 2.25) / 1 = 9,
    # MS_route = 2 (1 + 1) / 1 = 4, residuals +-0.5 -> MS_resid = 1 / 1 = 1.
    vc = variance_components(np.array([[1.0, 2.0], [3.0, 6.0]]))
    assert vc["mean"] == 3.0 and vc["var_resid"] == 1.0
    assert vc["var_seed"] == (9 - 1) / 2 and vc["var_route"] == (4 - 1) / 2
    assert (vc["n_seeds"], vc["n_routes"]) == (2, 2)
    # a pure seed shift has no route or residual variance; a negative estimate is clipped to 0
    vc = variance_components(np.array([[0.0, 0.0, 0.0], [2.0, 2.0, 2.0]]))
    assert vc["var_route"] == 0.0 and vc["var_resid"] == 0.0 and vc["var_seed"] == 2.0  # (3 * 2 - 0) / 3
    with pytest.raises(ValueError, match="S >= 2"):
        variance_components(np.zeros((1, 5)))


def test_variance_components_recovers_a_simulated_design():
    rng = np.random.default_rng(0)
    d = 2.0 + rng.normal(0, 3, (40, 1)) + rng.normal(0, 1, (1, 400)) + rng.normal(0, 10, (40, 400))
    vc = variance_components(d)
    assert abs(vc["var_resid"] - 100) < 3 and abs(vc["var_seed"] - 9) < 5 and vc["var_route"] < 3


def test_design_se_and_power_hand_values():
    assert design_se(4.0, 1.5, 1.0, 2, 2) == np.sqrt(2 + 0.75 + 0.25)
    assert design_se(0.0, 0.0, 400.0, 4, 100) == 1.0
    assert abs(detectable_effect(1.0) - (1.959964 + 0.841621)) < 1e-5
    assert abs(chance_to_resolve(1.959964, 1.0) - 0.5) < 1e-6  # effect at the interval's edge: half the time
    assert chance_to_resolve(0.0, 1.0) < 0.026
    k = 1.959964 + 0.841621
    # var_resid 400, no seed or route effect, S = 4: N = (400 / 4) / (3 / k)^2
    assert abs(routes_needed(3.0, 0.0, 0.0, 400.0, 4) - 100 / (3 / k) ** 2) < 1e-3
    assert routes_needed(3.0, 4.0, 0.0, 400.0, 3) == float("inf")  # (3 / k)^2 = 1.15 < 4 / 3: seeds limit it
    assert abs(seeds_needed(3.0, 4.0, 0.0, 400.0, 100) - 8 / (3 / k) ** 2) < 1e-3
    with pytest.raises(ValueError):
        design_se(1.0, 1.0, 1.0, 0, 10)
