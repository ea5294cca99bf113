"""Workers get their state from run_tasks(shared=...), not from globals set before a fork: the same tasks
give the same results under the spawn start method."""

import numpy as np
import pytest

from r2se.parallel import run_tasks, shared


def _task(x: int) -> tuple[int, int]:
    return x, x * shared()["factor"]


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_shared_state_reaches_the_workers(method):
    out = sorted(run_tasks(_task, list(range(6)), workers=2, progress=False, shared={"factor": 7},
                           start_method=method))
    assert out == [(x, 7 * x) for x in range(6)]
    assert shared() == {}  # nothing left behind in the parent


def test_in_process_run_sees_shared_and_restores():
    assert run_tasks(_task, [3], workers=1, progress=False, shared={"factor": 2}) == [(3, 6)]
    assert shared() == {}
    with pytest.raises(ValueError, match="start method"):
        run_tasks(_task, [1, 2], workers=2, progress=False, start_method="nope")


def test_evaluation_is_the_same_under_spawn(smoke_data, monkeypatch):
    from r2se.bench.build import iter_scenes
    from r2se.eval.baselines import BASELINES
    from r2se.eval.benchmark import evaluate_baselines

    plans = {s.token: np.asarray(BASELINES["constant_velocity"](s)) * 0.9 for s in iter_scenes(smoke_data, "val")}
    fork = evaluate_baselines(smoke_data, ["expert"], "val", workers=2, learned={"slow_cv": plans})
    monkeypatch.setenv("R2SE_START_METHOD", "spawn")
    spawn = evaluate_baselines(smoke_data, ["expert"], "val", workers=2, learned={"slow_cv": plans})
    assert fork == spawn and {r["planner"] for r in fork} == {"expert", "slow_cv"}


def _die(x: int) -> int:
    import os
    import signal

    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # what the OS's out-of-memory killer does
    return x


def _bad_init(state) -> None:
    raise OSError("no space left on device")  # e.g. a worker that cannot start on a full disk


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_a_killed_worker_stops_the_call_instead_of_hanging(method):
    """multiprocessing.Pool would replace the killed worker and wait for task 3 for good."""
    import multiprocessing as mp

    from r2se.parallel import WorkerDied

    before = {p.pid for p in mp.active_children()}
    with pytest.raises(WorkerDied, match="fewer workers"):
        run_tasks(_die, list(range(6)), workers=2, progress=False, start_method=method)
    assert {p.pid for p in mp.active_children()} <= before  # no worker left running


def test_a_worker_that_cannot_start_stops_the_call():
    from r2se.parallel import WorkerDied, WorkerPool

    with WorkerPool(2, "fork", _bad_init, ({},)) as pool, pytest.raises(WorkerDied, match="ended without"):
        list(pool.results([pool.submit(_task, 1), pool.submit(_task, 2)]))


def test_the_cli_reports_a_dead_worker_in_one_line(monkeypatch, capsys):
    from r2se import cli, parallel

    def boom(args):
        raise parallel.WorkerDied("a worker process ended without returning its result (killed)")

    monkeypatch.setattr(cli, "cmd_scene_validate", boom)  # the parser binds the command when main builds it
    assert cli.main(["scene", "validate", "x.json"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("r2se: error: a worker process ended") and "internal error" not in err
