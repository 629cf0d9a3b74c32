"""The prediction worker process on its own: large ticks handed over faster than answers are read."""
from __future__ import annotations

import signal

import pytest
import torch

from lagat.baselines import ConstantVelocity
from lagat.synthetic import synthetic_scene
from sim_bridge.online import OnlinePredictor
from sim_bridge.predict_worker import PendingPrediction, PredictionWorker


def _alarm(signum, frame):
    raise TimeoutError("prediction worker deadlocked")


def test_many_large_ticks_in_flight_do_not_deadlock_the_pipe() -> None:
    """Several ~0.5 MB ticks sent before any ~0.7 MB answer is read: both directions overflow the pipe's
    buffer, which deadlocked when the worker read its next tick only after sending the previous answer."""
    online = OnlinePredictor([ConstantVelocity()])
    scene = synthetic_scene(n=400, seed=3)
    worker = PredictionWorker(online, "process")
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(60)
    try:
        while not worker.ready:
            worker.poll(block=True)
        ticks = [PendingPrediction((i,), [], {online.default_r_max: scene}, i, 0.0) for i in range(6)]
        for p in ticks:
            worker.submit(p)
        while worker.unanswered:
            worker.poll(block=True)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
        if worker.unanswered:       # deadlocked: a stop message would block too
            worker.process.kill()
        worker.shutdown()
    expected = online.forward({online.default_r_max: scene})[0]["cv"]
    for p in ticks:
        raw, failed, _ = p.answer
        assert not failed and all(torch.equal(raw["cv"][t], expected[t]) for t in expected)


def test_a_worker_mode_must_be_known() -> None:
    with pytest.raises(ValueError, match="pipeline mode"):
        PredictionWorker(OnlinePredictor([ConstantVelocity()]), "gpu")


def test_a_hung_worker_is_given_up_instead_of_waited_for_for_ever(monkeypatch) -> None:
    """A worker process that is alive but silent (stopped here with SIGSTOP) raises after ANSWER_TIMEOUT_S,
    which the pipeline treats as a lost worker (its ticks lost, the run goes on inline)."""
    import os
    import sim_bridge.predict_worker as pw
    monkeypatch.setattr(pw, "ANSWER_TIMEOUT_S", 2.0)
    online = OnlinePredictor([ConstantVelocity()])
    worker = PredictionWorker(online, "process")
    try:
        while not worker.ready:
            worker.poll(block=True)
        os.kill(worker.process.pid, signal.SIGSTOP)
        worker.submit(PendingPrediction((0,), [], {online.default_r_max: synthetic_scene(n=5, seed=1)}, 0, 0.0))
        with pytest.raises(RuntimeError, match=r"gave no answer for 2 s \(hung\)"):
            worker.poll(block=True)
    finally:
        worker.process.kill()
        worker.shutdown()


def test_the_worker_starts_under_a_low_open_file_limit() -> None:
    """A model handed to the worker process: multiprocessing's pickler moved each of its 47 weight tensors through
    a shared-memory segment with a file descriptor of its own (~120 for the main job's three models), so under a
    ``ulimit -n`` of 64 the run ended in a "Too many open files" traceback before SUMO started. Now it crosses
    pickled, by value."""
    import os
    import resource
    from lagat.predictors import load_predictor
    online = OnlinePredictor([load_predictor("lagat")])
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (len(os.listdir("/proc/self/fd")) + 32, hard))
    try:
        worker = PredictionWorker(online, "process")     # raised here; that the worker predicts: test_closed_loop
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    worker.process.kill()                                # not waited for: its start-up (importing torch) takes seconds
    worker.shutdown()


def test_a_worker_process_traces_its_own_copies_with_jit_and_predicts_bit_for_bit() -> None:
    """``--jit`` in the worker: the predictors arrive pickled (eager: a trace does not pickle) and are traced
    there before it reports ready (its seconds in ``compile_s``); its answers equal the eager model's exactly."""
    from lagat.model import LAGAT
    from lagat.predictors import ModelPredictor
    torch.manual_seed(0)
    online = OnlinePredictor([ModelPredictor(LAGAT(), r_max=30.0)])
    scene = synthetic_scene(n=12, seed=4)
    worker = PredictionWorker(online, "process", jit=True)
    try:
        while not worker.ready:
            worker.poll(block=True)
        tick = PendingPrediction((0,), [], {30.0: scene}, 0, 0.0)
        worker.submit(tick)
        worker.poll(block=True)
    finally:
        worker.shutdown()
    assert worker.compile_s["lagat"] > 0 and online.predictors[0].jit_s is None   # traced there, not here
    raw, failed, _ = tick.answer
    expected = online.forward({30.0: scene})[0]["lagat"]
    assert not failed and all(torch.equal(raw["lagat"][t], expected[t]) for t in expected)


def test_a_worker_stopped_before_it_took_the_predictors_leaves_no_sender_writing_to_its_pipe(monkeypatch) -> None:
    """A run shorter than the worker's start-up (importing torch) stops it while the thread sending it the
    predictors (more than the pipe holds) is mid-write. The pipe was closed under that thread: it then wrote to a
    closed handle ("Exception in thread lagat-predictors ... TypeError" on stderr, after 1 in 10 short runs on a
    loaded machine) or to whatever file had reused the descriptor number. Now the sender has ended when
    ``shutdown`` returns, without an error."""
    import threading
    from lagat.predictors import load_predictor
    errors: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: errors.append(args.exc_value))
    online = OnlinePredictor([load_predictor("lagat")])
    for _ in range(8):
        worker = PredictionWorker(online, "process")
        worker.shutdown()
        assert not worker.process.is_alive()
        assert not [t for t in threading.enumerate() if t.name == "lagat-predictors"]
    assert errors == []


def test_a_worker_process_leaves_no_pyg_template_sources_in_the_temp_dir(monkeypatch, tmp_path) -> None:
    """The worker unpickles the model, for which PyG writes two modules' sources into the temp dir (never removed);
    it ends with ``os._exit``, so no exit handler removed them either: each run with the pipeline left two files."""
    from lagat.predictors import load_predictor
    monkeypatch.setenv("TMPDIR", str(tmp_path))          # the spawned worker's temp dir
    worker = PredictionWorker(OnlinePredictor([load_predictor("lagat")]), "process")
    try:
        while not worker.ready:
            worker.poll(block=True)
    finally:
        worker.shutdown()
    assert not worker.process.is_alive()
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith("torch_geometric")]
