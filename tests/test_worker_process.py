"""The worker process spawned ahead of its predictors (``sim_bridge.run`` does it before importing torch)."""
from __future__ import annotations

import os
import signal
import time

import pytest

from lagat.baselines import ConstantVelocity
from lagat.synthetic import synthetic_scene
from sim_bridge.closed_loop import ClosedLoopConfig, ClosedLoopObserver
from sim_bridge.online import OnlinePredictor
from sim_bridge.predict_worker import PendingPrediction, PredictionWorker
from sim_bridge.run import build_parser, early_worker
from sim_bridge.worker_process import spawn, usable_cores


def _ignores_sigint(pid: int) -> bool:
    with open(f"/proc/{pid}/status") as f:
        mask = next(int(line.split()[1], 16) for line in f if line.startswith("SigIgn:"))
    return bool(mask & (1 << (signal.SIGINT - 1)))


def test_a_preloading_worker_ignores_ctrl_c_from_before_its_imports() -> None:
    """A Ctrl-C at the terminal reaches the whole process group; the worker ignored it only once it had imported
    torch (seconds), so one during its start-up printed a KeyboardInterrupt traceback and killed it. Now it ignores
    SIGINT before importing anything heavy: the bit is set while the imports still run, and a SIGINT then changes
    nothing."""
    worker = spawn(preload=True)
    try:
        deadline = time.monotonic() + 30
        while not _ignores_sigint(worker.process.pid):
            assert time.monotonic() < deadline, "the worker never ignored SIGINT"
            time.sleep(0.005)
        assert not worker.conn.poll(), "booted before it ignored SIGINT: the order is not tested"
        os.kill(worker.process.pid, signal.SIGINT)
        assert worker.wait_booted() > 0 and worker.process.is_alive()
    finally:
        worker.stop()
    assert not worker.process.is_alive()


def test_a_worker_spawned_ahead_is_adopted_and_answers_as_one_spawned_with_its_predictors() -> None:
    """The adopting ``PredictionWorker`` takes the preloading worker's boot message in its stride (not waited for
    here), sends the predictors, and its answers equal this process's bit for bit."""
    online = OnlinePredictor([ConstantVelocity()])
    scene = synthetic_scene(n=9, seed=2)
    ahead = spawn(preload=True)
    worker = PredictionWorker(online, "process", process=ahead)
    try:
        assert ahead.adopted and worker.t_spawn == ahead.t_spawn
        while not worker.ready:
            worker.poll(block=True)
        tick = PendingPrediction((0,), [], {online.default_r_max: scene}, 0, 0.0)
        worker.submit([tick])
        worker.poll(block=True)
    finally:
        worker.shutdown()
    assert not ahead.process.is_alive()
    raw, failed, _ = tick.answer
    expected = online.forward({online.default_r_max: scene})[0]["cv"]
    assert not failed and all((raw["cv"][t] == expected[t]).all() for t in expected)


def test_a_worker_spawned_ahead_for_a_run_that_predicts_inline_is_stopped() -> None:
    """``--pipeline auto`` means a process only once the predictors are known (baselines alone: inline), after the
    CLI spawned one: the observer stops it rather than leave it running beside the run."""
    ahead = spawn(preload=True)
    loop = ClosedLoopObserver([ConstantVelocity()], ClosedLoopConfig(pipeline=None, plots=False), worker_process=ahead)
    assert loop._spawned is None and not ahead.process.is_alive()
    other = spawn()
    try:
        with pytest.raises(ValueError, match="worker process given"):
            PredictionWorker(OnlinePredictor([ConstantVelocity()]), "thread", process=other)
    finally:
        other.stop()


@pytest.mark.parametrize("argv, spawned", [
    (["--no-predict"], False), (["--pipeline", "off"], False), (["--pipeline", "thread"], False),
    (["--pipeline"], True), ([], usable_cores() >= 2), (["--predictors", "cv,ca"], False),
    (["--predictors", "cv", "--pipeline", "process"], True), (["--predictors", "lagat,cv"], usable_cores() >= 2)])
def test_the_cli_spawns_its_worker_ahead_only_where_the_run_may_use_one(argv: list[str], spawned: bool) -> None:
    ahead = early_worker(build_parser().parse_args(["--scenario", "sqm_w2", *argv]))
    try:
        assert (ahead is not None) == spawned
    finally:
        if ahead is not None:
            ahead.stop()
