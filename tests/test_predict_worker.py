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
            worker.submit([p])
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
        worker.submit([PendingPrediction((0,), [], {online.default_r_max: synthetic_scene(n=5, seed=1)}, 0, 0.0)])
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
        worker.submit([tick])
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



def _ticks(r_max: float) -> list[dict]:
    """Ticks of several sizes (one vehicle; 1 to 30), one of two carriageways (a ``Batch`` with its own ``batch`` /
    ``ptr``, as every sqm_w1 tick is)."""
    from torch_geometric.data import Batch
    scenes = [synthetic_scene(n=n, seed=s, accel_std=0.5, drift=0.3) for n, s in ((12, 1), (1, 2), (30, 3), (7, 4))]
    scenes.append(Batch.from_data_list([synthetic_scene(n=9, seed=5), synthetic_scene(n=14, seed=6)]))
    return [{r_max: s} for s in scenes]


def _close(a: dict, b: dict, atol: float = 0.0) -> bool:
    return a.keys() == b.keys() and all(a[n].keys() == b[n].keys() for n in a) and \
        all(torch.allclose(a[n][t], b[n][t], rtol=0.0, atol=atol) for n in a for t in a[n])


def _models():
    from lagat.baselines import ConstantAcceleration
    from lagat.model import LAGAT, ModelConfig
    from lagat.predictors import ModelPredictor
    torch.manual_seed(0)
    return [ModelPredictor(LAGAT(), r_max=30.0), ModelPredictor(LAGAT(ModelConfig(kind="lstm")), name="lstm",
                                                                 r_max=30.0), ConstantVelocity(), ConstantAcceleration()]


def test_a_block_of_ticks_in_one_forward_pass_predicts_each_tick_as_its_own_pass_does() -> None:
    """``--tick-group``: one pass per predictor over a block's scenes; each tick's outputs are its own pass's up to
    float rounding (a lone small tick takes other matrix kernels; measured ≤ 3e-7 m), its seconds its share."""
    from sim_bridge.predict_worker import forward_ticks, groupable
    online = OnlinePredictor(_models())
    assert groupable(online.predictors)
    ticks = _ticks(30.0)
    alone = forward_ticks(online, ticks, group=False)
    together = forward_ticks(online, ticks, group=True)
    assert len(together) == len(ticks)
    for (raw, failed, seconds), (raw1, failed1, _) in zip(together, alone):
        assert not failed and not failed1 and seconds > 0
        assert _close(raw, raw1, atol=1e-5)
    assert forward_ticks(online, ticks, group=True)[2][0]["lagat"][50].equal(together[2][0]["lagat"][50])


def test_a_failure_in_a_shared_pass_stays_the_failing_ticks_own() -> None:
    """A tick whose history holds a NaN makes the shared pass non-finite: that block is predicted again tick by
    tick, so only that tick is reported failed and the others get their own passes' outputs."""
    from sim_bridge.predict_worker import forward_ticks
    online = OnlinePredictor(_models()[:1])
    ticks = _ticks(30.0)
    ticks[2][30.0].hist[3, -1, 0] = float("nan")
    answers = forward_ticks(online, ticks, group=True)
    assert [bool(failed) for _, failed, _ in answers] == [False, False, True, False, False]
    assert "non-finite" in answers[2][1]["lagat"]
    for k in (0, 1, 3, 4):
        assert _close(answers[k][0], forward_ticks(online, [ticks[k]], group=False)[0][0])


def test_a_predictor_of_ones_own_is_never_grouped() -> None:
    """It may read a batch as a whole (its size, ``ptr``): its ticks keep a pass each."""
    from sim_bridge.predict_worker import groupable

    class Own(ConstantVelocity):
        name = "own"
    assert groupable([ConstantVelocity()]) and not groupable([ConstantVelocity(), Own()])


@pytest.mark.parametrize("mode", ["process", "thread"])
def test_blocks_predicted_in_the_worker_equal_those_predicted_here(mode: str) -> None:
    """Blocks of three ticks handed over faster than the worker predicts (one answer message per block): each
    tick's outputs equal, bit for bit, those of the same block predicted in this process."""
    from sim_bridge.predict_worker import forward_ticks
    online = OnlinePredictor(_models()[:3])
    ticks = _ticks(30.0)
    blocks = [ticks[0:3], ticks[3:5], ticks[1:4]]
    worker = PredictionWorker(online, mode)
    try:
        while not worker.ready:
            worker.poll(block=True)
        pending = [[PendingPrediction((i,), [], t, i, 0.0) for t in b] for i, b in enumerate(blocks)]
        for block in pending:
            worker.submit(block)
        while worker.unanswered:
            worker.poll(block=True)
    finally:
        worker.shutdown()
    for block, sent in zip(blocks, pending):
        for (raw, failed, _), p in zip(forward_ticks(online, block, group=True), sent):
            assert not failed and not p.answer[1] and _close(p.answer[0], raw)
