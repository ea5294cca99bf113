"""The multi-seed report's paired per-scene differences, against hand-computed values."""

import csv

import pytest

from r2se.report import ORACLE_PAIR, PAIRS, paired_differences

FIELDS = ("token", "family", "hard", "planner", "NC", "DAC", "DDC", "TTC", "EP", "C", "PDMS", "reason")


def write_run(folder, pdms: dict[str, list[float]], hard=(True, False, False)):
    (folder / "evaluate").mkdir(parents=True)
    with open(folder / "evaluate" / "per_scene.csv", "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for planner, values in pdms.items():
            for i, v in enumerate(values):
                w.writerow({"token": f"s{i}", "family": "highway", "hard": str(hard[i]), "planner": planner,
                            "NC": 1, "DAC": 1, "DDC": 1, "TTC": 1, "EP": 1, "C": 1, "PDMS": v, "reason": ""})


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
