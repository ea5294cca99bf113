"""r2se.closedloop.online: the online cases' repeats in the RL index, by hand."""

import pytest

from r2se.closedloop.online import online_repeats


def test_online_repeats_hand_values():
    assert online_repeats(1801, 51, None) == 1 and online_repeats(1801, 51, 0) == 1  # each once by default
    # 0.25 * 1801 / (0.75 * 51) = 11.77 -> 12 repeats: 612 of 2413 entries, 25.4 %
    assert online_repeats(1801, 51, 0.25) == 12
    assert online_repeats(100, 100, 0.5) == 1  # already half
    assert online_repeats(100, 1000, 0.1) == 1  # never fewer than once
    assert online_repeats(100, 0, 0.5) == 1  # no online case: nothing to repeat
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        online_repeats(100, 10, 1.0)


def test_recovery_takeover_hand_values():
    from r2se.closedloop.online import recovery_takeover

    fb = object()
    take = recovery_takeover([(10, 20), (40, 45)], fb)
    assert [take(f) is fb for f in (9, 10, 19, 20, 40, 44, 45)] == [False, True, True, False, True, True, False]


def test_collect_with_recovery_keeps_the_first_failures_and_adds_later_ones():
    from r2se.closedloop.online import RECOVERY_AFTER_FRAMES, collect
    from r2se.eval.baselines import constant_velocity

    scenes0, rec0 = collect(constant_velocity, per_ability=1, seed=0)
    scenes1, rec1 = collect(constant_velocity, per_ability=1, seed=0, recovery=1)
    assert sum(r["failure_frame"] is not None for r in rec0) >= 2  # constant velocity fails on most routes
    for a, b in zip(rec0, rec1):
        assert a["failure_frames"] == b["failure_frames"][:1] and b["recoveries"] <= 1
        if len(b["failure_frames"]) == 2:  # a later failure: after the fallback handed back
            assert b["failure_frames"][1] >= b["failure_frames"][0] + RECOVERY_AFTER_FRAMES
    assert sum(len(b["failure_frames"]) == 2 for b in rec1) >= 2  # the recovery found later failures (4 of 5 routes)
    assert {s.token for s in scenes0} < {s.token for s in scenes1}  # the first failures' windows, and more
    assert len(scenes1) > len(scenes0) and all(s.meta["online"] and s.meta["hard"] for s in scenes1)
    with pytest.raises(ValueError, match="recovery -1"):
        collect(constant_velocity, per_ability=1, recovery=-1)
