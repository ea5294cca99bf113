"""Run shard tasks in worker processes with a progress bar (one task = one output file).

State a task needs beyond its arguments (precomputed plans, planner modules) goes in ``shared``:
the pool's initializer hands it to each worker, which reads it with :func:`shared`. Nothing is
passed through module globals set before the fork, so the same tasks run under the ``spawn``
start method (``R2SE_START_METHOD=spawn``, or ``start_method=``), where ``shared`` is pickled once
per worker; results are the same under either method (tested).

Two engines run the same tasks:

* ``local`` (default): a ``multiprocessing`` pool on this machine;
* ``ray`` (``pip install 'r2se[ray]'``): one Ray task per shard task, on a local Ray instance
  started with one CPU per worker, or on the cluster at ``ray_address`` (``auto``, or
  ``ray://HEAD:10001``). ``shared`` is put in Ray's object store once and read by every task.
  Tasks write their own output files, so on a cluster every path must be on a file system all
  nodes see (``docs/scale.md``). Outputs are the same bytes as the local engine's (tested).

The engine is chosen by ``engine=``, else by :func:`configure` (the CLI's ``--engine`` and
``--ray-address``), else by ``$R2SE_ENGINE`` and ``$R2SE_RAY_ADDRESS``.
"""

from __future__ import annotations

import os
from typing import Callable, Iterable, Sequence


_SHARED: dict = {}  # set in each worker by its initializer (and in the parent while it runs tasks itself)
ENGINES = ("local", "ray")
_ENGINE: dict = {}  # the parent's choice (configure); workers never read it


def configure(engine: str | None = None, ray_address: str | None = None) -> None:
    """Choose the engine of every later :func:`run_tasks` call of this process (None: from the environment)."""
    if engine is not None and engine not in ENGINES:
        raise ValueError(f"engine {engine!r}: one of {', '.join(ENGINES)}")
    _ENGINE.clear()
    _ENGINE.update({k: v for k, v in (("engine", engine), ("ray_address", ray_address)) if v})


def engine_choice(engine: str | None = None, ray_address: str | None = None) -> tuple[str, str | None]:
    """(engine, ray address or None) from the arguments, :func:`configure` and the environment."""
    eng = engine or _ENGINE.get("engine") or os.environ.get("R2SE_ENGINE") or "local"
    if eng not in ENGINES:
        from r2se.config import ConfigError

        raise ConfigError(f"engine {eng!r} (R2SE_ENGINE or --engine): one of {', '.join(ENGINES)}")
    addr = ray_address or _ENGINE.get("ray_address") or os.environ.get("R2SE_RAY_ADDRESS") or None
    return eng, addr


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
              unit: str = "shard", shared: dict | None = None, start_method: str | None = None,
              engine: str | None = None, ray_address: str | None = None) -> list:
    """``[fn(t) for t in tasks]`` in completion order, on ``workers`` processes (default: one per core,
    at most one per task), started by ``start_method`` (default ``$R2SE_START_METHOD`` or fork), or as
    Ray tasks (``engine="ray"``; module doc). ``shared`` is what :func:`shared` returns inside ``fn``.
    ``on_result(result)`` runs in the parent as each result arrives (e.g. to journal it)."""
    if not tasks:
        return []
    from tqdm import tqdm

    eng, address = engine_choice(engine, ray_address)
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
    if eng == "ray":
        take(_ray_results(fn, tasks, workers, shared or {}, address))
    elif workers == 1:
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


def _ray_task(fn: Callable, task, state: dict):
    """One task inside a Ray worker: the same worker set-up as the local pool's, then ``fn(task)``."""
    _SHARED.clear()
    _SHARED.update(state)
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    return fn(task)


def ray_init(address: str | None = None, num_cpus: int | None = None) -> None:
    """Connect to the Ray cluster at ``address``, or start a local instance with ``num_cpus`` CPUs
    (once per process: later calls reuse it). ConfigError (exit 2 in the CLI) if Ray is not installed."""
    from r2se.config import ConfigError

    try:
        import ray
    except ImportError:
        raise ConfigError("engine 'ray' needs Ray: pip install 'r2se[ray]' (or use --engine local)") from None
    if ray.is_initialized():
        return
    kw = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address:
        ray.init(address=address, **kw)
    else:
        ray.init(num_cpus=num_cpus or os.cpu_count() or 1, **kw)


def _ray_results(fn: Callable, tasks: Sequence, workers: int, state: dict, address: str | None) -> Iterable:
    import ray

    ray_init(address, workers)
    remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
    ref = ray.put(state)
    pending = [remote.remote(fn, t, ref) for t in tasks]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                res = ray.get(done[0])
            except ray.exceptions.RayTaskError as exc:  # the task's own exception, as the local pool raises it
                cause = getattr(exc, "cause", None)
                raise (cause if isinstance(cause, BaseException) else exc) from None
            yield res
    finally:
        for r in pending:  # stopped early (an error, Ctrl-C): cancel what has not run
            ray.cancel(r, force=True)
