"""Paired bootstrap and AUROC against hand-computed values."""

import numpy as np

from r2se.eval.stats import auroc, paired_bootstrap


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
