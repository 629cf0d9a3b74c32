"""Optional quality filter (the paper's future work): drop records with invalid leaders or headways.

Off by default — the paper trains on raw data. It runs on the 10 Hz table before gap filling, so that the
records it removes become gaps (short ones interpolated, long ones split the track) and every removal is
counted by reason in ``DataReport.quality_removed``; an interpolated row whose copied leader is absent at its
frame has that link cleared afterwards (``clear_absent_leaders``, counted too).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from .report import DataReport


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds. A headway outside (min_headway_m, max_headway_m] is unreasonable; when
    ``gap_tolerance_m`` is set, a recorded gap that differs from the measured front-to-front distance to the
    leader by more than that is unreasonable too."""

    max_headway_m: float = 250.0
    min_headway_m: float = 0.0
    gap_tolerance_m: float | None = None


def quality_filter(df: pd.DataFrame, config: QualityConfig, report: DataReport) -> pd.DataFrame:
    """Remove rows whose leader id is invalid (self, or absent at that frame) or whose headway is not."""
    lead = df["leader_id"].to_numpy(dtype=np.int64)
    has = lead != 0
    lead_front = _leader_front(df)
    own_front = df["x"].to_numpy(dtype=float) + df["length"].to_numpy(dtype=float) / 2
    gap = df["leader_gap"].to_numpy(dtype=float)
    rules = {
        "leader id is the vehicle itself": has & (lead == df["vehicle_id"].to_numpy()),
        "leader id not present at that frame": has & np.isnan(lead_front),
        f"headway outside ({config.min_headway_m}, {config.max_headway_m}] m":
            has & ((gap <= config.min_headway_m) | (gap > config.max_headway_m)),
    }
    if config.gap_tolerance_m is not None:
        rules[f"recorded gap differs from measured by > {config.gap_tolerance_m} m"] = \
            has & np.isfinite(lead_front) & (np.abs(gap - (lead_front - own_front)) > config.gap_tolerance_m)
    bad = np.zeros(len(df), dtype=bool)
    for why, mask in rules.items():
        n = int((mask & ~bad).sum())
        if n:
            report.quality_removed[why] = report.quality_removed.get(why, 0) + n
        bad |= mask
    return df.loc[~bad].reset_index(drop=True)


def clear_absent_leaders(df: pd.DataFrame, report: DataReport) -> pd.DataFrame:
    """After gap filling: a row interpolated into a removed record's place took the leader id of the frame
    before; where that leader is absent at its frame (or is the vehicle itself) the link is cleared (leader 0,
    gap 0), so the filtered table holds no invalid leader."""
    lead = df["leader_id"].to_numpy(dtype=np.int64)
    bad = (lead != 0) & (np.isnan(_leader_front(df)) | (lead == df["vehicle_id"].to_numpy()))
    if bad.any():
        df = df.copy()
        df.loc[bad, "leader_id"] = 0
        df.loc[bad, "leader_gap"] = 0.0
        why = "leader link cleared on interpolated rows (leader absent at that frame)"
        report.quality_removed[why] = report.quality_removed.get(why, 0) + int(bad.sum())
    return df


def _leader_front(df: pd.DataFrame) -> np.ndarray:
    """Front x of each row's leader at the same frame (NaN where the leader has no row there)."""
    idx = pd.MultiIndex.from_arrays([df["location"], df["recording"], df["frame"], df["vehicle_id"]])
    front = pd.Series(df["x"].to_numpy(dtype=float) + df["length"].to_numpy(dtype=float) / 2, index=idx)
    front = front[~front.index.duplicated()]
    q = pd.MultiIndex.from_arrays([df["location"], df["recording"], df["frame"], df["leader_id"]])
    return front.reindex(q).to_numpy()
