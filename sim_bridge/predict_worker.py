"""Where a pipelined tick's forward passes run (``--pipeline process|thread``): a worker process or thread.

The main thread builds tick t's scene graphs (``OnlinePredictor.scene_batches``, the offline scene code) and
hands them to the worker, which runs the forward passes (``OnlinePredictor.forward``) while the main thread
lets SUMO compute step t+1 and observes, scores and buffers it; the observer queues tick t+1 before it
collects tick t, and the numbers are the same as without a pipeline. With several trained models the process
worker takes every other one (the first, third, …) and the main thread runs the rest and the baselines right
after handing the tick over, so both cores compute. A *thread* shares the GIL with the main thread (the
forward pass's Python parts wait for it); a *process* (spawned, never forked: libsumo and OpenMP already run
in the parent) has its own interpreter and core. It receives its predictors once (pickled; compiled there with
``--compile``), then one tick's scene tensors per step as numpy arrays over a pipe, and returns the outputs
the same way: multiprocessing's own pickler would move every tensor through a new shared-memory segment, and
pickled PyG scenes cost milliseconds per tick. The worker ignores Ctrl-C (the main process decides when to
stop) and exits without interpreter teardown.
"""
from __future__ import annotations

import multiprocessing
import os
import pickle
import signal
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Sequence

import torch
from torch_geometric.data import Data

from sim_bridge.online import OnlinePredictor, TickPrediction, set_torch_threads

PIPELINE_MODES = ("thread", "process")
PIPELINE_CHOICES = ("auto", "process", "thread", "off")


def resolve_pipeline(choice: str | None, predictors: Sequence) -> str | None:
    """The worker mode a ``--pipeline`` choice means here (None = inline). ``"auto"`` (the CLI default) is a
    worker process when this process may use two or more cores and a trained model predicts — a baseline's
    forward pass is too cheap to repay the worker's ~3 s start-up."""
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


def timed_predict(online: OnlinePredictor, windows, fidx: int) -> tuple[TickPrediction | None, float]:
    """(tick, seconds) of one tick predicted inline."""
    t = time.perf_counter()
    return online.predict(windows, fidx), time.perf_counter() - t


def _timed_forward(online: OnlinePredictor, batches: dict[float, Data],
                   predictors: Sequence | None = None) -> tuple[dict, dict, float]:
    t = time.perf_counter()
    raw, failed = online.forward(batches, predictors)
    return raw, failed, time.perf_counter() - t


def _dumps(obj) -> bytes:
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def _numpy(batches: dict[float, Data]) -> dict[float, tuple[dict, int]]:
    return {r: ({k: v.numpy() for k, v in b.to_dict().items() if torch.is_tensor(v)}, int(b.num_nodes))
            for r, b in batches.items()}


def _scenes(wire: dict[float, tuple[dict, int]]) -> dict[float, Data]:
    return {r: Data(**{k: torch.from_numpy(v) for k, v in fields.items()}, num_nodes=n)
            for r, (fields, n) in wire.items()}


