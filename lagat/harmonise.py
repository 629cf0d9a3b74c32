"""Harmonisation (paper §3.1.2, DESIGN §3): one 10 Hz, SI, centre-position table from any source.

Steps, in order, each counted in the ``DataReport``: true-duplicate removal, 24 fps -> 10 Hz resampling,
leader/follower derivation (when the source has none), linear interpolation of gaps of at most 3 frames
(longer gaps split the track into ``segment``s), and a per-location x offset so that x >= 0.
No smoothing: the paper keeps the raw kinematics.

Resampling decision: the paper's eq. 5 maps each source timestamp to the nearest 10 Hz grid point and keeps
the nearest observation. That labels a position measured up to 1/48 s away from the grid time with the grid
time: at 30 m/s an error of up to 0.63 m, as large as a good 1 s prediction error. We therefore interpolate
linearly to the exact grid time from the two bracketing source frames (``method="linear"``, the default);
the literal eq. 5 stays available as ``method="nearest"``. Grid points whose bracketing source frames are not
consecutive (a source gap) are left out, so that source gaps are handled by the counted gap filler below.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from .report import DataError, DataReport
from .schema import DT, FRAME_RATE_HZ, TRACK_KEY

CONTINUOUS = ["t", "x", "y", "v", "a", "length", "width"]
DATA_COLUMNS = ["location", "recording", "vehicle_id", "frame", "t", "x", "y", "v", "a", "lane", "length",
                "width", "leader_id", "follower_id", "leader_gap", "vclass", "is_merge_lane"]


def _track_codes(df: pd.DataFrame) -> np.ndarray:
    """Integer code per row for its (location, recording, vehicle_id) track (df sorted by track)."""
    return df.groupby(TRACK_KEY, sort=False, observed=True).ngroup().to_numpy()


def sort_tracks(df: pd.DataFrame, time_col: str = "frame") -> pd.DataFrame:
    """Sort by track then time, with a fresh RangeIndex."""
    return df.sort_values(TRACK_KEY + [time_col], kind="stable").reset_index(drop=True)


def drop_duplicates(df: pd.DataFrame, report: DataReport) -> pd.DataFrame:
    """Drop rows that repeat a track+frame; identical ones are duplicates, differing ones are rejected.

    Only (location, recording, vehicle_id, frame) identifies a record: the public recipe that de-duplicates
    on (Vehicle_ID, Global_Time, Location) deletes real records of other vehicles that re-use the id.
    """
    key = TRACK_KEY + ["frame"]
    data_cols = [c for c in DATA_COLUMNS if c in df.columns]
    same_key = df.duplicated(key, keep="first").to_numpy()
    if not same_key.any():
        return df
    identical = df.duplicated(data_cols, keep="first").to_numpy() & same_key
    report.duplicates_dropped += int(identical.sum())
    report.reject("conflicting duplicate (same track and frame, different values; first kept)",
                  int((same_key & ~identical).sum()))
    return df.loc[~same_key].reset_index(drop=True)


def resample_to_grid(df: pd.DataFrame, report: DataReport, method: str = "linear",
                     source_rate_hz: float | None = None) -> pd.DataFrame:
    """Resample each track from its source rate (``t`` in s) to the 10 Hz grid.

    Output ``frame`` = round(t * 10) and ``t`` = frame / 10 exactly. Discrete columns (lane, ids, flags)
    come from the nearer source frame; the leader gap is interpolated only when both frames share the
    leader. Linear mode bridges two source frames only when they are at most 1.5 source steps apart
    (``source_rate_hz``, default: measured), so a source gap stays a gap.
    """
    if method not in ("linear", "nearest"):
        raise ValueError(f"resample method must be 'linear' or 'nearest', not {method!r}")
    n_in = len(df)
    if n_in == 0:
        return df
    df = sort_tracks(df, "t")
    t = df["t"].to_numpy(dtype=float)
    code = _track_codes(df)
    if method == "nearest":
        k = np.rint(t * FRAME_RATE_HZ).astype(np.int64)
        dist = np.abs(t - k * DT)
        order = np.lexsort((dist, k, code))
        keep = order[np.r_[True, (code[order][1:] != code[order][:-1]) | (k[order][1:] != k[order][:-1])]]
        out = df.iloc[np.sort(keep)].copy()
        out["frame"] = k[np.sort(keep)]
    else:
        rate = source_rate_hz
        if rate is None or not np.isfinite(rate):
            same = code[1:] == code[:-1]
            steps = np.diff(t)[same]
            rate = 1.0 / float(np.median(steps[steps > 0])) if (steps > 0).any() else FRAME_RATE_HZ
        out = _resample_linear(df, t, code, max_step=1.5 / rate)
    out["t"] = out["frame"].to_numpy() / FRAME_RATE_HZ
    out = out.reset_index(drop=True)
    report.rows_merged_by_resampling += n_in - len(out)
    return out


def _resample_linear(df: pd.DataFrame, t: np.ndarray, code: np.ndarray, max_step: float) -> pd.DataFrame:
    """Linear interpolation to exact grid times, vectorised over all tracks via a composite sort key."""
    starts = np.r_[0, np.flatnonzero(np.diff(code)) + 1]
    ends = np.r_[starts[1:], len(df)] - 1
    eps = 1e-9
    k0 = np.ceil(t[starts] * FRAME_RATE_HZ - eps).astype(np.int64)
    k1 = np.floor(t[ends] * FRAME_RATE_HZ + eps).astype(np.int64)
    n_k = np.maximum(k1 - k0 + 1, 0)
    g_track = np.repeat(np.arange(len(starts)), n_k)
    g_k = np.repeat(k0, n_k) + (np.arange(n_k.sum()) - np.repeat(np.cumsum(n_k) - n_k, n_k))
    tq = g_k / FRAME_RATE_HZ
    # composite key: track code * span + time keeps tracks apart in one sorted array
    t_origin = t.min()
    span = float(t.max() - t_origin) + 10.0
    key_src = code * span + (t - t_origin)
    key_q = g_track * span + (tq - t_origin)
    lo = np.searchsorted(key_src, key_q + 1e-7, side="right") - 1
    lo = np.clip(lo, starts[g_track], ends[g_track])
    hi = np.minimum(lo + 1, ends[g_track])
    dt_src = t[hi] - t[lo]
    frac = np.where(dt_src > 0, (tq - t[lo]) / np.where(dt_src > 0, dt_src, 1.0), 0.0)
    frac = np.clip(frac, 0.0, 1.0)
    exact = np.abs(tq - t[lo]) < 1e-6
    # only interpolate across consecutive source frames; grid points inside a source gap are left out
    ok = exact | (dt_src <= max_step)
    lo, hi, frac, g_k = lo[ok], hi[ok], np.where(exact[ok], 0.0, frac[ok]), g_k[ok]
    nearer = np.where(frac < 0.5, lo, hi)
    out = df.iloc[nearer].copy()
    for col in CONTINUOUS:
        vals = df[col].to_numpy(dtype=float)
        out[col] = vals[lo] + frac * (vals[hi] - vals[lo])
    if "leader_gap" in df and "leader_id" in df:
        gap = df["leader_gap"].to_numpy(dtype=float)
        lid = df["leader_id"].to_numpy()
        out["leader_gap"] = np.where(lid[lo] == lid[hi], gap[lo] + frac * (gap[hi] - gap[lo]), gap[nearer])
    out["frame"] = g_k
    return out


def derive_neighbours(df: pd.DataFrame) -> pd.DataFrame:
    """Leader/follower from lane + position per frame (x increases along travel); gap front-to-front.

    Front-to-front matches NGSIM's Space_Headway so that R_max means the same for every source.
    """
    df = df.copy()
    order = np.lexsort((df["x"].to_numpy(), df["lane"].to_numpy(), df["frame"].to_numpy(),
                        df.groupby(["location", "recording"], sort=False, observed=True).ngroup().to_numpy()))
    s = df.iloc[order]
    grp = s.groupby(["location", "recording", "frame", "lane"], sort=False, observed=True).ngroup().to_numpy()
    same_next = np.r_[grp[1:] == grp[:-1], False]
    same_prev = np.r_[False, grp[1:] == grp[:-1]]
    vid = s["vehicle_id"].to_numpy(dtype=np.int64)
    front = s["x"].to_numpy(dtype=float) + s["length"].to_numpy(dtype=float) / 2
    leader = np.where(same_next, np.r_[vid[1:], 0], 0)
    follower = np.where(same_prev, np.r_[0, vid[:-1]], 0)
    gap = np.where(same_next, np.r_[front[1:], 0.0] - front, 0.0)
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    df["leader_id"] = leader[inv]
    df["follower_id"] = follower[inv]
    df["leader_gap"] = gap[inv]
    return df


def fill_gaps(df: pd.DataFrame, report: DataReport, max_gap: int = 3) -> pd.DataFrame:
    """Linearly interpolate gaps of <= ``max_gap`` missing frames; a longer gap starts a new ``segment``.

    Interpolated rows take continuous values by linear interpolation and discrete ones (lane, ids, flags)
    from the frame before the gap; the leader gap is interpolated only when the leader is the same.
    """
    df = sort_tracks(df)
    if df.empty:
        df["segment"] = np.zeros(0, dtype=np.int64)
        return df
    code = _track_codes(df)
    frame = df["frame"].to_numpy(dtype=np.int64)
    same_next = np.r_[code[1:] == code[:-1], False]
    d = np.where(same_next, np.r_[np.diff(frame), 0], 0)
    brk = np.r_[False, same_next[:-1] & (d[:-1] > max_gap + 1)]
    start = np.r_[True, code[1:] != code[:-1]]
    seg = np.cumsum(brk) - np.maximum.accumulate(np.where(start, np.cumsum(brk), 0))
    report.tracks_split += int(brk.sum())
    df["segment"] = seg.astype(np.int64)
    fill = same_next & (d >= 2) & (d <= max_gap + 1)
    if not fill.any():
        return df
    idx = np.flatnonzero(fill)
    k = d[idx] - 1
    # each row followed by the rows of the gap after it: the sorted order in one take (a concat and a second
    # sort held two more copies of the table: a full NGSIM file has ~11 M rows)
    extra = np.zeros(len(df), dtype=np.int64)
    extra[idx] = k
    take = np.repeat(np.arange(len(df)), extra + 1)
    new = np.ones(len(take), dtype=bool)
    new[np.cumsum(extra + 1) - (extra + 1)] = False
    rep = take[new]
    step = np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k) + 1
    frac = step / np.repeat(d[idx], k)
    out = df.iloc[take].reset_index(drop=True)

    def filled(col: str, values: np.ndarray) -> np.ndarray:
        whole = df[col].to_numpy(dtype=values.dtype)[take]
        whole[new] = values
        return whole

    for col in CONTINUOUS:
        vals = df[col].to_numpy(dtype=float)
        out[col] = filled(col, vals[rep] + frac * (vals[rep + 1] - vals[rep]))
    gap = df["leader_gap"].to_numpy(dtype=float)
    lid = df["leader_id"].to_numpy()
    same_leader = lid[rep] == lid[rep + 1]
    out["leader_gap"] = filled("leader_gap", np.where(same_leader, gap[rep] + frac * (gap[rep + 1] - gap[rep]),
                                                      gap[rep]))
    out["frame"] = filled("frame", frame[rep] + step)
    out["t"] = filled("t", (frame[rep] + step) / FRAME_RATE_HZ)
    report.gaps_filled += int(len(idx))
    report.rows_interpolated += int(len(rep))
    return out


def apply_x_offset(df: pd.DataFrame, report: DataReport) -> pd.DataFrame:
    """Shift x per location by -min(x) where min(x) < 0 (paper eq. 6), recording the offset."""
    if df.empty:
        return df
    mins = df.groupby("location", observed=True)["x"].min()
    offsets = (-mins).clip(lower=0.0) + 0.0  # + 0.0: no "-0.0" in reports
    df = df.copy(deep=False)          # x replaced, not written into: the caller's table stays as it was
    codes, uniques = pd.factorize(df["location"])
    df["x"] = df["x"].to_numpy(dtype=float) + offsets.reindex(uniques).to_numpy(dtype=float)[codes]
    for loc, off in offsets.items():
        report.x_offset_m[str(loc)] = round(float(off), 6)
    return df


def check_time_steps(df: pd.DataFrame, source: str) -> None:
    """Time must increase with frame inside a track: a negative time step is an error naming the track."""
    s = df.sort_values(TRACK_KEY + ["frame"], kind="stable")
    code = s.groupby(TRACK_KEY, sort=False, observed=True).ngroup().to_numpy()
    t = s["t"].to_numpy(dtype=float)
    bad = (code[1:] == code[:-1]) & (np.diff(t) <= 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0]) + 1
        row = s.iloc[i]
        line = int(row["_line"]) if "_line" in s else -1
        raise DataError(f"{source}: column time, line {line}: non-positive time step within vehicle "
                        f"{int(row['vehicle_id'])} (t={float(row['t']):g} after {float(t[i - 1]):g})")
