"""How fast this machine is right now: a speed probe logged with every run's stage times.

A shared VM's speed can change by the hour (on the AMD EPYC machines r2se is developed on, the same
`r2se run` took 11 to 18 minutes with bit-identical results). Stage times alone cannot tell a slower
hour from slower code, so every `r2se run` measures two fixed pieces of work before the first stage it runs and
records them next to its stage times (each stage's ``done.json``, the report's last lines):

* ``python_loop_s``: a pure-Python loop of ``loop_n`` integer additions (the data build, the
  simulation and the scorer's Python parts scale with it);
* ``matmul_s``: ``matmul_reps`` float32 matrix products of size ``matmul_n`` in numpy's BLAS on the
  threads it is given (training and inference scale with it).

Each is the best of ``repeats`` timings, so one interruption does not count. Larger is slower. Compare
probes of runs on the same CPU model only.
"""

from __future__ import annotations

import time

import numpy as np


def _best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def speed_probe(loop_n: int = 2_000_000, matmul_n: int = 512, matmul_reps: int = 10,
                repeats: int = 3) -> dict[str, float | int]:
    """Seconds for the two fixed pieces of work above (best of ``repeats``) and the sizes used."""
    if min(loop_n, matmul_n, matmul_reps, repeats) < 1:
        raise ValueError("speed_probe: loop_n, matmul_n, matmul_reps and repeats must be >= 1")

    def loop() -> int:
        s = 0
        for i in range(loop_n):
            s += i
        return s

    a = np.random.default_rng(0).standard_normal((matmul_n, matmul_n)).astype(np.float32)

    def matmul() -> None:
        b = a
        for _ in range(matmul_reps):
            b = a @ b
            b *= 1.0 / matmul_n  # keeps the values finite whatever matmul_reps is

    return {"python_loop_s": round(_best_of(loop, repeats), 6), "matmul_s": round(_best_of(matmul, repeats), 6),
            "loop_n": loop_n, "matmul_n": matmul_n, "matmul_reps": matmul_reps}


def describe(probe: dict | None) -> str:
    """One line for logs and reports, e.g. 'Python loop 0.091 s, matmul 0.012 s'."""
    if not probe:
        return "no speed probe"
    return f"Python loop {probe['python_loop_s']:.3f} s, matmul {probe['matmul_s']:.3f} s"
