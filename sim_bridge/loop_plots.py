"""Figures of a closed-loop run (matplotlib Agg, written atomically into the run folder).

- ``prediction_by_horizon.png``: ADE and FDE at 1/3/5 s per predictor (from metrics ``prediction``);
- ``conflict_pr_by_horizon.png``: precision and recall of predicted conflicts vs the SSM device by horizon;
- ``conflict_leads.png``: per horizon, the share of detected device conflicts first flagged at least L seconds before
  their onset (from ``conflict_leads.parquet``: how early each predictor warned, not only its median);
- ``time_space_lane<L>.png``: x over t on one lane — simulated trajectories (grey) with the 5 s predictions
  made at sampled ticks (coloured, one colour per predictor; which predictors:
  ``closed_loop.time_space_predictors``) and the simulated futures of the same ticks; the part of the plane
  beyond the recorded road's end is shaded (vehicles leave the stream there, predictions run on, uncut).
Every plotted value comes from this run's measurements. Titles begin with the run (``run``: scenario and seed,
or the runs pooled); a value a series lacks at a horizon is named in its legend entry, never dropped silently.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from lagat.plots import HORIZONS, palette, save_figure  # noqa: E402
from sim_bridge.conflict_prediction import scored_predictors  # noqa: E402
from sim_bridge.network import LaneMap  # noqa: E402

TIME_SPACE_COLUMNS = ("recording", "vehicle_id", "frame", "t", "x", "lane")   # the trajectories ``time_space`` reads


def _num(v) -> float:
    return float(v) if v is not None else np.nan


def _label(name: str, values: list[float]) -> str:
    """A line's legend entry, naming the horizons it has no value at (no sample; precision of no warning, recall
    of no device conflict), which the line would otherwise leave out without a trace."""
    missing = [h for h, v in zip(HORIZONS, values) if np.isnan(v)]
    return f"{name} (n/a at {', '.join(missing)})" if missing else name


def _title(run: str, text: str) -> str:
    """A figure's title, led by the run(s) it shows (a figure copied into a paper keeps where it came from)."""
    return f"{run} — {text}" if run else text


def prediction_by_horizon(prediction: dict, path: Path, run: str = "") -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    x = np.arange(len(HORIZONS))
    colours = palette(prediction)
    for name, sec in prediction.items():
        for ax, key in zip(axes, ("ade", "fde")):
            y = [_num(sec[h][key]) for h in HORIZONS]
            ax.plot(x, y, marker="o", label=_label(name, y), color=colours[name])
    for ax, key in zip(axes, ("ADE (m)", "FDE (m)")):
        ax.set_xticks(x, HORIZONS)
        ax.set_xlabel("horizon")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)    # ADE and FDE are n/a at the same horizons: no sample
    n = next(iter(prediction.values()))["5s"]["n"] if prediction else 0
    fig.suptitle(_title(run, f"Closed-loop displacement error vs simulated futures (n at 5 s = {n})"), fontsize=10)
    return save_figure(fig, path)


def conflict_pr_by_horizon(conflicts: dict, path: Path, run: str = "") -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    x = np.arange(len(HORIZONS))
    names = scored_predictors(conflicts)
    colours = palette(names)
    for name in names:
        for ax, key in zip(axes, ("precision", "recall")):
            y = [_num(conflicts[name][h][key]) for h in HORIZONS]
            ax.plot(x, y, marker="o", label=_label(name, y), color=colours[name],
                    linestyle="--" if name == "ground_truth" else "-")
    for ax, key in zip(axes, ("precision", "recall")):
        ax.set_xticks(x, HORIZONS)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("horizon")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)     # one per panel: precision and recall are n/a at different horizons
    fig.suptitle(_title(run, f"Predicted TTC/DRAC conflicts vs SUMO's SSM device "
                             f"({conflicts.get('device_conflicts', 0)} device conflicts)"), fontsize=10)
    return save_figure(fig, path)


