"""Where a tick's forward passes run (``--pipeline process|thread``): shared between the main thread and a worker.

The main thread builds tick t's scene graphs (``OnlinePredictor.scene_batches``, the offline scene code). If the
worker has room (fewer than ``PredictionWorker.capacity`` ticks unanswered), the tick's forward passes
(``OnlinePredictor.forward``) go to the worker, and the main thread lets SUMO compute step t+1 and observes,
scores and buffers it meanwhile; otherwise the main thread runs them itself, right away. Ticks are registered
strictly in tick order (``TickPipeline``), so whichever side predicted a tick, the numbers are the same as
without a pipeline; both cores compute, and the split follows their speeds without any tuning. Until a worker
process has started (importing torch and PyG, ~3 s) every tick is predicted in the main thread, so its
start-up costs no wall time.

A *thread* shares the GIL with the main thread (the forward pass's Python parts wait for it); a *process*
(spawned, never forked: libsumo and OpenMP already run in the parent) has its own interpreter and core. Over
a pipe it receives the predictors once (pickled by value; compiled there with ``--compile``, traced with ``--jit``), then one tick's
scene tensors per message as numpy arrays, and returns the outputs the same way: multiprocessing's own pickler
would move every tensor through a new shared-memory segment (a file descriptor each), and pickled PyG scenes
cost milliseconds per tick. It ignores Ctrl-C (the main process decides when to stop) and exits without interpreter teardown. A
worker that dies costs the ticks it had not answered (at most ``capacity``); the rest run in the main thread.
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import queue
import signal
import sys
import threading
import time
import warnings
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Sequence

import torch

from lagat.predictors import prepare_models
from lagat.scene import pyg_data
from sim_bridge.online import OnlinePredictor, TickPrediction, set_torch_threads

if TYPE_CHECKING:
    from torch_geometric.data import Data

log = logging.getLogger(__name__)
PIPELINE_MODES = ("thread", "process")
ANSWER_TIMEOUT_S = 60.0     # a tick's forward passes take milliseconds: a worker silent this long is hung
PIPELINE_CHOICES = ("auto", "process", "thread", "off")


def resolve_pipeline(choice: str | None, predictors: Sequence) -> str | None:
    """The worker mode a ``--pipeline`` choice means here (None = inline). ``"auto"`` (the CLI default) is a
    worker process when this process may use two or more cores and a trained model predicts — baselines alone
    are too cheap to be worth a second process."""
    if choice not in (None, *PIPELINE_CHOICES):
        raise ValueError(f"pipeline {choice!r} not in {PIPELINE_CHOICES}")
    if choice in (None, "off"):
        return None
    if choice != "auto":
        return choice
    from lagat.predictors import ModelPredictor
    return "process" if usable_cores() >= 2 and any(isinstance(p, ModelPredictor) for p in predictors) else None


def usable_cores() -> int:
    """CPUs this process may run on (its affinity mask, e.g. under a batch scheduler), not the machine's."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _timed_forward(online: OnlinePredictor, batches: dict[float, Data]) -> tuple[dict, dict, float]:
    """(raw outputs, failures, seconds) of every predictor's forward pass on one tick."""
    t = time.perf_counter()
    raw, failed = online.forward(batches)
    return raw, failed, time.perf_counter() - t


def _dumps(obj) -> bytes:
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def _numpy(batches: dict[float, Data]) -> dict[float, tuple[dict, int]]:
    """The batches' tensors as numpy, for the pipe (a ``Data`` / ``Batch``, or a baselines-only run's namespace)."""
    return {r: ({k: v.numpy() for k, v in (b.to_dict() if hasattr(b, "to_dict") else vars(b)).items()
                 if torch.is_tensor(v)}, int(b.num_nodes))
            for r, b in batches.items()}


def _scenes(wire: dict[float, tuple[dict, int]]) -> dict[float, Data]:
    data = pyg_data().Data       # in the worker: the models it serves import PyG anyway
    return {r: data(**{k: torch.from_numpy(v) for k, v in fields.items()}, num_nodes=n)
            for r, (fields, n) in wire.items()}


