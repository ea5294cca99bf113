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
