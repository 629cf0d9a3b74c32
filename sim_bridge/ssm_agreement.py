"""Our SSM function on the simulated ground truth vs SUMO's SSM device on the same run (DESIGN §6 (i)).

How the ONE SSM function (``lagat.ssm.ssm_events``) is applied to a whole run: the streamed trajectories
(``trajectories.parquet``, canonical frame) are cut per recording (carriageway) into chunks of
``chunk_steps`` frames (default 100 = 10 s) that share their boundary frame, so that no pair of consecutive steps
falls between two chunks (the speeds are local line fits, ``lagat.ssm.SPEED_HALF_WINDOW``, one-sided at a chunk's
ends); each chunk is one ``ssm_events`` call over all vehicles present in it (with
their presence mask); a vehicle's track is split where it teleported (the closed loop passes the frames), so no
speed is fitted across a jump. Per unordered pair we keep the minimum TTC, maximum DRAC and the time and lanes
of the first TTC/DRAC breach. Cost is O(N² · steps) per chunk, about a second for a 400 s sqm_w2 run.

Classes. A pair breaching TTC < thr or DRAC > thr is *car-following* when both vehicles are on the same
lane at the first breach, else *lateral / merge* (one is changing lane into the other's path: our TTC needs
only lateral overlap of the boxes, the device only looks along lanes). Device pairs are classed by the
encounter type of their earliest conflict at its breaching measure's extreme — min TTC, or max DRAC for a
DRAC-only breach (SUMO codes 1-3 following; 4 adjacent lanes; 5-8 merging; 9+ crossing / conflict area; 111
collision) — and by the lanes our trajectories show at that instant.

Agreement figures: Jaccard of the unordered pair sets (all pairs, and car-following only), and for
car-following pairs found by both, the per-pair minTTC difference ours − device (median, p90 of the
absolute value, signed median). The two definitions differ on purpose (gap from centre positions and
lengths vs SUMO's own gap, speeds fitted to ±0.2 s of positions vs SUMO's speed, our lateral-overlap TTC vs
the device's lane-based encounters, the device's 50 m range), so disagreement is reported, never forced.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from sim_bridge.conflict_prediction import fmt_cell as _f

from lagat.ssm import ssm_events

FOLLOWING_TYPES = {1, 2, 3}
MERGING_TYPES = {5, 6, 7, 8}
COLLISION_TYPE = 111
PIECE_BITS = 16        # row key = vehicle id << PIECE_BITS | track piece (ids < 2**32: fits in int64)
# the trajectories.parquet columns ``ssm_agreement`` / ``bbox_contacts`` read (``run_folder.read_trajectories``)
AGREEMENT_COLUMNS = ("recording", "vehicle_id", "frame", "t", "x", "y", "lane", "length", "width")
CONTACT_COLUMNS = ("recording", "vehicle_id", "frame", "x", "y", "length", "width")


def device_type_class(code: float) -> str:
    if not np.isfinite(code):
        return "unknown"
    c = int(code)
    if c in FOLLOWING_TYPES:
        return "following"
    if c in MERGING_TYPES:
        return "merging"
    if c == 4:
        return "adjacent_lanes"
    if c == COLLISION_TYPE:
        return "collision"
    return "crossing_or_other"


def _dense_chunks(traj: pd.DataFrame, chunk_steps: int, overlap: int, breaks: dict[int, list[int]] | None = None):
    """Per recording, consecutive windows of ``chunk_steps + overlap`` frames (starting every ``chunk_steps``)
    as dense arrays for ``ssm_events``: (start frame, ids, xy [n, T, 2], lane [n, T], present [n, T], length,
    width; lanes stay 0 without a ``lane`` column); windows with fewer than two vehicles are skipped. A window
    takes its rows from the table by position: the copy of each recording's rows that ``groupby`` made was, with
    the table itself, the memory peak at the end of a long two-way run.

    ``breaks`` {vehicle id: frames}: a teleport at that frame (SUMO may put the vehicle back further on within
    the step, without a gap) starts a new row of the same id, so no speed is fitted across the jump."""
    t = chunk_steps + overlap
    col = {c: traj[c].to_numpy() for c in ("x", "y", "lane", "length", "width") if c in traj}
    frame = traj["frame"].to_numpy(np.int64)
    track = _track_pieces(traj["vehicle_id"].to_numpy(np.int64), frame, breaks or {})
    codes, names = pd.factorize(traj["recording"], sort=True)    # the recordings in groupby(sort=True)'s order
    in_recording = [codes == k for k in range(len(names))]
    del codes                                                     # 8 bytes a row; a mask is 1
    for mine in in_recording:
        first, last = int(frame[mine].min()), int(frame[mine].max())
        for start in range(first, last + 1 - overlap, chunk_steps):
            r = np.flatnonzero(mine & (frame >= start) & (frame < start + t))
            pieces, inv = np.unique(track[r], return_inverse=True)
            ids = pieces >> PIECE_BITS
            if len(ids) < 2:
                continue
            n, step = len(ids), frame[r] - start
            xy = np.zeros((n, t, 2))
            lane = np.zeros((n, t), dtype=np.int64)
            present = np.zeros((n, t), dtype=bool)
            xy[inv, step, 0], xy[inv, step, 1] = col["x"][r].astype(float), col["y"][r].astype(float)
            if "lane" in col:                  # only ground_truth_pairs needs lanes
                lane[inv, step] = col["lane"][r].astype(np.int64)
            present[inv, step] = True
            length, width = np.zeros(n), np.zeros(n)
            length[inv], width[inv] = col["length"][r].astype(float), col["width"][r].astype(float)
            yield start, ids, xy, lane, present, length, width


def _track_pieces(vid: np.ndarray, frame: np.ndarray, breaks: dict[int, list[int]]) -> np.ndarray:
    """Per row, id << PIECE_BITS | the number of the vehicle's teleports at or before the row's frame."""
    piece = np.zeros(len(vid), np.int64)
    for v, frames in breaks.items():          # a few teleports per run at most
        m = vid == v
        piece[m] = np.searchsorted(np.sort(np.asarray(frames, np.int64)), frame[m], side="right")
    return (vid << PIECE_BITS) | piece


def ground_truth_pairs(traj: pd.DataFrame, dt: float = 0.1, ttc_thr: float = 1.5, drac_thr: float = 3.4,
                       chunk_steps: int = 100, breaks: dict[int, list[int]] | None = None) -> pd.DataFrame:
    """Pairs in TTC/DRAC breach on the simulated trajectories: a, b (ids, a < b), min_ttc, max_drac,
    time of the first breach, lanes of both at it, class (``car_following`` / ``lateral_merge``)."""
    cols = ["a", "b", "min_ttc", "max_drac", "time", "lane_a", "lane_b", "cls"]
    if len(traj) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    best: dict[tuple[int, int], dict] = {}
    # chunks share their boundary frame, so no pair of consecutive steps falls between two chunks
    for start, ids, xy, lane, present, length, width in _dense_chunks(traj, chunk_steps, overlap=1, breaks=breaks):
        ev = ssm_events(xy, length, width, present, dt=dt, ttc_thr=ttc_thr, drac_thr=drac_thr)
        ft, fd = ev.pair_first_step["ttc_violation"], ev.pair_first_step["drac_exceedance"]
        breach = (ft >= 0) | (fd >= 0)
        for i, j in zip(*np.nonzero(breach)):
            k = min(s for s in (ft[i, j], fd[i, j]) if s >= 0)
            a, b = int(ids[i]), int(ids[j])
            if a == b:                  # a vehicle before and after its teleport
                continue
            key = (min(a, b), max(a, b))
            tk = (start + k) * dt
            la, lb = (lane[i, k], lane[j, k]) if a < b else (lane[j, k], lane[i, k])
            cur = best.get(key)
            if cur is None:
                best[key] = {"a": key[0], "b": key[1], "min_ttc": float(ev.min_ttc[i, j]),
                             "max_drac": float(ev.max_drac[i, j]), "time": tk, "lane_a": int(la),
                             "lane_b": int(lb)}
            else:
                cur["min_ttc"] = min(cur["min_ttc"], float(ev.min_ttc[i, j]))
                cur["max_drac"] = max(cur["max_drac"], float(ev.max_drac[i, j]))
                if tk < cur["time"]:
                    cur.update(time=tk, lane_a=int(la), lane_b=int(lb))
    rows = list(best.values())
    if not rows:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    out = pd.DataFrame(rows)
    out["cls"] = np.where(out["lane_a"] == out["lane_b"], "car_following", "lateral_merge")
    # a real time reference for the frame numbers: frame index * dt is the simulation time (t = frame·dt)
    return out[cols]


def device_pairs(conflicts: pd.DataFrame, traj: pd.DataFrame, ttc_thr: float = 1.5, drac_thr: float = 3.4,
                 t_from: float = -np.inf) -> pd.DataFrame:
    """Unordered device pairs in TTC/DRAC breach: min TTC, max DRAC, and the type class and lanes of the pair's
    earliest conflict (at its instant of breach: min TTC, or max DRAC for a DRAC-only conflict)."""
    cols = ["a", "b", "min_ttc", "max_drac", "time", "type_cls", "lane_a", "lane_b", "cls"]
    if conflicts is None or len(conflicts) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    c = conflicts
    ttc, drac = c["min_ttc"].to_numpy(float), c["max_drac"].to_numpy(float)
    by_ttc = np.isfinite(ttc) & (ttc < ttc_thr)
    # dated and typed by the measure that breached: min TTC where TTC did, else max DRAC (a DRAC-only conflict)
    t = np.where(by_ttc, c["min_ttc_time"].to_numpy(float), c["max_drac_time"].to_numpy(float))
    kind = np.where(by_ttc, c["min_ttc_type"].to_numpy(float), c["max_drac_type"].to_numpy(float))
    keep = ((by_ttc | (np.isfinite(drac) & (drac > drac_thr)))
            & (c["ego_id"].to_numpy() > 0) & (c["foe_id"].to_numpy() > 0) & (t >= t_from - 1e-9))
    d = pd.DataFrame({"a": np.minimum(c["ego_id"], c["foe_id"])[keep].to_numpy(np.int64),
                      "b": np.maximum(c["ego_id"], c["foe_id"])[keep].to_numpy(np.int64),
                      "min_ttc": np.where(np.isfinite(ttc), ttc, np.inf)[keep],
                      "max_drac": np.where(np.isfinite(drac), drac, 0.0)[keep], "time": t[keep],
                      "type_cls": [device_type_class(x) for x in kind[keep]]})
    if len(d) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    # a pair logged more than once: type and lanes both of its earliest conflict (as ground_truth_pairs takes
    # them at the first breach); the type had come from the lowest-TTC row and the lanes from the earliest
    d = d.sort_values("time", kind="stable").groupby(["a", "b"], as_index=False).agg(
        min_ttc=("min_ttc", "min"), max_drac=("max_drac", "max"), time=("time", "first"), type_cls=("type_cls", "first"))
    # lanes at the device's instant, from our trajectories (nearest frame)
    lanes = traj.set_index(["vehicle_id", "frame"])["lane"] if len(traj) else None
    dt = 0.1
    if lanes is not None and len(traj):
        t0, f0 = float(traj["t"].iloc[0]), int(traj["frame"].iloc[0])
        frame = np.rint((d["time"].to_numpy() - t0) / dt).astype(np.int64) + f0
        la = lanes.reindex(list(zip(d["a"], frame))).to_numpy()
        lb = lanes.reindex(list(zip(d["b"], frame))).to_numpy()
    else:
        la = lb = np.full(len(d), np.nan)
    d["lane_a"], d["lane_b"] = la, lb
    d["cls"] = np.where(d["type_cls"] == "following",
                        np.where((la == lb) | ~np.isfinite(la.astype(float)) | ~np.isfinite(lb.astype(float)),
                                 "car_following", "lateral_merge"),
                        np.where(d["type_cls"] == "collision", "collision", "lateral_merge"))
    return d[cols]


def _jaccard(a: set, b: set) -> float | None:
    u = a | b
    return len(a & b) / len(u) if u else None


def agreement(ours: pd.DataFrame, device: pd.DataFrame) -> dict:
    """The ``ssm_agreement`` section from the two pair tables."""
    po = set(zip(ours["a"], ours["b"])) if len(ours) else set()
    pd_ = set(zip(device["a"], device["b"])) if len(device) else set()
    ocf = set(zip(*[ours.loc[ours["cls"] == "car_following", k] for k in ("a", "b")])) if len(ours) else set()
    dcf = set(zip(*[device.loc[device["cls"] == "car_following", k] for k in ("a", "b")])) if len(device) else set()
    olat = po - ocf
    out: dict = {
        "pairs_ours": len(po), "pairs_device": len(pd_), "pairs_both": len(po & pd_),
        "jaccard_all": _jaccard(po, pd_),
        "car_following": {"pairs_ours": len(ocf), "pairs_device": len(dcf), "pairs_both": len(ocf & dcf),
                          "jaccard": _jaccard(ocf, dcf)},
        "lateral_merge": {"pairs_ours": len(olat),
                          "pairs_device": int((device["cls"] == "lateral_merge").sum()) if len(device) else 0,
                          "pairs_ours_also_logged_by_device": len(olat & pd_),
                          "share_ours_not_logged": (len(olat - pd_) / len(olat)) if olat else None},
        "device_collision_pairs": int((device["cls"] == "collision").sum()) if len(device) else 0,
        "device_type_counts": (device["type_cls"].value_counts().to_dict() if len(device) else {}),
    }
    both = sorted(ocf & dcf)
    if both:
        o = ours.set_index(["a", "b"])["min_ttc"]
        d = device.set_index(["a", "b"])["min_ttc"]
        diff = np.array([o[k] - d[k] for k in both], dtype=float)
        diff = diff[np.isfinite(diff)]
        if len(diff):
            out["car_following"].update(
                min_ttc_diff_median_abs_s=float(np.median(np.abs(diff))),
                min_ttc_diff_p90_abs_s=float(np.percentile(np.abs(diff), 90)),
                min_ttc_diff_median_signed_s=float(np.median(diff)), min_ttc_pairs_compared=int(len(diff)))
    return out


def ssm_agreement(traj: pd.DataFrame, conflicts: pd.DataFrame, dt: float = 0.1, ttc_thr: float = 1.5,
                  drac_thr: float = 3.4, chunk_steps: int = 100, breaks: dict[int, list[int]] | None = None
                  ) -> tuple[dict, pd.DataFrame, pd.DataFrame]:
    """(section, our pairs, device pairs) for one run; device conflicts before the first frame are left out;
    ``breaks``: the frames at which vehicles teleported (see ``_dense_chunks``)."""
    t_from = float(traj["t"].min()) if len(traj) else -np.inf
    ours = ground_truth_pairs(traj, dt, ttc_thr, drac_thr, chunk_steps, breaks)
    if len(traj) and len(ours):
        # frames → simulation time: t = t0 + (frame − f0)·dt
        t0, f0 = float(traj["t"].iloc[0]), int(traj["frame"].iloc[0])
        ours["time"] = t0 + (ours["time"] / dt - f0) * dt
    dev = device_pairs(conflicts, traj, ttc_thr, drac_thr, t_from=t_from)
    sec = agreement(ours, dev)
    sec.update(method=f"ssm_events per recording on {chunk_steps}-frame chunks of the streamed trajectories",
               ttc_threshold_s=ttc_thr, drac_threshold_mps2=drac_thr,
               tracks_broken_at_teleports=sum(len(f) for f in (breaks or {}).values()))
    return sec, ours, dev


def bbox_contacts(traj: pd.DataFrame, dt: float = 0.1, chunk_steps: int = 100) -> pd.DataFrame:
    """Pairs whose bounding boxes overlap at some step (``ssm_events`` ``collision_bbox``) on the simulated
    trajectories, chunked like ``ground_truth_pairs``: a, b (a < b) and the time of the first contact.

    Physical contact, unlike SUMO's collision output, which registers a collision as soon as the follower is
    closer than its minGap (collisionMinGapFactor 1), bumpers apart.
    """
    best: dict[tuple[int, int], float] = {}
    for start, ids, xy, _, present, length, width in _dense_chunks(traj, chunk_steps, overlap=0):
        first = ssm_events(xy, length, width, present, dt=dt).pair_first_step["collision_bbox"]
        for i, j in zip(*np.nonzero(np.triu(first >= 0, 1))):
            key = (int(min(ids[i], ids[j])), int(max(ids[i], ids[j])))
            best[key] = min(best.get(key, np.inf), (start + int(first[i, j])) * dt)
    return pd.DataFrame({"a": [k[0] for k in best], "b": [k[1] for k in best], "time": list(best.values())})


def agreement_lines(ag: dict | None) -> list[str]:
    """Markdown of an ``ssm_agreement`` section (a run's, or runs pooled by ``sim_bridge.pool``)."""
    if not ag:
        return []
    cf = ag["car_following"]
    lat = ag["lateral_merge"]
    return ["", "## Our SSM on the simulated ground truth vs SUMO's SSM device", "",
            f"Method: {ag.get('method')}; pairs with TTC < {ag['ttc_threshold_s']} s or DRAC > "
            f"{ag['drac_threshold_mps2']} m/s².", "",
            "| class | pairs (ours) | pairs (device) | both | Jaccard |", "|---|---|---|---|---|",
            f"| all | {ag['pairs_ours']} | {ag['pairs_device']} | {ag['pairs_both']} | {_f(ag['jaccard_all'])} |",
            f"| car-following (same lane) | {cf['pairs_ours']} | {cf['pairs_device']} | {cf['pairs_both']} | "
            f"{_f(cf['jaccard'])} |",
            f"| lateral / merge | {lat['pairs_ours']} | {lat['pairs_device']} | "
            f"{lat['pairs_ours_also_logged_by_device']} | — |", "",
            f"Car-following pairs found by both: min TTC ours − device, |median| "
            f"{_f(cf.get('min_ttc_diff_median_abs_s'))} s, |p90| {_f(cf.get('min_ttc_diff_p90_abs_s'))} s, "
            f"signed median {_f(cf.get('min_ttc_diff_median_signed_s'))} s "
            f"({cf.get('min_ttc_pairs_compared', 0)} pairs). Device collision pairs: "
            f"{ag.get('device_collision_pairs', 0)}.", "",
            "Why they differ (not forced to agree): our TTC needs only lateral overlap of the two boxes, so "
            "a vehicle changing lane into another's path is a (lateral / merge) conflict for us, while the "
            "device classifies encounters by lanes and junction conflict areas (following / merging / "
            "crossing) and sees a lane change on an edge only once both share a lane — late or not at all; "
            "our gap comes from centre positions and lengths and our speed from a line fitted to ±0.2 s of x, "
            "the device uses SUMO's own gap and speed; the device only sees foes within its range."]
