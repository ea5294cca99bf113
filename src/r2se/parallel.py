"""Run shard tasks in worker processes with a progress bar (one task = one output file).

State a task needs beyond its arguments (precomputed plans, planner modules) goes in ``shared``:
the pool's initializer hands it to each worker, which reads it with :func:`shared`. Nothing is
passed through module globals set before the fork, so the same tasks run under the ``spawn``
start method (``R2SE_START_METHOD=spawn``, or ``start_method=``), where ``shared`` is pickled once
per worker; results are the same under either method (tested).
"""

from __future__ import annotations

import os
from typing import Callable, Iterable, Sequence


_SHARED: dict = {}  # set in each worker by its initializer (and in the parent while it runs tasks itself)


def shared() -> dict:
    """The ``shared`` mapping of the :func:`run_tasks` call this process is working for."""
    return _SHARED


def _init_worker(state: dict | None = None) -> None:
    import signal

    _SHARED.clear()
    _SHARED.update(state or {})
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    # the parent handles Ctrl-C and SIGTERM (the CLI turns SIGTERM into a clean stop); a worker ignores
    # Ctrl-C and dies at once on SIGTERM, which is how Pool.terminate() stops it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def run_tasks(fn: Callable, tasks: Sequence, workers: int | None = None, desc: str = "", progress: bool = True,
              postfix: Callable[[list], dict] | None = None, on_result: Callable | None = None,
              unit: str = "shard", shared: dict | None = None, start_method: str | None = None) -> list:
    """``[fn(t) for t in tasks]`` in completion order, on ``workers`` processes (default: one per core,
    at most one per task), started by ``start_method`` (default ``$R2SE_START_METHOD`` or fork).
    ``shared`` is what :func:`shared` returns inside ``fn``. ``on_result(result)`` runs in the parent
    as each result arrives (e.g. to journal it)."""
    if not tasks:
        return []
    from tqdm import tqdm

    workers = workers or min(len(tasks), os.cpu_count() or 1) or 1
    results: list = []
    bar = tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress)

    def take(res_iter: Iterable) -> None:
        for res in res_iter:
            results.append(res)
            if on_result is not None:
                on_result(res)
            bar.update(1)
            if postfix is not None:
                bar.set_postfix(**postfix(results))

    method = start_method or os.environ.get("R2SE_START_METHOD") or "fork"
    if method not in ("fork", "spawn", "forkserver"):
        raise ValueError(f"start method {method!r}: fork, spawn or forkserver (R2SE_START_METHOD)")
    if workers == 1:
        saved = dict(_SHARED)
        _SHARED.clear()
        _SHARED.update(shared or {})
        try:
            take(fn(t) for t in tasks)
        finally:
            _SHARED.clear()
            _SHARED.update(saved)
    else:
        import multiprocessing as mp

        with mp.get_context(method).Pool(workers, initializer=_init_worker, initargs=(shared or {},)) as pool:
            take(pool.imap_unordered(fn, tasks))
    bar.close()
    return results