def _serve(conn: Connection, predictors: Sequence, threads: int | None, compile: bool) -> None:
    """The worker process: load, compile, report ready, then answer one tick per message until ``None``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    set_torch_threads(threads)
    online = OnlinePredictor(predictors)
    conn.send_bytes(_dumps({p.name: p.compile() for p in predictors if compile and hasattr(p, "compile")}))
    while True:
        wire = pickle.loads(conn.recv_bytes())
        if wire is None:
            conn.close()
            os._exit(0)      # nothing to flush; skips ~1 s of interpreter and torch teardown
        raw, failed, seconds = _timed_forward(online, _scenes(wire))
        out = {name: {t: v.numpy() for t, v in o.items()} for name, o in raw.items()}
        conn.send_bytes(_dumps((out, failed, seconds, {p.name: online.timing[p.name] for p in predictors})))


@dataclass
class PendingPrediction:
    """A submitted tick: its windows and scenes stay here, only the forward passes are in the worker."""
    windows: list
    batches: dict[float, Data]
    frame: int
    scene_s: float
    future: Future | None = None     # thread worker; a process answers on the pipe in submission order
    local: tuple = ({}, {}, 0.0)      # (raw, failed, seconds) of the predictors run in this process


class PredictionWorker:
    """One worker (thread or process) running the forward passes of ``OnlinePredictor`` one tick at a time."""

    def __init__(self, online: OnlinePredictor, mode: str, threads: int | None = None, compile: bool = False) -> None:
        if mode not in PIPELINE_MODES:
            raise ValueError(f"pipeline mode {mode!r} not in {PIPELINE_MODES}")
        self.online = online
        self.mode = mode
        self.compile = compile and mode == "process"     # a thread's models are compiled by the observer
        self.pool: ThreadPoolExecutor | None = None
        self.process = None
        self.local: list = []            # predictors the main thread runs itself (process worker only)
        self.closed = False
        t = time.perf_counter()
        if mode == "thread":
            self.pool = ThreadPoolExecutor(1, thread_name_prefix="lagat-predict")
        else:
            from lagat.predictors import ModelPredictor
            # every other model; everything when no model predicts (then only the hand-over is pipelined)
            remote = [p for p in online.predictors if isinstance(p, ModelPredictor)][::2] or list(online.predictors)
            self.local = [p for p in online.predictors if all(p is not q for q in remote)]
            ctx = multiprocessing.get_context("spawn")
            self.conn, child = ctx.Pipe()
            self.process = ctx.Process(target=_serve, args=(child, remote, threads, compile),
                                       name="lagat-predict", daemon=True)
            self.process.start()
            child.close()
        self.start_s = time.perf_counter() - t

    def start(self) -> dict[str, float]:
        """Wait until the worker is ready (a process: spawned, predictors loaded and compiled; the main
        thread's share compiled here); returns the compile seconds per model (empty for a thread: the
        observer compiled them). ``start_s`` is how long the caller waited for it: spawning, then this wait
        (importing torch and PyG takes ~3 s here, less what the caller did in between)."""
        t = time.perf_counter()
        out = pickle.loads(self._recv()) if self.process is not None else {}
        self.start_s += time.perf_counter() - t
        out.update({p.name: p.compile() for p in self.local if self.compile and hasattr(p, "compile")})
        return out

    def _recv(self) -> bytes:
        try:
            return self.conn.recv_bytes()
        except EOFError:
            raise RuntimeError(f"prediction worker process died (exit code {self.process.exitcode})") from None

    def submit(self, windows, fidx: int) -> PendingPrediction:
        """Build the tick's scenes here and start its forward passes in the worker."""
        t = time.perf_counter()
        batches = self.online.scene_batches(windows) if windows else {}
        pending = PendingPrediction(windows, batches, fidx, time.perf_counter() - t)
        if not batches:
            return pending
        if self.pool is not None:
            pending.future = self.pool.submit(_timed_forward, self.online, batches)
        else:
            self.conn.send_bytes(_dumps(_numpy(batches)))
            if self.local:          # while the worker computes its share
                pending.local = _timed_forward(self.online, batches, self.local)
        return pending

    def result(self, pending: PendingPrediction) -> tuple[TickPrediction | None, float]:
        """(tick, seconds spent on scenes and forward passes) of a submitted tick."""
        if not pending.batches:
            return None, pending.scene_s
        if self.pool is not None:
            raw, failed, seconds = pending.future.result()
        else:
            out, failed, seconds, timing = pickle.loads(self._recv())
            self.online.timing.update(timing)
            raw_local, failed_local, local_s = pending.local
            got = {**raw_local, **{name: {t: torch.from_numpy(v) for t, v in o.items()} for name, o in out.items()}}
            failed = {**failed_local, **failed}
            raw = {p.name: got[p.name] for p in self.online.predictors if p.name in got}   # predictor order
            seconds = max(seconds, local_s)
        tick = self.online.tick(pending.windows, pending.batches, raw, failed, pending.frame)
        return tick, pending.scene_s + seconds

    def shutdown(self) -> None:
        """Stop the worker (idempotent)."""
        if self.closed:
            return
        self.closed = True
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            return
        try:
            self.conn.send_bytes(_dumps(None))
        except OSError:          # already gone
            pass
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()
        self.conn.close()