def _serve(conn: Connection, threads: int | None, compile: bool, jit: bool) -> None:
    """The worker process: receive the predictors (``pickled_predictors``, the pipe's first message), compile or trace,
    report ready, then answer one tick per message until ``None``.

    A reader thread takes ticks off the pipe as they come: the main process hands over several before it
    reads an answer, and with both sides blocked sending into a full pipe neither would ever read (a deadlock
    seen on sqm_w1, whose ticks are ~0.2 MB). Answers go out through ``_Outbox``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        predictors = [pickle.loads(p) for p in pickle.loads(conn.recv_bytes())]
    except (EOFError, OSError):      # the main process is gone (or stopped this worker before it had started)
        os._exit(0)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_read, args=(conn, inbox), name="lagat-inbox", daemon=True).start()
    outbox = _Outbox(conn)
    set_torch_threads(threads)
    online = OnlinePredictor(predictors)
    outbox.send(_dumps(prepare_models(predictors, compile, jit)))
    while True:
        wire = inbox.get()
        if wire is None:
            outbox.close()
            conn.close()
            lane_gat = sys.modules.get("lagat.lane_gat")   # only where a graph model was built: not imported
            if lane_gat is not None:                      # for it (baselines alone never load PyG)
                lane_gat.remove_template_sources()        # atexit does not run after os._exit
            os._exit(0)      # nothing to flush; skips ~1 s of interpreter and torch teardown
        raw, failed, seconds = _timed_forward(online, _scenes(wire))
        out = {name: {t: v.numpy() for t, v in o.items()} for name, o in raw.items()}
        outbox.send(_dumps((out, failed, seconds, dict(online.timing))))


def _read(conn: Connection, inbox: queue.SimpleQueue) -> None:
    """The worker's reader thread: every message into ``inbox``; ``None`` (stop) also when the pipe closes."""
    while True:
        try:
            wire = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            wire = None
        inbox.put(wire)
        if wire is None:
            return


class _Outbox:
    """The worker's answers, in order. A small one is sent directly; a large one (the main job's five
    predictors answer ~0.3 MB per tick, more than the pipe holds) goes through a writer thread, so the
    forward passes go on instead of waiting until the main process next reads. A writer for every answer
    made LA-GAT alone (~60 kB answers, which fit the pipe) 2–24 % slower in three alternated sqm_w2 runs."""
    direct_max = 96 * 1024

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.pending = 0                 # answers queued or being sent by the writer
        self.writer = threading.Thread(target=self._write, name="lagat-outbox", daemon=True)
        self.writer.start()

    def send(self, data: bytes) -> None:
        with self.lock:
            direct = self.pending == 0 and len(data) <= self.direct_max   # never overtakes a queued answer
            self.pending += not direct
        if direct:
            self.conn.send_bytes(data)
        else:
            self.queue.put(data)

    def _write(self) -> None:
        while (data := self.queue.get()) is not None:
            try:
                self.conn.send_bytes(data)
            except OSError:          # the main process is gone
                return
            with self.lock:
                self.pending -= 1

    def close(self) -> None:
        self.queue.put(None)
        self.writer.join(timeout=10)


@dataclass
class PendingPrediction:
    """A tick on its way: its windows and scenes stay in the main process whoever runs the forward passes."""
    job: tuple                       # the caller's, handed back with the result
    windows: list
    batches: dict[float, Data]
    frame: int
    scene_s: float
    step: int = 0                    # TickPipeline's step count when it was put
    answer: tuple | None = None      # (raw, failed, seconds) once predicted
    in_worker: bool = False
    future: Future | None = None     # thread worker; a process answers on the pipe in submission order
    lost: str | None = None          # why the worker never answered (it died)


