"""Where a tick's forward passes run (``--pipeline process|thread``): shared between the main thread and a worker.

The main thread builds tick t's scene graphs (``OnlinePredictor.scene_batches``, the offline scene code). Ticks are
predicted in blocks of ``--tick-group`` consecutive ticks (``sim_bridge.run``: 4), one forward pass per predictor
over a block's scenes (``forward_ticks``): a pass over ~30 vehicles is mostly per-operation overhead, so eight
ticks in one pass cost ~0.7 × eight passes. If the worker has room (fewer than ``PredictionWorker.capacity`` blocks
unanswered), a block's forward passes go to the worker, and the main thread lets SUMO compute the next steps and
observes, scores and buffers them meanwhile; otherwise the main thread runs them itself, right away. Blocks are
made from the tick sequence alone (never from timing) and ticks are registered strictly in tick order
(``TickPipeline``), so whichever side predicted a block, the numbers are the same as without a pipeline; both
cores compute, and the split follows their speeds without any tuning. A block's outputs differ from one pass
per tick by float rounding only (≤ ~3e-7 m, where a small tick alone takes other matrix kernels). Until a worker
process has started (importing torch and PyG, ~3.5 s) every tick is predicted in the main thread; ``sim_bridge.run``
spawns it before importing torch itself (``sim_bridge.worker_process``), so that it is ready by the first tick.

A *thread* shares the GIL with the main thread (the forward pass's Python parts wait for it); a *process*
(spawned, never forked: libsumo and OpenMP already run in the parent) has its own interpreter and core. Over
a pipe it receives the predictors once (pickled by value; compiled there with ``--compile``, traced with ``--jit``),
then one block's scene tensors per message as numpy arrays, and returns the outputs the same way:
multiprocessing's own pickler would move every tensor through a new shared-memory segment (a file descriptor
each), and pickled PyG scenes cost milliseconds per tick. It ignores Ctrl-C (the main process decides when to stop) and exits without interpreter teardown. A
worker that dies costs the ticks it had not answered (at most ``capacity`` blocks); the rest run in the main thread.
"""
from __future__ import annotations

import logging
import os
import pickle
import queue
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

from lagat.baselines import ConstantAcceleration, ConstantVelocity
from lagat.predictors import ModelPredictor, prepare_models
from lagat.scene import plain_batch, pyg_data
from sim_bridge.online import OnlinePredictor, TickPrediction, set_torch_threads
from sim_bridge.worker_process import BOOTED, WorkerProcess, spawn, usable_cores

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


def _timed_forward(online: OnlinePredictor, batches: dict[float, Data]) -> tuple[dict, dict, float]:
    """(raw outputs, failures, seconds) of every predictor's forward pass on one tick."""
    t = time.perf_counter()
    raw, failed = online.forward(batches)
    return raw, failed, time.perf_counter() - t


# Predictors whose output for a node depends on that node's own scene only: ticks may share their forward pass.
# A predictor of one's own may look at a batch as a whole (its size, ``ptr``), so its ticks keep a pass each.
GROUPABLE = (ModelPredictor, ConstantVelocity, ConstantAcceleration)


def groupable(predictors: Sequence) -> bool:
    return all(type(p) in GROUPABLE for p in predictors)


def forward_ticks(online: OnlinePredictor, ticks: list[dict[float, Data]],
                  group: bool) -> list[tuple[dict, dict, float]]:
    """``(raw outputs, failures, seconds)`` of each tick of a block: with ``group``, one forward pass per predictor
    over all of them (their scenes batched as PyG batches them; each tick's seconds its share of the pass by
    vehicles), else one per tick. A failure in a shared pass is a tick's own, so that block is predicted again
    tick by tick: which tick failed, and why, reads as it would have alone."""
    if not group or len(ticks) == 1:
        return [_timed_forward(online, t) for t in ticks]
    t0 = time.perf_counter()
    raw, failed = online.forward({r: merged_scene([t[r] for t in ticks], online.plain) for r in ticks[0]})
    seconds = time.perf_counter() - t0
    if failed:
        return [_timed_forward(online, t) for t in ticks]
    sizes = [int(next(iter(t.values())).num_nodes) for t in ticks]
    answers, start = [], 0
    for n in sizes:
        part = {name: {h: v[start:start + n] for h, v in out.items()} for name, out in raw.items()}
        answers.append((part, {}, seconds * n / sum(sizes)))
        start += n
    return answers


