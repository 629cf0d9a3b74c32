"""The data report: every fix the readers and harmonisation make is counted here, so nothing changes silently.

One ``DataReport`` per read (or the merge of several); ``summarise`` adds the statistics of the final table
that ``python -m lagat.data inspect`` prints.
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd


class DataError(ValueError):
    """Bad input data; the message names the file, the column, the first bad row and its value."""


def require_file(path: Path) -> None:
    """A data file given by the user must be a file: a folder says so (it read "no such file", which sent one
    looking for a typo in a path that exists)."""
    if path.is_dir():
        raise DataError(f"{path}: is a folder, not a data file")
    if not path.is_file():
        raise DataError(f"{path}: no such file")


@dataclass
class DataReport:
    """Counts of what reading and harmonising did, plus statistics of the resulting table."""

    files: list[str] = field(default_factory=list)
    formats: list[str] = field(default_factory=list)
    rows_read: int = 0
    rows_rejected: dict[str, int] = field(default_factory=dict)   # reason -> rows
    duplicates_dropped: int = 0          # true duplicates: same track and frame, identical values
    rows_merged_by_resampling: int = 0   # source rows that did not become a 10 Hz row (24 fps -> 10 Hz)
    gaps_filled: int = 0                 # gaps of <= 3 frames closed by linear interpolation
    rows_interpolated: int = 0           # rows those gaps added
    tracks_split: int = 0                # extra segments created by gaps > 3 frames
    quality_removed: dict[str, int] = field(default_factory=dict)  # optional quality filter: reason -> rows
    x_offset_m: dict[str, float] = field(default_factory=dict)     # location -> offset added to x
    notes: list[str] = field(default_factory=list)
    # statistics of the final table (filled by `summarise`)
    recordings: int = 0
    tracks: int = 0
    segments: int = 0
    rows: int = 0
    frame_rate_hz: float = float("nan")         # measured in the source file (median time step in tracks)
    output_frame_rate_hz: float = 10.0
    duration_s: float = 0.0                     # summed over recordings
    lanes: list[int] = field(default_factory=list)
    share_rows_without_leader: float = float("nan")
    x_range_m: list[float] = field(default_factory=list)
    y_range_m: list[float] = field(default_factory=list)
    speed_range_mps: list[float] = field(default_factory=list)
    accel_range_mps2: list[float] = field(default_factory=list)
    recording_names: list[str] = field(default_factory=list)
    locations: list[str] = field(default_factory=list)

    def reject(self, reason: str, n: int) -> None:
        """Count ``n`` rows rejected for ``reason`` (no-op for 0)."""
        if n:
            self.rows_rejected[reason] = self.rows_rejected.get(reason, 0) + int(n)

    def merge(self, other: "DataReport") -> "DataReport":
        """Sum the counts of two reports (statistics are recomputed by `summarise` on the merged table)."""
        out = DataReport()
        out.files = self.files + other.files
        out.formats = self.formats + other.formats
        for name in ("rows_read", "duplicates_dropped", "rows_merged_by_resampling", "gaps_filled",
                     "rows_interpolated", "tracks_split"):
            setattr(out, name, getattr(self, name) + getattr(other, name))
        out.rows_rejected = dict(Counter(self.rows_rejected) + Counter(other.rows_rejected))
        out.quality_removed = dict(Counter(self.quality_removed) + Counter(other.quality_removed))
        out.x_offset_m = {**self.x_offset_m, **other.x_offset_m}
        out.notes = self.notes + [n for n in other.notes if n not in self.notes]
        rates = [r for r in (self.frame_rate_hz, other.frame_rate_hz) if np.isfinite(r)]
        out.frame_rate_hz = float(np.median(rates)) if rates else float("nan")
        return out

    def summarise(self, df: pd.DataFrame) -> "DataReport":
        """Fill the statistics from a harmonised table (canonical columns, optional ``segment``)."""
        self.rows = int(len(df))
        if not len(df):
            return self
        rec = df[["location", "recording"]].drop_duplicates()
        self.recordings = int(len(rec))
        self.recording_names = sorted(f"{a}/{b}" for a, b in rec.itertuples(index=False))
        self.locations = sorted(df["location"].astype(str).unique().tolist())
        self.tracks = int(len(df[["location", "recording", "vehicle_id"]].drop_duplicates()))
        seg_cols = ["location", "recording", "vehicle_id"] + (["segment"] if "segment" in df else [])
        self.segments = int(len(df[seg_cols].drop_duplicates()))
        span = df.groupby(["location", "recording"], sort=False)["t"].agg(["min", "max"])
        self.duration_s = float((span["max"] - span["min"]).sum() + 0.0)
        self.lanes = sorted(int(v) for v in df["lane"].unique())
        self.share_rows_without_leader = float((df["leader_id"].to_numpy() == 0).mean())
        for name, col in (("x_range_m", "x"), ("y_range_m", "y"), ("speed_range_mps", "v"),
                          ("accel_range_mps2", "a")):
            vals = df[col].to_numpy(dtype=float)
            setattr(self, name, [round(float(np.nanmin(vals)), 4), round(float(np.nanmax(vals)), 4)])
        return self

    def to_dict(self) -> dict:
        """Plain JSON-able dict (NaN -> None)."""
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float) and not np.isfinite(v):
                d[k] = None
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=False)

    @classmethod
    def from_dict(cls, d: dict) -> "DataReport":
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        for k in ("frame_rate_hz", "share_rows_without_leader"):
            if known.get(k) is None:
                known[k] = float("nan")
        return cls(**known)

    def format_text(self) -> str:
        """Human-readable report for the CLI."""
        def rng(r: list[float], unit: str) -> str:
            return f"[{r[0]:.3f}, {r[1]:.3f}] {unit}" if r else "-"
        lines = [
            f"files:                 {', '.join(self.files)} ({', '.join(sorted(set(self.formats)))})",
            f"locations:             {', '.join(self.locations)}",
            f"recordings:            {self.recordings}  ({', '.join(self.recording_names)})",
            f"tracks:                {self.tracks}  (segments after splitting at gaps > 3 frames: {self.segments})",
            f"rows read / out:       {self.rows_read} / {self.rows}",
            f"source frame rate:     {self.frame_rate_hz:.3f} Hz -> {self.output_frame_rate_hz:g} Hz",
            f"duration:              {self.duration_s:.1f} s (summed over recordings)",
            f"lanes:                 {self.lanes}",
            f"duplicates dropped:    {self.duplicates_dropped}",
            f"rows rejected:         {self.rows_rejected or 0}",
            f"resampling merged:     {self.rows_merged_by_resampling} rows",
            f"gaps filled:           {self.gaps_filled} ({self.rows_interpolated} rows interpolated)",
            f"tracks split:          {self.tracks_split}",
            f"quality filter:        {self.quality_removed or 'off / nothing removed'}",
            f"x offset:              {self.x_offset_m} m",
            f"rows without leader:   {100 * self.share_rows_without_leader:.1f} %",
            f"x range:               {rng(self.x_range_m, 'm')}",
            f"y range:               {rng(self.y_range_m, 'm')}",
            f"speed range:           {rng(self.speed_range_mps, 'm/s')}",
            f"acceleration range:    {rng(self.accel_range_mps2, 'm/s^2')}",
        ]
        return "\n".join(lines + self.note_lines())

    def note_lines(self) -> list[str]:
        """What the readers decided for the user to know (e.g. no merge-lane information: no merging edges)."""
        return [f"note: {n}" for n in self.notes]