class PredictionWorker:
    """One worker (thread or process) running every predictor's forward passes of the ticks handed to it."""
    # Unanswered ticks it may hold. When it holds this many the main thread predicts the tick itself; with three
    # the worker's backlog outlasts the main thread's own step plus an inline tick, so the worker never idles
    # (with two it did: on LA-GAT-alone sqm_w2 runs it took 69–70 % of the ticks, and the loop 5–14 % longer
    # than with three, 75 %).
    capacity = 3

    def __init__(self, online: OnlinePredictor, mode: str, threads: int | None = None, compile: bool = False,
                 jit: bool = False) -> None:
        if mode not in PIPELINE_MODES:
            raise ValueError(f"pipeline mode {mode!r} not in {PIPELINE_MODES}")
        self.t_spawn = time.perf_counter()
        self.start_s: float | None = None        # spawn → ready (the main thread predicted meanwhile)
        self.compile_s: dict[str, float] = {}     # the worker's own compile / trace seconds (process)
        self.timing: dict[str, float] = {}        # the worker's cumulative forward seconds per predictor
        self.unanswered: deque[PendingPrediction] = deque()
        self.closed = False
        self.peak_rss_mib: float | None = None    # the process's VmHWM, read when it is stopped
        self.pool: ThreadPoolExecutor | None = None
        self.process = None
        if mode == "thread":   # its own OnlinePredictor (same predictor objects): timings are not shared
            self.online = OnlinePredictor(online.predictors, online.default_r_max)
            self.timing = self.online.timing
            self.pool = ThreadPoolExecutor(1, thread_name_prefix="lagat-predict")
            self.start_s = 0.0
        else:
            pickled = _dumps(pickled_predictors(online.predictors))
            ctx = multiprocessing.get_context("spawn")
            self.conn, child = ctx.Pipe()
            self.process = ctx.Process(target=_serve, args=(child, threads, compile, jit), name="lagat-predict",
                                       daemon=True)
            self.process.start()
            child.close()
            # from a thread: the worker reads them once it has imported torch (seconds, which this process spends
            # predicting the ticks itself), and they are more than the pipe holds
            self._sender = threading.Thread(target=_send_quietly, args=(self.conn, pickled),
                                            name="lagat-predictors", daemon=True)
            self._sender.start()

    @property
    def ready(self) -> bool:
        return self.start_s is not None

    def has_room(self) -> bool:
        """Ready and holding fewer than ``capacity`` unanswered ticks (answers that arrived are taken first)."""
        self.poll()
        return self.ready and len(self.unanswered) < self.capacity

    def poll(self, block: bool = False) -> None:
        """Take the ready message and every answer that has arrived, without waiting unless ``block`` (then
        for the oldest unanswered tick). Raises RuntimeError when the process died."""
        if self.pool is not None:
            while self.unanswered and (self.unanswered[0].future.done() or block):
                p = self.unanswered.popleft()
                p.answer = p.future.result()
                block = False
            return
        while not self.ready and (block or self.conn.poll()):
            self.compile_s = pickle.loads(self._recv())
            self.start_s = time.perf_counter() - self.t_spawn
        while self.unanswered and (block or self.conn.poll()):
            out, failed, seconds, self.timing = pickle.loads(self._recv(ANSWER_TIMEOUT_S))
            raw = {name: {t: torch.from_numpy(v) for t, v in o.items()} for name, o in out.items()}
            self.unanswered.popleft().answer = (raw, failed, seconds)
            block = False

    def _recv(self, timeout_s: float | None = None) -> bytes:
        """The next message; RuntimeError when the process died, or gave none for ``timeout_s`` (hung)."""
        waited = 0.0
        try:
            while not self.conn.poll(1.0):
                waited += 1.0
                if not self.process.is_alive():
                    raise EOFError
                if timeout_s is not None and waited >= timeout_s:
                    raise RuntimeError(f"prediction worker process gave no answer for {timeout_s:g} s (hung)")
            return self.conn.recv_bytes()
        except (EOFError, OSError):
            raise RuntimeError(f"prediction worker process died (exit code {self.process.exitcode})") from None

    def submit(self, pending: PendingPrediction) -> None:
        """Hand a tick's forward passes over (OSError when the process is gone)."""
        if self.pool is not None:
            pending.future = self.pool.submit(_timed_forward, self.online, pending.batches)
        else:
            self.conn.send_bytes(_dumps(_numpy(pending.batches)))
        pending.in_worker = True
        self.unanswered.append(pending)

    def shutdown(self) -> None:
        """Stop the worker (idempotent)."""
        if self.closed:
            return
        self.closed = True
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            return
        self.peak_rss_mib = _peak_rss_mib(self.process.pid)
        if not self.ready:       # still starting (a short run): it holds no tick, so no need to wait for it
            self.process.kill()
        try:
            self.conn.send_bytes(_dumps(None))
        except OSError:          # already gone
            pass
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()      # reaped, not left a zombie until multiprocessing's next clean-up
        # a worker stopped before it took the predictors leaves their sender mid-write: with nobody reading the
        # pipe now its write fails at once (OSError). Closing the pipe under it instead made it write to a closed
        # handle (a TypeError traceback on stderr, "Exception in thread lagat-predictors", after short runs) or
        # to whatever file reused the descriptor number meanwhile
        self._sender.join(timeout=10)
        self.conn.close()


def _send_quietly(conn: Connection, data: bytes) -> None:
    """``conn.send_bytes(data)``, where a worker that died or was stopped first just does not take it."""
    try:
        conn.send_bytes(data)
    except OSError:
        pass


