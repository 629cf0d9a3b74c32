"""OpenMP settings a command line makes before torch loads; imports neither torch nor SUMO, so every CLI can
call it first (libgomp reads its environment once, when torch's copy is loaded)."""
from __future__ import annotations

import argparse
import os


def passive_omp_wait(threads: int | None) -> None:
    """With more than one torch thread, let OpenMP's idle pool threads sleep rather than spin (libgomp's
    default spins ~300,000 turns at every wait): on shared cores, and with the worker process's pool beside the
    main one, the spinning threads took the cores the others needed (``sim_bridge.run --threads 2``: 206 s for
    a 32 s run). Call it before torch is imported; child processes inherit it; an ``OMP_WAIT_POLICY`` already
    set is kept. One thread has no pool: nothing changes."""
    if threads is not None and threads > 1:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def parse_before_torch(parser: argparse.ArgumentParser, argv: list[str]) -> None:
    """For a CLI that imports torch at its top (``lagat.train``, ``evaluate``, ``reproduce``, ``train_bench``), in
    its ``__main__`` guard before that import: the command line is parsed there, so ``--help`` and a usage error
    answer before torch loads (seconds), and ``passive_omp_wait`` gets its ``--threads``, else all cores (those
    CLIs' default, or a share of them per training process). ``main`` parses it again (cheap, the same result)."""
    threads = parser.parse_args(argv).threads
    passive_omp_wait(os.cpu_count() if threads is None else threads)
