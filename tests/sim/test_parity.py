"""Parity with NAVSIM v1.1's own scorer on the shipped fixtures (222 candidates, 3 scenes)."""

import numpy as np

from r2se.sim.scorer import MetricCache

EXACT = ("NC", "DAC", "TTC", "C")
CLOSE = ("EP", "PDMS")


def test_parity_with_navsim_v11(parity):
    n_cases = n_agree = 0
    dpdms = []
    disagreements = []
    for scene, cases in parity:
        cache = MetricCache(scene)
        table = cache.score(np.array([c["poses"] for c in cases]))
        for i, case in enumerate(cases):
            ref = case["navsim"]
            ok = all(getattr(table, k)[i] == ref[k] for k in EXACT) and all(
                abs(getattr(table, k)[i] - ref[k]) <= 0.01 for k in CLOSE
            )
            n_cases += 1
            n_agree += ok
            if not ok:
                disagreements.append((scene.token, case["name"]))
            dpdms.append(abs(table.PDMS[i] - ref["PDMS"]))
    assert n_cases == 222
    assert n_agree / n_cases >= 0.99, disagreements
    assert float(np.mean(dpdms)) <= 0.005


def test_reference_row_matches_navsim(parity):
    import json

    from tests.conftest import PARITY_FILES

    for (scene, _), path in zip(parity, PARITY_FILES):
        meta = json.loads(path.read_text())["meta"]["reference_row_scores"]
        cache = MetricCache(scene)
        assert cache.reference_metrics["NC"] == meta["NC"]
        assert cache.reference_metrics["DAC"] == meta["DAC"]
        assert abs(cache.reference_raw_progress_m - meta["raw_progress_m"]) < 1e-6


def test_raw_progress_matches_navsim(parity):
    for scene, cases in parity:
        table = MetricCache(scene).score(np.array([c["poses"] for c in cases]))
        want = np.array([c["navsim_raw_progress_m"][1] for c in cases])
        np.testing.assert_allclose(table.raw_progress_m, want, atol=1e-6)
