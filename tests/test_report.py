"""The multi-seed report's paired per-scene differences, against hand-computed values."""

import csv

import numpy as np

import pytest

from r2se.report import ORACLE_PAIR, PAIRS, paired_differences

FIELDS = ("token", "family", "hard", "planner", "log", "NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS", "reason")


def write_run(folder, pdms: dict[str, list[float]], hard=(True, False, False), logs=("", "", "")):
    (folder / "evaluate").mkdir(parents=True)
    with open(folder / "evaluate" / "per_scene.csv", "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for planner, values in pdms.items():
            for i, v in enumerate(values):
                w.writerow({"token": f"s{i}", "family": "highway", "hard": str(hard[i]), "planner": planner,
                            "log": logs[i], "NC": 1, "DAC": 1, "DDC": 1, "TTC": 1, "EP": 1, "C": 1, "PDMS": v, "reason": ""})


def test_paired_differences_hand_values(tmp_path):
    # two seeds x three scenes; the generalist fails scene 0 of seed 0 and scene 1 of seed 1
    write_run(tmp_path / "a", {"ID1": [0.2, 0.9, 1.0], "ID3": [0.8, 0.9, 0.7], "ID4": [0.6, 1.0, 1.0]})
    write_run(tmp_path / "b", {"ID1": [1.0, 0.0, 0.5], "ID3": [1.0, 0.5, 0.5], "ID4": [1.0, 0.3, 0.6]})
    out = paired_differences([tmp_path / "a", tmp_path / "b"], n_boot=200)
    assert set(out) == {"ID4 - ID1", "ID3 - ID1", "ID4 - ID3", ORACLE_PAIR}  # the pairs whose both rows exist
    d = out["ID3 - ID1"]
    assert d["test"]["mean"] == pytest.approx((0.6 + 0 - 0.3 + 0 + 0.5 + 0) / 6)
    assert d["hard"]["mean"] == pytest.approx((0.6 + 0) / 2) and d["hard"]["n"] == 2  # scene 0 in both seeds
    assert d["failures"]["mean"] == pytest.approx((0.6 + 0.5) / 2) and d["failures"]["n"] == 2
    assert out["ID4 - ID3"]["test"]["mean"] == pytest.approx((-0.2 + 0.1 + 0.3 + 0 - 0.2 + 0.1) / 6)
    assert d["test"]["lo"] <= d["test"]["mean"] <= d["test"]["hi"]
    # the oracle gate takes ID4 where it is better: seed 0 scenes 0, 1 (+0.4, +0.1), seed 1 scenes 1, 2 (+0.3, +0.1)
    o = out[ORACLE_PAIR]
    assert o["test"]["mean"] == pytest.approx((0.4 + 0.1 + 0 + 0 + 0.3 + 0.1) / 6)
    assert o["failures"]["mean"] == pytest.approx((0.4 + 0.3) / 2)
    assert o["test"]["mean"] >= out["ID4 - ID1"]["test"]["mean"]
    assert ("ID0", "ID1") in PAIRS and ("ID4", "ID2") in PAIRS


def test_paired_differences_need_the_same_scenes(tmp_path):
    write_run(tmp_path / "a", {"ID1": [0.2, 0.9, 1.0]})
    write_run(tmp_path / "b", {"ID1": [0.2, 0.9]})
    with pytest.raises(ValueError, match="same test scenes"):
        paired_differences([tmp_path / "a", tmp_path / "b"])


def test_paired_differences_by_log_and_seed(tmp_path):
    # scenes 0 and 1 come from one log: the by-log interval resamples them together, and the seeds too
    logs = ("L0", "L0", "L1")
    write_run(tmp_path / "a", {"ID1": [0.2, 0.9, 1.0], "ID4": [0.6, 1.0, 1.0]}, logs=logs)
    write_run(tmp_path / "b", {"ID1": [1.0, 0.0, 0.5], "ID4": [1.0, 0.3, 0.6]}, logs=logs)
    d = paired_differences([tmp_path / "a", tmp_path / "b"], n_boot=2000)["ID4 - ID1"]
    g = d["test_by_log_and_seed"]
    assert g["mean"] == pytest.approx(d["test"]["mean"]) and g["n"] == 6
    # ID4 - ID1 per (seed, log): a: L0 0.4 + 0.1 over 2 cells, L1 0.0; b: L0 0.0 + 0.3, L1 0.1. The extreme
    # resamples: seed a twice with L1 twice gives 0; seed a twice with L0 twice gives 4 x 0.5 / 8 = 0.25
    assert g["lo"] >= 0.0 - 1e-12 and g["hi"] <= 0.25 + 1e-12 and g["lo"] < d["test"]["mean"] < g["hi"]
    # without logs in per_scene.csv (runs before 2026-12-22) there is no such interval
    write_run(tmp_path / "c", {"ID1": [0.2, 0.9, 1.0], "ID4": [0.6, 1.0, 1.0]})
    assert "test_by_log_and_seed" not in paired_differences([tmp_path / "c"], n_boot=50)["ID4 - ID1"]


def test_per_log_differences_hand_values(tmp_path):
    from r2se.report import per_log_differences, plot_per_log

    logs = ("L0", "L0", "L1")
    write_run(tmp_path / "a", {"ID1": [0.2, 0.9, 1.0], "ID4": [0.6, 1.0, 1.0]}, logs=logs)
    write_run(tmp_path / "b", {"ID1": [1.0, 0.0, 0.5], "ID4": [1.0, 0.3, 0.6]}, logs=logs)
    out = per_log_differences([tmp_path / "a", tmp_path / "b"])
    assert set(out) == {"ID4 - ID1"}  # ID0 is absent from these runs
    rows = {r["log"]: r for r in out["ID4 - ID1"]}
    # ID4 - ID1: seed a [0.4, 0.1, 0.0], seed b [0.0, 0.3, 0.1]
    assert rows["L0"]["scenes"] == 2 and rows["L0"]["per_seed"] == pytest.approx([0.25, 0.15])
    assert rows["L1"]["per_seed"] == pytest.approx([0.0, 0.1])
    assert rows["L0"]["contribution"] == pytest.approx(0.8 / 6) and rows["L1"]["contribution"] == pytest.approx(0.1 / 6)
    assert [r["log"] for r in out["ID4 - ID1"]] == ["L1", "L0"]  # most negative (smallest) first
    assert sum(r["contribution"] for r in out["ID4 - ID1"]) == pytest.approx(0.9 / 6)  # the pooled mean
    plot_per_log(out, tmp_path / "per_log.png")
    assert (tmp_path / "per_log.png").read_bytes()[:4] == b"\x89PNG"
    write_run(tmp_path / "c", {"ID1": [0.2, 0.9, 1.0], "ID4": [0.6, 1.0, 1.0]})
    assert per_log_differences([tmp_path / "c"]) == {}  # no log column


def test_change_stats_hand_values():
    from r2se.report import change_stats

    g = np.array([0.5, 0.5, 0.9, 0.9, 0.7, 0.2])
    s = np.array([0.9, 0.5, 0.1, 0.9, 0.8, 0.2])
    changed = np.array([True, True, True, False, True, False])
    rank = np.array([2, 3, 2, 1, 5, 1])
    margin = np.array([0.01, 0.2, 0.03, 0.5, 0.05, 0.3])
    c = change_stats(g, s, changed, rank, margin)
    # better: scenes 0 (rank 2) and 4 (rank 5); worse: scene 2 (rank 2); level: scene 1
    assert (c["changed"], c["better"], c["worse"], c["level"]) == (4, 2, 1, 1)
    assert c["second_choice_share_better"] == 0.5 and c["second_choice_share_worse"] == 1.0
    assert np.isclose(c["margin_median_better"], 0.03) and np.isclose(c["margin_median_worse"], 0.03)
    assert np.isclose(c["margin_median_kept"], 0.4)  # scenes 3 and 5
    # a planner without vocabulary ranks (rank 0) gives no share
    assert np.isnan(change_stats(g, s, changed, np.zeros(6, dtype=int), margin)["second_choice_share_better"])


def test_loss_anatomy_hand_values():
    from r2se.report import loss_anatomy

    keys = ("NC", "DAC", "DDC", "TTC", "EP", "C")
    gen = {k: np.ones(5) for k in keys}
    spec = {k: np.ones(5) for k in keys}
    gen["PDMS"] = np.array([0.90, 0.90, 0.90, 0.50, 1.00])
    spec["PDMS"] = np.array([0.88, 0.60, 0.00, 0.80, 1.00])
    spec["NC"][2] = 0.0  # scene 2: a new collision, a loss of 0.9
    gen["EP"][3], spec["EP"][3] = 0.4, 0.9  # scene 3: better by progress alone
    a = loss_anatomy(gen, spec)
    # worse: scene 0 (-0.02, small), 1 (-0.3, mid), 2 (-0.9, large); better: scene 3; level: scene 4
    assert a["n"] == 5
    assert (a["better"], a["worse"], a["loss_small"], a["loss_mid"], a["loss_large"]) == (1, 3, 1, 1, 1)
    assert np.isclose(a["loss_sum"], -1.22) and np.isclose(a["gain_sum"], 0.3)
    assert a["large_with_safety_drop"] == 1.0 and np.isclose(a["ep_change_better"], 0.5)
    assert a["gain_share_no_multiplier"] == 1.0
    gen["DAC"][3] = 0.0  # now the gain comes with a multiplier change
    assert loss_anatomy(gen, spec)["gain_share_no_multiplier"] == 0.0
    same = loss_anatomy(gen, gen)
    assert same["worse"] == 0 and np.isnan(same["large_with_safety_drop"]) and np.isnan(same["ep_change_better"])
