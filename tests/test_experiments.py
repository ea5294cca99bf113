"""The paper-claim verdicts of r2se experiments, on hand-made rows (the rows themselves: tests/test_run.py)."""

from r2se.experiments import claims, seed_verdict


def test_seed_verdict_hand_values():
    assert seed_verdict([True, True, True], [False, False, False]) == "holds (3 of 3 seeds)"
    assert seed_verdict([True], [False]) == "holds (1 of 1 seed)"
    assert seed_verdict([False, False, False], [True, False, False]) == "does not hold (0 of 3 seeds; 1 against, 2 level)"
    assert seed_verdict([True, False, False], [False, False, True]) == "mixed (1 of 3 seeds; 1 against, 1 level)"
    assert seed_verdict([False, False], [False, False]) == "does not hold (0 of 2 seeds; 2 level)"


def _row(pdms, forget=0.0, hard=0.5):
    return {"PDMS": pdms, "hard_PDMS": hard, "forget_rate": forget}


def test_claims_use_every_seed_and_the_level():
    # seed 1: ID0 - ID1 = +0.50 PDMS (x100); seed 2: +0.04 (level): the claim does not hold on every seed
    per = [{"generalist (ID1)": _row(0.900), "R2SE ID0": _row(0.905, 0.02), "R2SE ID4": _row(0.910, 0.05),
            "full FT, imitation": _row(0.90, 0.08), "dynamic network": _row(0.9075)},
           {"generalist (ID1)": _row(0.900), "R2SE ID0": _row(0.9004, 0.01), "R2SE ID4": _row(0.905, 0.04),
            "full FT, imitation": _row(0.90, 0.012), "dynamic network": _row(0.8955)}]
    names = list(per[0])
    lines = {ln.split(":")[0]: ln for ln in claims(per, names)}
    assert "mixed (1 of 2 seeds; 1 level)" in lines["- R2SE improves the generalist"]
    assert "mean +0.27; per seed +0.50 / +0.04" in lines["- R2SE improves the generalist"]
    # forget ID0 - ID4 = -3 and -3 points: holds on both
    assert "holds (2 of 2 seeds)" in lines["- Self-aware expansion (the gate) reduces forgetting"]
    # full FT forgets 8 % vs 2 % (seed 1) but 1.2 % vs 1 % on seed 2 (0.2 points: level)
    assert "mixed (1 of 2 seeds; 1 level)" in lines["- Full fine-tuning forgets more than R2SE"]
    # R2SE - dynamic: -0.25 (against) and +0.50 (holds)
    assert "mixed (1 of 2 seeds; 1 against)" in lines["- R2SE beats a dynamic network (cluster adapters + classifier)"]


def test_log_seed_interval_of_a_constant_difference_is_that_constant():
    import numpy as np

    from r2se.experiments import log_seed_interval

    logs = np.array(["a", "a", "b", "c"])
    lo, hi = log_seed_interval(np.full((2, 4), 1.5), logs, n_boot=200)
    assert lo == hi == 1.5
    # one seed, two logs of opposite sign: every resample's mean lies between them
    lo, hi = log_seed_interval(np.array([[2.0, 2.0, -1.0, -1.0]]), np.array(["a", "a", "b", "b"]), n_boot=500)
    assert -1.0 <= lo < 0.5 < hi <= 2.0


def test_stack_per_scene_needs_every_seed_and_the_same_scenes():
    import numpy as np

    from r2se.experiments import stack_per_scene

    one = {"pdms": {"x": np.array([0.1, 0.2]), "y": np.array([0.3, 0.4])}, "tokens": ["t0", "t1"], "logs": ["a", "b"]}
    two = {"pdms": {"x": np.array([0.5, 0.6])}, "tokens": ["t0", "t1"], "logs": ["a", "b"]}
    s = stack_per_scene([one, two])
    assert list(s["pdms"]) == ["x"] and s["pdms"]["x"].tolist() == [[0.1, 0.2], [0.5, 0.6]]
    assert stack_per_scene([one, None]) is None
    assert stack_per_scene([one, {**two, "tokens": ["t1", "t0"]}]) is None


def test_claims_with_per_scene_scores_need_the_interval_above_zero():
    """Two seeds where ID0 beats ID1 by 0.5 PDMS (x100) on both: with the gain spread evenly over four logs
    the claim holds; with all of it in one log of four (+2 there, 0 elsewhere) the seeds agree but a
    resample without that log shows no gain, so the interval reaches 0 and the claim is not resolved."""
    import numpy as np

    n = 400
    logs = np.repeat(["a", "b", "c", "d"], n // 4)
    g = np.full((2, n), 0.9)

    def lines(gain):  # gain [N] per scene (0-1 scale), the same on both seeds
        id0 = g + gain
        per = [{"generalist (ID1)": _row(float(g[s].mean())), "R2SE ID0": _row(float(id0[s].mean()))} for s in range(2)]
        scenes = {"pdms": {"generalist (ID1)": g, "R2SE ID0": id0}, "logs": logs}
        return {ln.split(":")[0]: ln for ln in claims(per, list(per[0]), scenes)}

    even = lines(np.full(n, 0.005))["- R2SE improves the generalist"]
    assert "holds (2 of 2 seeds)" in even and "95 % interval over logs and seeds [+0.50, +0.50]" in even
    one_log = lines(np.where(logs == "a", 0.02, 0.0))["- R2SE improves the generalist"]
    assert "not resolved: holds on every seed (2 of 2 seeds), but the interval includes 0" in one_log
    assert "[+0.00, " in one_log