def conflict_leads(leads: pd.DataFrame, names: list[str], path: Path, run: str = "") -> Path:
    """Survival curve of lead times per predictor (of ``names``, in that order) and horizon: the share of its
    detections with lead ≥ L; a predictor without detection at a horizon is in its legend with (0), also in a
    panel where no predictor detected any; a single detection is a marker (its step line has no length)."""
    fig, axes = plt.subplots(1, len(HORIZONS), figsize=(12, 3.6), sharey=True)
    colours = palette(names)
    for ax, h in zip(axes, HORIZONS):
        for name in names:
            v = np.sort(leads.loc[(leads["horizon"] == h) & (leads["predictor"] == name), "lead_s"].to_numpy(float))
            ax.step(v, 1.0 - np.arange(len(v)) / len(v), where="post", color=colours[name],
                    label=f"{name} ({len(v)})", linestyle="--" if name == "ground_truth" else "-",
                    marker="o" if len(v) == 1 else None)     # one point: a step line of no length, not drawn
        ax.set_title(f"horizon {h}", fontsize=9)
        ax.axvline(0.0, color="grey", linewidth=0.8)
        ax.set_xlabel("lead time L = onset − first warning (s)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)     # every predictor, also where none detected anything (as the other figures)
    axes[0].set_ylabel("share of detections with lead ≥ L")
    fig.suptitle(_title(run, "How long before its onset each detected device conflict was first flagged "
                             "(detections per predictor in brackets; < 0: first flagged once under way)"),
                 fontsize=10)
    return save_figure(fig, path)


def time_space(traj: pd.DataFrame, samples: list[dict], path_stem: Path, max_ticks: int = 6,
               run: str = "", lane_map: LaneMap | None = None) -> Path | None:
    """One lane's time–space diagram; ``samples`` from ``ClosedLoopObserver`` (t, ids, lane, recording,
    x0, true future x + presence, predicted x per predictor). Picks the recording/lane with most samples. With
    ``lane_map``, the end of the recorded road is marked (``_mark_road_end``)."""
    if not samples or len(traj) == 0:
        return None
    count: dict[tuple[str, int], int] = {}
    for s in samples:
        for rec, ln in zip(s["recording"], s["lane"]):
            count[(rec, int(ln))] = count.get((rec, int(ln)), 0) + 1
    rec, lane = max(count, key=count.get)
    fig, ax = plt.subplots(figsize=(10, 5))
    sub = traj[(traj["recording"] == rec) & (traj["lane"] == lane)]
    t_lo = min(s["t"] for s in samples[:max_ticks])
    t_hi = max(s["t"] for s in samples[:max_ticks]) + 5.0
    sub = sub[(sub["t"] >= t_lo - 3) & (sub["t"] <= t_hi)]
    for _, g in sub.groupby("vehicle_id"):
        tt, xx = g["t"].to_numpy(), g["x"].to_numpy()
        brk = np.flatnonzero(np.diff(g["frame"].to_numpy()) > 1) + 1
        for a, b in zip(np.r_[0, brk], np.r_[brk, len(tt)]):
            ax.plot(tt[a:b], xx[a:b], color="0.75", lw=0.8, zorder=1)
    seen = set()
    colours = palette(samples[0]["pred_x"])
    for s in samples[:max_ticks]:
        pick = np.flatnonzero((s["recording"] == rec) & (s["lane"] == lane))
        steps = s["t"] + 0.1 * np.arange(1, s["true_x"].shape[1] + 1)
        for r in pick:
            m = s["present"][r]
            lab = "simulated future" if "sim" not in seen else None
            seen.add("sim")
            ax.plot(steps[m], s["true_x"][r][m], color="black", lw=1.2, zorder=3, label=lab)
            for name, px in s["pred_x"].items():
                lab = name if name not in seen else None
                seen.add(name)
                ax.plot(np.r_[s["t"], steps], np.r_[s["x0"][r], px[r]], color=colours[name], lw=1.0,
                        ls="--", zorder=4, label=lab)
    if lane_map is not None:
        _mark_road_end(ax, lane_map.carriageway_of(str(rec)).length)
    ax.set_xlabel("simulation time (s)")
    ax.set_ylabel("x along travel (m)")
    ax.set_title(_title(run, f"Time–space, {rec} lane {lane}: simulated (grey/black) vs 5 s predictions (dashed) "
                             f"from {min(max_ticks, len(samples))} ticks"), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    return save_figure(fig, Path(f"{path_stem}_lane{lane}.png"))


def _mark_road_end(ax, road_end: float) -> None:
    """A line at the recorded road's end and the plane beyond it shaded: a vehicle leaves the trajectories there,
    while a prediction made shortly before runs on past it (drawn whole), which without the mark reads as a
    vehicle still on the road."""
    ax.axhline(road_end, color="dimgrey", lw=1.0, zorder=2, label=f"end of the recorded road (x = {road_end:.0f} m)")
    top = ax.get_ylim()[1]
    if top > road_end:
        ax.axhspan(road_end, top, color="0.9", zorder=0, label="beyond the road: predictions only")
        ax.set_ylim(top=top)
