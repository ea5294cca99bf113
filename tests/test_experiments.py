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
