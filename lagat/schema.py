"""The canonical trajectory table (DESIGN §3): the one shape every reader and the simulator produce.

One row per vehicle per 0.1 s frame. ``x`` is longitudinal along travel, ``y`` lateral from the left road
edge increasing to the right, both in metres of the vehicle centre. ``lane`` 1 = leftmost. Ids are ints and
0 means "none" (never vehicle 0). ``location`` + ``recording`` + ``vehicle_id`` key a track.

Also the names every part shares (horizons, model kinds, predictors' names in tables), here because this module
imports neither torch nor SUMO: a CLI can offer them in its arguments before it loads either.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:     # pandas is imported where a table is made canonical: not for a CLI's --help
    import pandas as pd

FRAME_RATE_HZ = 10.0
DT = 1.0 / FRAME_RATE_HZ
T_OBS = 30                      # history frames (3 s)
HORIZON_STEPS = (10, 30, 50)    # 1 s, 3 s, 5 s at 10 Hz
HORIZON_NAMES = {10: "1s", 30: "3s", 50: "5s"}
MODEL_KINDS = ("lagat", "nolane", "lstm")   # ``lagat.model.ModelConfig.kind``: LA-GAT and its two ablations
BASELINES = ("cv", "ca")        # the untrained predictors' names (``--predictors``)
PRETTY = {"lagat": "LA-GAT", "nolane": "LA-GAT (no lane bias)", "lstm": "LSTM-only", "cv": "Constant velocity",
          "ca": "Constant acceleration"}    # a predictor's name in tables and figures (another: its label)

CANONICAL_DTYPES: dict[str, str] = {
    "location": "string",
    "recording": "string",
    "vehicle_id": "int64",
    "frame": "int64",
    "t": "float64",
    "x": "float64",
    "y": "float64",
    "v": "float64",
    "a": "float64",
    "lane": "int64",
    "lane_count": "int64",
    "length": "float64",
    "width": "float64",
    "leader_id": "int64",
    "follower_id": "int64",
    "leader_gap": "float64",
    "vclass": "int64",
    "is_merge_lane": "bool",
}
CANONICAL_COLUMNS: list[str] = list(CANONICAL_DTYPES)
TRACK_KEY = ["location", "recording", "vehicle_id"]


class SchemaError(ValueError):
    """A table does not have the canonical shape; the message names the column and first bad row."""


def to_canonical(df: pd.DataFrame, source: str = "<table>") -> pd.DataFrame:
    """Order and cast columns to the canonical schema, failing loudly on a missing column or NaN position."""
    missing = [c for c in CANONICAL_COLUMNS if c not in df.columns]
    if missing:
        raise SchemaError(f"{source}: missing canonical column(s) {missing}")
    out = df[CANONICAL_COLUMNS]        # a new frame already (a copy, or copy-on-write): no .copy() of every column
    for col in ("x", "y", "v", "t"):
        bad = ~np.isfinite(out[col].to_numpy(dtype=float))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise SchemaError(f"{source}: column {col!r} row {row}: non-finite value {out[col].iloc[row]!r}")
    return out.astype(CANONICAL_DTYPES)
