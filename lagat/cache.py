"""Where the project's caches go: the user's cache folder (``$XDG_CACHE_HOME/lagat-merge-testbed``, else
``~/.cache/lagat-merge-testbed``), not the working directory — the dataset cache's default was ``.cache/lagat``
there, so one training run started from two folders built its scenes twice and left a ``.cache/`` in each.
Imports neither torch nor SUMO (``sumo_nets.build`` takes its fallback folder from here too)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

CACHE_DIR_ENV = "LAGAT_CACHE_DIR"


def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/lagat-merge-testbed``, else ``~/.cache/lagat-merge-testbed`` (the XDG base directories)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lagat-merge-testbed"


def dataset_cache_dir() -> Path:
    """The dataset cache's folder (built scenes, ``lagat.samples.load_dataset``): ``$LAGAT_CACHE_DIR``, else
    ``user_cache_dir()``; the env var moves it alone (a scratch disk, a test's temp folder)."""
    return Path(os.environ.get(CACHE_DIR_ENV) or user_cache_dir())


class _DatasetCache(os.PathLike):
    """``dataset_cache_dir()`` as a path-like default, looked up each time it is used as a path: an environment
    set after import (a script's, a test's) still counts."""

    def __fspath__(self) -> str:
        return str(dataset_cache_dir())

    def __repr__(self) -> str:
        return "DATASET_CACHE"


DATASET_CACHE = _DatasetCache()


def add_cache_dir_argument(parser: argparse.ArgumentParser) -> None:
    """``--cache-dir`` of the CLIs that load datasets (``lagat.train``, ``evaluate``, ``reproduce``, ``attention``,
    ``bench train``)."""
    parser.add_argument("--cache-dir", type=Path, default=DATASET_CACHE,
                        help=f"dataset cache folder (default ${CACHE_DIR_ENV}, else "
                             "$XDG_CACHE_HOME/lagat-merge-testbed, else ~/.cache/lagat-merge-testbed)")