def pickled_predictors(predictors: Sequence) -> list[bytes]:
    """Each predictor as the worker process receives it: pickled here, by value, and sent over the pipe. Handed to
    the process as its arguments, multiprocessing's pickler moved every weight tensor through a shared-memory
    segment, each with a file descriptor until the worker took it (~120 tensors for the main job's three models):
    under a ``ulimit -n`` of 64 the run ended in a traceback before SUMO started ("Too many open files"). One that
    cannot be pickled (a predictor of one's own whose class is local to a function, or that holds a lambda) is a
    ``ValueError`` naming it, not a traceback."""
    pickled = []
    for p in predictors:
        try:
            pickled.append(_dumps(p))
        except Exception as exc:    # PicklingError, or AttributeError / TypeError for local classes and locks
            raise ValueError(f"predictor {p.name!r} cannot be sent to the worker process ({type(exc).__name__}: "
                             f"{exc}); define its class at module level, or run with --pipeline off") from exc
    return pickled


def _peak_rss_mib(pid: int) -> float | None:
    """A live process's peak resident memory (Linux ``VmHWM``), None where it cannot be read."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return next(int(line.split()[1]) / 1024.0 for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration, ValueError):
        return None


class TickPipeline:
    """Prediction ticks in tick order, each predicted by the worker when it has room and here otherwise.

    ``put`` builds a tick's scenes and predicts it (or hands it over); ``collect``, called once per step,
    returns the ticks that are done, oldest first, stopping at the first one still in the worker — it waits
    for that one only when it was put ``max_lag_steps`` steps ago, or when ``final``. Without a worker every
    tick is predicted in ``put``.
    """
    # A tick's 5 s future spans 50 frames and the scorer's ring keeps 51: registered within 40 steps of being
    # made, a tick is scored exactly however late; a slow worker makes the main process wait, never loses one.
    max_lag_steps = 40

    def __init__(self, online: OnlinePredictor, worker: PredictionWorker | None = None) -> None:
        self.online = online
        self.worker = worker
        self.queue: deque[PendingPrediction] = deque()
        self.steps = 0                   # collect calls so far (one per simulation step)
        self.in_worker = 0               # ticks the worker predicted
        self.worker_failed: str | None = None
        self.worker_timing: dict[str, float] = {}

    def put(self, job: tuple, windows: list, frame: int) -> None:
        t = time.perf_counter()
        batches = self.online.scene_batches(windows) if windows else {}
        p = PendingPrediction(job, windows, batches, frame, time.perf_counter() - t, step=self.steps)
        if not batches:
            p.answer = ({}, {}, 0.0)
        else:
            try:
                if self.worker is not None and self.worker.has_room():
                    self.worker.submit(p)
                    self.in_worker += 1
            except (OSError, RuntimeError) as exc:   # the worker is gone: its ticks are lost, this one runs here
                self._lose_worker(exc)
            if not p.in_worker:
                p.answer = _timed_forward(self.online, batches)
        self.queue.append(p)

    def collect(self, final: bool = False) -> list[tuple[tuple, TickPrediction | None, float, str | None]]:
        """``(job, tick or None, seconds on scenes and forward passes, why it was lost or None)`` of the ticks
        that are done, in tick order."""
        self.steps += 1
        done = []
        while self.queue:
            p = self.queue[0]
            if p.answer is None and p.lost is None:
                wait = final or self.steps - p.step >= self.max_lag_steps
                try:
                    self.worker.poll(block=wait)
                except RuntimeError as exc:
                    self._lose_worker(exc)
                if p.answer is None and p.lost is None:
                    break
            self.queue.popleft()
            if p.lost is not None:
                done.append((p.job, None, p.scene_s, p.lost))
                continue
            raw, failed, seconds = p.answer
            tick = self.online.tick(p.windows, p.batches, raw, failed, p.frame) if p.batches else None
            done.append((p.job, tick, p.scene_s + seconds, None))
        return done

    def forward_timing(self) -> dict[str, float]:
        """Seconds per stage ("scenes", then each predictor's forward passes), wherever they ran."""
        if self.worker is not None:
            self.worker_timing = dict(self.worker.timing)
        return {k: v + self.worker_timing.get(k, 0.0) for k, v in self.online.timing.items()}

    def _lose_worker(self, exc: BaseException) -> None:
        """A failed worker is not fatal: the ticks it had not answered are lost, the rest run here."""
        self.worker_failed = f"{type(exc).__name__}: {exc}"
        msg = f"prediction worker failed ({self.worker_failed}); predicting inline from here on"
        log.warning(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=4)
        self.worker_timing = dict(self.worker.timing)    # its last cumulative forward seconds
        for p in self.worker.unanswered:
            p.lost = self.worker_failed
        self.worker.unanswered.clear()
        self.worker.shutdown()
        self.worker = None

    def shutdown(self) -> None:
        if self.worker is not None:
            self.worker.shutdown()