def merged_scene(scenes: list, plain: bool):
    """Several ticks' scenes as one: node and edge fields concatenated, ``edge_index`` offset (``plain_batch``);
    a tick's own ``batch`` / ``ptr`` (two carriageways) are not carried over. A ``Data`` unless ``plain``
    (baselines alone, which never import PyG)."""
    fields = [{**{k: v for k, v in _fields(s).items() if torch.is_tensor(v) and k not in ("batch", "ptr")},
               "num_nodes": int(s.num_nodes)} for s in scenes]
    merged = plain_batch(fields)
    return merged if plain else pyg_data().Data(**vars(merged))


def _fields(scene) -> dict:
    """A scene's fields: a ``Data`` / ``Batch``'s, or a baselines-only run's namespace's."""
    return scene.to_dict() if hasattr(scene, "to_dict") else vars(scene)


def _dumps(obj) -> bytes:
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def _numpy(batches: dict[float, Data]) -> dict[float, tuple[dict, int]]:
    """The batches' tensors as numpy, for the pipe (a ``Data`` / ``Batch``, or a baselines-only run's namespace)."""
    return {r: ({k: v.numpy() for k, v in _fields(b).items() if torch.is_tensor(v)}, int(b.num_nodes))
            for r, b in batches.items()}


def _scenes(wire: dict[float, tuple[dict, int]]) -> dict[float, Data]:
    data = pyg_data().Data       # in the worker: the models it serves import PyG anyway
    return {r: data(**{k: torch.from_numpy(v) for k, v in fields.items()}, num_nodes=n)
            for r, (fields, n) in wire.items()}


