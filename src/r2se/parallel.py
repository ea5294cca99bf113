"""Run shard tasks in forked worker processes with a progress bar (one task = one output file)."""

from __future__ import annotations

import os
from typing import Callable, Iterable, Sequence


def _init_worker() -> None:
    import signal

    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    # the parent handles Ctrl-C and SIGTERM (the CLI turns SIGTERM into a clean stop); a worker ignores
    # Ctrl-C and dies at once on SIGTERM, which is how Pool.terminate() stops it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def run_tasks(fn: Callable, tasks: Sequence, workers: int | None = None, desc: str = "", progress: bool = True,
              postfix: Callable[[list], dict] | None = None, on_result: Callable | None = None,
              unit: str = "shard") -> list:
    """``[fn(t) for t in tasks]`` in completion order, on ``workers`` forked processes (default: one
    per core, at most one per task). Modules imported before the call are shared by the workers.
    ``on_result(result)`` runs in the parent as each result arrives (e.g. to journal it)."""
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

    if workers == 1:
        take(fn(t) for t in tasks)
    else:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(workers, initializer=_init_worker) as pool:
            take(pool.imap_unordered(fn, tasks))
    bar.close()
    return results
