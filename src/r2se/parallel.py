"""Run shard tasks in worker processes with a progress bar (one task = one output file).

State a task needs beyond its arguments (precomputed plans, planner modules) goes in ``shared``:
the pool's initializer hands it to each worker, which reads it with :func:`shared`. Nothing is
passed through module globals set before the fork, so the same tasks run under the ``spawn``
start method (``R2SE_START_METHOD=spawn``, or ``start_method=``), where ``shared`` is pickled once
per worker; results are the same under either method (tested).

Two engines run the same tasks:

* ``local`` (default): a pool of processes on this machine (:class:`WorkerPool`). A worker that dies
  (killed by the OS for memory, say) or whose start-up fails stops the call with :class:`WorkerDied`
  naming the cause, never a wait that does not end: a ``multiprocessing.Pool`` replaces such a worker
  and waits for its task for good;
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
    # Ctrl-C and dies at once on SIGTERM, which is how WorkerPool.close() stops it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class WorkerDied(RuntimeError):
    """A worker process ended without returning its task (killed by the OS, e.g. for memory, or its start-up
    failed). The CLI prints the message and exits 1; a rerun resumes from the files already written."""


_DIED = ("a worker process ended without returning its result ({why}); if the machine ran out of memory, rerun "
         "with fewer workers (--workers / workers=); every file already written is complete and a rerun resumes")


class WorkerPool:
    """``workers`` processes started by ``start_method`` with ``initializer(*initargs)``, each of which then runs
    :meth:`submit`'s calls. A worker that dies makes every unfinished call raise :class:`WorkerDied` (the
    standard library's ``ProcessPoolExecutor`` notices the death; ``multiprocessing.Pool`` would wait for good).
    :meth:`close` ends the workers at once: after the last result, or on an error or Ctrl-C, when nothing they
    still do is wanted."""

    def __init__(self, workers: int, start_method: str, initializer: Callable, initargs: tuple = ()):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self._ex = ProcessPoolExecutor(workers, mp_context=mp.get_context(start_method), initializer=initializer,
                                       initargs=initargs)
        self._procs: dict = {}  # pid -> Process: every worker the executor started (it starts them on submit)

    def submit(self, fn: Callable, *args):
        fut = self._ex.submit(fn, *args)
        # the executor's own table (Python 3.14 has terminate_workers() for what close does), kept here because
        # the executor's thread empties it while it ends a broken pool's workers
        self._procs.update(getattr(self._ex, "_processes", None) or {})
        return fut

    def results(self, futures: Iterable, ordered: bool = False) -> Iterable:
        """Each future's result, in completion order (``ordered``: in the given order); WorkerDied if a worker died."""
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        futures = list(futures)
        try:
            for fut in (futures if ordered else as_completed(futures)):
                yield fut.result()
        except BrokenProcessPool as exc:
            raise WorkerDied(_DIED.format(why=exc)) from None

    def close(self) -> None:
        """Stop every worker now (SIGTERM; they hold nothing that must be saved) and wait for them and the executor's
        thread to end."""
        manager = getattr(self._ex, "_executor_manager_thread", None)
        self._ex.shutdown(wait=False, cancel_futures=True)
        procs = list(self._procs.values())
        for p in procs:
            p.terminate()
        for p in procs:
            p.join(timeout=30)
        if manager is not None:
            manager.join(timeout=30)

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
        with WorkerPool(workers, method, _init_worker, (shared or {},)) as pool:
            take(pool.results(pool.submit(fn, t) for t in tasks))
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