def serve(conn: Connection) -> None:
    """The worker process (``sim_bridge.worker_process``): receive the predictors (``pickled_predictors``) and the
    thread count, compile and trace flags (the pipe's first message), compile or trace, report ready, then answer
    one block of ticks per message until ``None``.

    A reader thread takes ticks off the pipe as they come: the main process hands over several before it
    reads an answer, and with both sides blocked sending into a full pipe neither would ever read (a deadlock
    seen on sqm_w1, whose ticks are ~0.2 MB). Answers go out through ``_Outbox``."""
    try:
        pickled, threads, compile, jit = pickle.loads(conn.recv_bytes())
        predictors = [pickle.loads(p) for p in pickled]
    except (EOFError, OSError):      # the main process is gone (or stopped this worker before it had started)
        os._exit(0)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_read, args=(conn, inbox), name="lagat-inbox", daemon=True).start()
    outbox = _Outbox(conn)
    set_torch_threads(threads)
    online = OnlinePredictor(predictors)
    group = groupable(predictors)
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
        answers = [({name: {t: v.numpy() for t, v in o.items()} for name, o in raw.items()}, failed, seconds)
                   for raw, failed, seconds in forward_ticks(online, [_scenes(w) for w in wire], group)]
        outbox.send(_dumps((answers, dict(online.timing))))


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
    predictors answer ~0.3 MB per tick, a block of four ~1.2 MB: more than the pipe holds) goes through a writer
    thread, so the forward passes go on instead of waiting until the main process next reads. A writer for every
    answer made LA-GAT alone (~60 kB answers, which fit the pipe) 2–24 % slower in three alternated sqm_w2 runs of
    one-tick blocks; its blocks of four (~240 kB) take the writer."""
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
    """One worker (thread or process) running every predictor's forward passes of the blocks handed to it."""
    # Unanswered blocks it may hold. When it holds this many the main thread predicts the block itself; enough that
    # the worker's backlog outlasts the main thread's own step plus an inline block, so the worker never idles. With
    # one-tick blocks two were too few (LA-GAT-alone sqm_w2 runs: the worker took 69–70 % of the ticks and the loop
    # ran 5–14 % longer than with three, 75 %); with blocks of four, two rounds of 400 s sqm_w2 runs alternated gave
    # 21.37 / 20.76 s wall with two, 19.21 / 19.85 with three, 18.87 / 18.75 with four, 18.41 / 19.18 with six.
    capacity = 4

    def __init__(self, online: OnlinePredictor, mode: str, threads: int | None = None, compile: bool = False,
                 jit: bool = False, process: WorkerProcess | None = None) -> None:
        """``process``: a worker process spawned earlier (``sim_bridge.worker_process.spawn``), adopted here; a new
        one is spawned without it (mode ``"process"`` only)."""
        if mode not in PIPELINE_MODES:
            raise ValueError(f"pipeline mode {mode!r} not in {PIPELINE_MODES}")
        if process is not None and mode != "process":
            raise ValueError(f"a worker process given to a {mode!r} pipeline")
        self.t_spawn = time.perf_counter() if process is None else process.t_spawn
        self.start_s: float | None = None        # spawn → ready (the main thread predicted meanwhile)
        self.compile_s: dict[str, float] = {}     # the worker's own compile / trace seconds (process)
        self.timing: dict[str, float] = {}        # the worker's cumulative forward seconds per predictor
        self.unanswered: deque[list[PendingPrediction]] = deque()    # blocks, oldest first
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
            try:
                pickled = _dumps((pickled_predictors(online.predictors), threads, compile, jit))
            except ValueError:
                if process is not None:
                    process.stop()
                raise
            spawned = process if process is not None else spawn()
            spawned.adopted = True
            self.process, self.conn = spawned.process, spawned.conn
            # from a thread: the worker reads them once it has imported torch (seconds, which this process spends
            # predicting the ticks itself), and they are more than the pipe holds
            self._sender = threading.Thread(target=_send_quietly, args=(self.conn, pickled),
                                            name="lagat-predictors", daemon=True)
            self._sender.start()

    @property
    def ready(self) -> bool:
        return self.start_s is not None

    def has_room(self) -> bool:
        """Ready and holding fewer than ``capacity`` unanswered blocks (answers that arrived are taken first)."""
        self.poll()
        return self.ready and len(self.unanswered) < self.capacity

    def poll(self, block: bool = False) -> None:
        """Take the ready message and every answer that has arrived, without waiting unless ``block`` (then
        for the oldest unanswered block). Raises RuntimeError when the process died."""
        if self.pool is not None:
            while self.unanswered and (self.unanswered[0][0].future.done() or block):
                ticks = self.unanswered.popleft()
                for p, answer in zip(ticks, ticks[0].future.result()):
                    p.answer = answer
                block = False
            return
        while not self.ready and (block or self.conn.poll()):
            message = self._recv()
            if message == BOOTED:        # a preloading worker's imports are done: the ready message follows
                continue
            self.compile_s = pickle.loads(message)
            self.start_s = time.perf_counter() - self.t_spawn
        while self.unanswered and (block or self.conn.poll()):
            answers, self.timing = pickle.loads(self._recv(ANSWER_TIMEOUT_S))
            for p, (out, failed, seconds) in zip(self.unanswered.popleft(), answers):
                raw = {name: {t: torch.from_numpy(v) for t, v in o.items()} for name, o in out.items()}
                p.answer = (raw, failed, seconds)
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

    def submit(self, ticks: list[PendingPrediction]) -> None:
        """Hand a block's forward passes over (OSError when the process is gone)."""
        if self.pool is not None:
            future = self.pool.submit(forward_ticks, self.online, [p.batches for p in ticks],
                                      groupable(self.online.predictors))
            for p in ticks:
                p.future = future
        else:
            self.conn.send_bytes(_dumps([_numpy(p.batches) for p in ticks]))
        for p in ticks:
            p.in_worker = True
        self.unanswered.append(ticks)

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
    """Prediction ticks in tick order, in blocks of ``group`` ticks, each block predicted by the worker when it
    has room and here otherwise.

    ``put`` builds a tick's scenes and adds it to the forming block, which is predicted (or handed over) once it
    holds ``group`` ticks; ``collect``, called once per step, hands over a forming block whose first tick was put
    ``max_form_steps`` steps ago (or when ``final``), then returns the ticks that are done, oldest first, stopping
    at the first one not predicted yet — it waits for one in the worker only when it was put ``max_lag_steps``
    steps ago, or when ``final``. Without a worker every block is predicted when it is complete.
    """
    # A tick's 5 s future spans 50 frames and the scorer's ring keeps 51: registered within 40 steps of being
    # made, a tick is scored exactly however late; a slow worker makes the main process wait, never loses one.
    max_lag_steps = 40
    # A block is handed over at the latest this many steps after its first tick (with --predict-every 5, four
    # ticks of a --tick-group 8): leaves the worker half the lag the scoring allows.
    max_form_steps = 20

    def __init__(self, online: OnlinePredictor, worker: PredictionWorker | None = None, group: int = 1) -> None:
        if isinstance(group, bool) or not isinstance(group, int) or group < 1:
            raise ValueError(f"tick group {group!r} is not a whole number >= 1")
        self.online = online
        self.worker = worker
        self.group = group
        self.groupable = groupable(online.predictors)
        self.forming: list[PendingPrediction] = []
        self.queue: deque[PendingPrediction] = deque()
        self.steps = 0                   # collect calls so far (one per simulation step)
        self.in_worker = 0               # ticks the worker predicted
        self.before_ready = 0            # ticks predicted here while the worker was still starting
        self.worker_failed: str | None = None
        self.worker_timing: dict[str, float] = {}

    def put(self, job: tuple, windows: list, frame: int) -> None:
        t = time.perf_counter()
        batches = self.online.scene_batches(windows) if windows else {}
        p = PendingPrediction(job, windows, batches, frame, time.perf_counter() - t, step=self.steps)
        if not batches:
            p.answer = ({}, {}, 0.0)
        else:
            self.forming.append(p)
        self.queue.append(p)
        if len(self.forming) >= self.group:
            self._hand_over()

    def _hand_over(self) -> None:
        """The forming block to the worker when it has room, else predicted here."""
        ticks, self.forming = self.forming, []
        try:
            if self.worker is not None and self.worker.has_room():
                self.worker.submit(ticks)
                self.in_worker += len(ticks)
        except (OSError, RuntimeError) as exc:   # the worker is gone: its ticks are lost, this block runs here
            self._lose_worker(exc)
        if not ticks[0].in_worker:
            if self.worker is not None and not self.worker.ready:
                self.before_ready += len(ticks)
            for p, answer in zip(ticks, forward_ticks(self.online, [p.batches for p in ticks], self.groupable)):
                p.answer = answer

    def collect(self, final: bool = False) -> list[tuple[tuple, TickPrediction | None, float, str | None]]:
        """``(job, tick or None, seconds on scenes and forward passes, why it was lost or None)`` of the ticks
        that are done, in tick order."""
        self.steps += 1
        if self.forming and (final or self.steps - self.forming[0].step >= self.max_form_steps):
            self._hand_over()
        done = []
        while self.queue:
            p = self.queue[0]
            if p.answer is None and p.lost is None:
                if not p.in_worker:      # in the forming block
                    break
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
        for p in (p for ticks in self.worker.unanswered for p in ticks):
            p.lost = self.worker_failed
        self.worker.unanswered.clear()
        self.worker.shutdown()
        self.worker = None

    def shutdown(self) -> None:
        if self.worker is not None:
            self.worker.shutdown()
