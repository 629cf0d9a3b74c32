"""The prediction worker's process, started apart from what it will predict with.

Importing torch and PyG takes the worker ~3.5 s. Spawned by ``ClosedLoopObserver`` (after the predictors are loaded),
its start-up fell in the measured steps: on sqm_w2 it was ready 3 s after the first measured step, and the main
thread predicted the ~400 ticks before that itself, at the inline loop's speed. ``sim_bridge.run`` therefore spawns it
first thing (``spawn(preload=True)``), before importing torch itself, so that the two processes' imports run side by
side on the two cores; the observer adopts it (``sim_bridge.predict_worker.PredictionWorker``) and sends it the
predictors. This module imports neither torch nor SUMO, so a CLI may call it before either loads.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection

BOOTED = b"booted"     # a preloading worker's first message: its imports are done


@dataclass
class WorkerProcess:
    """A spawned worker process and the main process's end of its pipe; ``t_spawn`` on ``time.perf_counter``."""
    process: multiprocessing.process.BaseProcess
    conn: Connection
    t_spawn: float
    adopted: bool = False      # by a ``PredictionWorker``, which stops it then
    booted: bool = False       # its ``BOOTED`` message taken (``wait_booted``)

    def wait_booted(self, timeout_s: float = 120.0) -> float:
        """Wait until a preloading worker has imported torch and PyG (``sim_bridge.bench`` times a loop whose
        worker started as the CLI's does, ready by the first tick); the seconds since the spawn. RuntimeError when
        it died or took longer than ``timeout_s``."""
        if not self.booted:
            if not self.conn.poll(timeout_s):
                raise RuntimeError(f"prediction worker process not started after {timeout_s:g} s")
            try:
                message = self.conn.recv_bytes()
            except (EOFError, OSError):
                raise RuntimeError(f"prediction worker process died (exit code {self.process.exitcode})") from None
            if message != BOOTED:
                raise RuntimeError(f"prediction worker process: unexpected first message {message[:20]!r}")
            self.booted = True
        return time.perf_counter() - self.t_spawn

    def stop(self) -> None:
        """Stop a worker no ``PredictionWorker`` adopted (the run predicts inline after all, or failed to start)."""
        if self.process.is_alive():
            self.process.kill()
        self.process.join()
        self.conn.close()


def usable_cores() -> int:
    """CPUs this process may run on (its affinity mask, e.g. under a batch scheduler), not the machine's."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def spawn(preload: bool = False) -> WorkerProcess:
    """Start a worker process (spawned, never forked: libsumo and OpenMP may already run here). With ``preload`` it
    imports the models' modules (torch, PyG) before waiting for its predictors, so that a spawn ahead of them
    has its start-up behind it when they come; without, it imports what their unpickling needs (baselines alone
    never load PyG)."""
    ctx = multiprocessing.get_context("spawn")
    conn, child = ctx.Pipe()
    t_spawn = time.perf_counter()
    process = ctx.Process(target=_main, args=(child, preload), name="lagat-predict", daemon=True)
    process.start()
    child.close()
    return WorkerProcess(process, conn, t_spawn)


def _main(conn: Connection, preload: bool) -> None:
    """The worker process: its imports, then ``sim_bridge.predict_worker``'s serving loop."""
    # first, before seconds of imports: a Ctrl-C at the terminal reaches the whole process group, and the main
    # process decides when to stop (a KeyboardInterrupt traceback from the worker's import otherwise)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if preload:
        import lagat.model  # noqa: F401  (torch and PyG)
    from sim_bridge.predict_worker import serve
    if preload:
        conn.send_bytes(BOOTED)
    serve(conn)
