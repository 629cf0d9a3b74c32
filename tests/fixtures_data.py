"""Test helpers for the data layer: paths of the shared real sample and small synthetic files; and a disk that
fills up at one file (``full_disk_at``)."""
from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lagat.formats import UTE_ALIASES

SHARED = Path(__file__).parents[1] / ".." / "shared" / "data"
NGSIM_SAMPLE = SHARED / "ngsim_peachtree_sample" / "NGSIM.csv"
UTE_COLS = {k: v[0] for k, v in UTE_ALIASES.items()}
NO_SPACE = os.strerror(errno.ENOSPC)


def ute_frame(tracks: list[dict], fps: float = 24.0) -> pd.DataFrame:
    """Rows of constant-speed tracks in the UTE layout our recorder writes (first alias of each column).

    Each track dict: id, x0, v, lane, y, f0 (first frame), n (frames), optional direction, length, width.
    """
    rows = []
    for tr in tracks:
        f = tr.get("f0", 0) + np.arange(tr["n"])
        t = f / fps
        t_rel = t - tr.get("f0", 0) / fps
        rows.append(pd.DataFrame({
            UTE_COLS["vehicle_id"]: tr["id"], UTE_COLS["frame"]: f, UTE_COLS["time"]: t,
            UTE_COLS["x"]: tr["x0"] + tr["v"] * t_rel, UTE_COLS["y"]: tr.get("y", 1.8),
            UTE_COLS["speed"]: tr["v"], UTE_COLS["accel"]: 0.0, UTE_COLS["lane"]: tr["lane"],
            UTE_COLS["length"]: tr.get("length", 4.5), UTE_COLS["width"]: tr.get("width", 1.8),
            UTE_COLS["vclass"]: 2, UTE_COLS["direction"]: tr.get("direction", 1),
        }))
    return pd.concat(rows, ignore_index=True)


def write_csv(df: pd.DataFrame, path: Path) -> Path:
    df.to_csv(path, index=False)
    return path


def full_disk_at(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    """``Path.write_text`` patched so that the disk fills up at the file ``name``: ``atomic_write``'s temp file of it
    gets 10 characters, then ENOSPC; every other file is written whole."""
    write_text = Path.write_text

    def full_disk(self: Path, text: str, *args, **kwargs) -> int:
        if self.name.startswith(f".{name}."):
            write_text(self, text[:10], *args, **kwargs)
            raise OSError(errno.ENOSPC, NO_SPACE)
        return write_text(self, text, *args, **kwargs)
    monkeypatch.setattr(Path, "write_text", full_disk)
