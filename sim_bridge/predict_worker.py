"""Where a pipelined tick's forward passes run (``--pipeline thread|process``): a worker thread or a worker process.

Both take tick t's windows while the main thread lets SUMO compute step t+1 and observes, scores and buffers
it; the observer collects the result just before it submits the next tick, so the numbers are the same as
without a pipeline. A *thread* shares the GIL with the main thread (the forward pass's Python parts wait
for it); a *process* (spawned, never forked: libsumo and OpenMP are already running in the parent) has its
own interpreter and core — it receives the predictors once (pickled; compiled there with ``--compile``) and
then one tick's windows per step, and returns the tick's outputs with the scene fields the scorers read
(``WIRE_FIELDS``, as numpy: pickling tensors and PyG scenes would cost more than it saves). The worker ignores
Ctrl-C: the main process decides when to stop and collects or abandons what is in flight.
"""
from __future__ import annotations

import multiprocessing
import os
import pickle
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from multiprocessing.connection import Connection
from typing import Sequence

import torch
from torch_geometric.data import Data

from sim_bridge.online import OnlinePredictor, TickPrediction, set_torch_threads

PIPELINE_MODES = ("thread", "process")
# the scene fields the scorers read from a tick (the rest of the scene graph stays in the worker)
WIRE_FIELDS = ("vehicle_id", "last_pos", "length", "width", "ptr")


def timed_predict(online: OnlinePredictor, windows, fidx: int) -> tuple:
    """(tick, seconds, per-stage timing so far) of one tick."""
    t = time.perf_counter()
    tick = online.predict(windows, fidx)
    return tick, time.perf_counter() - t, dict(online.timing)


def _dumps(obj) -> bytes:
    # plain pickle over a pipe: multiprocessing's own pickler would move every torch tensor through a new
    # shared-memory segment (milliseconds per tick)
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def to_wire(tick: TickPrediction | None) -> tuple | None:
    """A tick as numpy arrays only: pickling the tensors and the PyG scene itself costs ~2 ms per tick."""
    if tick is None:
        return None
    b = tick.batch
    fields = {k: b[k].numpy() for k in WIRE_FIELDS if getattr(b, k, None) is not None}
    raw = {name: {t: v.numpy() for t, v in out.items()} for name, out in tick.raw.items()}
    return tick.frame, fields, tick.recordings, raw, tick.failed, tick.lane


def from_wire(wire: tuple | None) -> TickPrediction | None:
    if wire is None:
        return None
    frame, fields, recordings, raw, failed, lane = wire
    batch = Data(**{k: torch.from_numpy(v) for k, v in fields.items()}, num_nodes=len(fields["vehicle_id"]))
    return TickPrediction(frame=frame, batch=batch, recordings=recordings, failed=failed, lane=lane,
                          raw={name: {t: torch.from_numpy(v) for t, v in out.items()} for name, out in raw.items()})


def _serve(conn: Connection, predictors: Sequence, threads: int | None, compile: bool) -> None:
    """The worker process: load, compile, report ready, then answer one tick per message until ``None``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    set_torch_threads(threads)
    online = OnlinePredictor(predictors)
    conn.send_bytes(_dumps({p.name: p.compile() for p in predictors if compile and hasattr(p, "compile")}))
    while True:
        job = pickle.loads(conn.recv_bytes())
        if job is None:
            conn.close()
            os._exit(0)      # nothing to flush; skips ~1 s of interpreter and torch teardown
        tick, seconds, timing = timed_predict(online, *job)
        conn.send_bytes(_dumps((to_wire(tick), seconds, timing)))


class _Pending:
    """A submitted tick of the process worker (its answer is the next message on the pipe)."""


class PredictionWorker:
    """One worker (thread or process) running ``OnlinePredictor.predict`` for the observer, one tick at a time."""

    def __init__(self, online: OnlinePredictor, mode: str, threads: int | None = None, compile: bool = False) -> None:
        if mode not in PIPELINE_MODES:
            raise ValueError(f"pipeline mode {mode!r} not in {PIPELINE_MODES}")
        self.online = online
        self.mode = mode
        self.pool: ThreadPoolExecutor | None = None
        self.process = None
        t = time.perf_counter()
        if mode == "thread":
            self.pool = ThreadPoolExecutor(1, thread_name_prefix="lagat-predict")
        else:
            ctx = multiprocessing.get_context("spawn")
            self.conn, child = ctx.Pipe()
            self.process = ctx.Process(target=_serve, args=(child, online.predictors, threads, compile),
                                       name="lagat-predict", daemon=True)
            self.process.start()
            child.close()
        self.start_s = time.perf_counter() - t

    def start(self) -> dict[str, float]:
        """Wait until the worker is ready (a process: spawned, predictors loaded and compiled); returns the
        compile seconds per model done in the worker (empty for a thread: the observer compiled them).
        ``start_s`` keeps how long the process took to become ready (about 4 s here: importing torch)."""
        t = time.perf_counter()
        out = pickle.loads(self._recv()) if self.process is not None else {}
        self.start_s = self.start_s + time.perf_counter() - t
        return out

    def _recv(self) -> bytes:
        try:
            return self.conn.recv_bytes()
        except EOFError:
            raise RuntimeError(f"prediction worker process died (exit code {self.process.exitcode})") from None

    def submit(self, windows, fidx: int):
        if self.pool is not None:
            return self.pool.submit(timed_predict, self.online, windows, fidx)
        self.conn.send_bytes(_dumps((windows, fidx)))
        return _Pending()

    def result(self, pending) -> tuple:
        """(tick, seconds) of the submitted tick; the worker's stage timings are copied to ``online.timing``."""
        if self.pool is not None:
            tick, seconds, timing = pending.result()
        else:
            wire, seconds, timing = pickle.loads(self._recv())
            tick = from_wire(wire)
        self.online.timing.update(timing)
        return tick, seconds

    def shutdown(self) -> None:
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
