"""The speed probe recorded with every run's stage times (r2se.machine)."""

import pytest

from r2se.machine import describe, speed_probe


def test_probe_reports_positive_times_and_its_sizes():
    p = speed_probe(loop_n=10_000, matmul_n=32, matmul_reps=3, repeats=2)
    assert p["python_loop_s"] > 0 and p["matmul_s"] > 0
    assert (p["loop_n"], p["matmul_n"], p["matmul_reps"]) == (10_000, 32, 3)


def test_more_work_takes_longer():
    small = speed_probe(loop_n=20_000, matmul_n=64, matmul_reps=2, repeats=3)
    big = speed_probe(loop_n=2_000_000, matmul_n=256, matmul_reps=20, repeats=3)  # 100x and 640x the work
    assert big["python_loop_s"] > 5 * small["python_loop_s"]
    assert big["matmul_s"] > 5 * small["matmul_s"]


def test_rejects_empty_work():
    with pytest.raises(ValueError, match="must be >= 1"):
        speed_probe(loop_n=0)


def test_describe_by_hand():
    assert describe({"python_loop_s": 0.1234, "matmul_s": 0.0312}) == "Python loop 0.123 s, matmul 0.031 s"
    assert describe(None) == "no speed probe"
