"""Predicted conflicts vs the conflicts SUMO's SSM device logs (DESIGN §6 (ii), issue 5 item 4).

At each scored tick t and horizon H, a pair (i, j) of the same scene is *predicted in conflict* when
``lagat.ssm.ssm_events`` on the predicted futures (absolute = last_pos + displacement, that horizon's own
head, ``start = last_pos``) finds a TTC below ``ttc_thr`` or a DRAC above ``drac_thr`` within the H steps.
As in ``lagat.metrics.SSMRateAccumulator``, predicted and true futures use the same true presence mask, so
pairs and steps are identical in the two. The ground-truth row applies the same function to the simulated
futures, cut to the same H steps (speeds are fitted over neighbouring steps, so the steps after H must not
enter) — the reference a predictor can at best reach with our SSM definition.

The device's side: the device logs one conflict per encounter (ego/foe rows of one encounter merged) whose
min TTC < ``ttc_thr`` or max DRAC > ``drac_thr``; its per-step output (``--device.ssm.trajectories``,
``ssm_device.read_ssm``) gives the *breach steps*, at which its TTC was below or its DRAC above the threshold,
on the frames' clock (``ssm_device``). A *device conflict* here is one breach episode: an encounter's breach
steps split where more than ``EPISODE_GAP_S`` (1 s) passes without one (on sqm_w1 one encounter can hold breaches
a minute apart). A pair is *in conflict within H of t* when one of its breach steps lies in (t, t+H] — the
instants the H predicted steps cover — and both vehicles are nodes of the same scene at t (pairs with a vehicle
we cannot predict are out of scope, counted separately). So a pair that stays in breach over several ticks is in
conflict at each of them, as our SSM on the simulated truth finds it. Without per-step output (``steps`` None) an
encounter is one conflict with one breach step, the instant of its extreme value (``min_ttc_time``, or
``max_drac_time`` when only DRAC breached) — how the scoring dated it before.

Precision, recall and F1 are micro-averaged over (tick, pair) instances. Lead time: per device conflict
detected at some tick, its onset (first breach step) minus the earliest tick that flagged the pair for it — how
far ahead of the breach's start it was anticipated: at most H, and negative (by at most the episode's length)
when the first warning came only once the breach was under way (or the pair first became a scene's nodes then);
the median over detected conflicts. ``paired_lead``: on the conflicts both the first predictor and another
detected, the mean difference of their leads (``paired_leads``).

``paired_f1``: the first predictor's F1 minus each other predictor's, with percentile intervals from
resampling whole vehicles (every (tick, pair) instance of a pair together — a pair stays in conflict, or
predicted so, over consecutive ticks — and each pair weighted by both its vehicles' draws, so the pairs that
share a vehicle move together; conservative, see ``lagat.bootstrap.resampled_means``), the same vehicles for
both predictors in each resample. Each comparison is over the pairs that either of its two predictors flagged
or the device logged, so it is the same whichever other predictors ran beside. A run has few device conflicts
(10 on sqm_w2), so an F1 difference between two predictors is often within its noise; the interval says so.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np
import pandas as pd

from lagat.bootstrap import (LEVEL, N_BOOT, format_interval, key_groups, percentile_interval, resampled_means,
                             share_ahead, strata_phrase)
from lagat.schema import HORIZON_NAMES, HORIZON_STEPS
from lagat.ssm import ssm_events

if TYPE_CHECKING:       # only a type here: sim_bridge.pool reads these tables without loading torch
    from sim_bridge.scoring import PendingTick

GROUND_TRUTH = "ground_truth"   # the conflict tables' row of the simulated futures: no predictor's name
_EPS = 1e-6


def flagged_pairs(traj: np.ndarray, length: np.ndarray, width: np.ndarray, present: np.ndarray,
                  start: np.ndarray, ttc_thr: float, drac_thr: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Row pairs ``(i, j)``, i < j, in TTC/DRAC breach at any of the steps of ``traj`` (one horizon's)."""
    ev = ssm_events(traj, length, width, present, dt=dt, ttc_thr=ttc_thr, drac_thr=drac_thr, start=start)
    f = (ev.pair_first_step["ttc_violation"] >= 0) | (ev.pair_first_step["drac_exceedance"] >= 0)
    return np.nonzero(np.triu(f | f.T, 1))


EPISODE_GAP_S = 1.0   # breach steps closer than this are one conflict: the scoring's finest tick spacing and horizon


def device_events(conflicts: pd.DataFrame, ttc_thr: float, drac_thr: float, steps: pd.DataFrame | None = None,
                  episode_gap_s: float = EPISODE_GAP_S) -> pd.DataFrame:
    """Device conflicts as ``(a, b, time, …)`` with a < b int ids: one row per *breach episode* of an encounter
    — its breach steps (``steps``: ``ssm_device.STEP_COLUMNS``, row ``conflict`` of ``conflicts``; TTC below /
    DRAC above the threshold) split where more than ``episode_gap_s`` passes without one, since the device logs a
    whole encounter as one conflict and on a congesting site one encounter can hold breaches a minute apart.
    ``time`` is the episode's onset, ``instants`` its sorted breach steps, ``encounter`` numbers the encounters,
    ``extreme_time`` the instant of the encounter's min TTC (max DRAC when only DRAC breached). Without per-step
    output, or for an encounter none of whose steps breached, one row dated at that extreme (as before them)."""
    cols = ["a", "b", "time", "measure", "min_ttc", "max_drac", "begin", "extreme_time", "instants", "encounter"]
    empty = pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    if conflicts is None or len(conflicts) == 0:
        return empty
    c = conflicts.reset_index(drop=True)
    ttc = c["min_ttc"].to_numpy(float)
    drac = c["max_drac"].to_numpy(float)
    by_ttc = np.isfinite(ttc) & (ttc < ttc_thr)
    by_drac = np.isfinite(drac) & (drac > drac_thr)
    keep = (by_ttc | by_drac) & (c["ego_id"].to_numpy() > 0) & (c["foe_id"].to_numpy() > 0)
    if not keep.any():   # e.g. PET-only encounters, or vehicles never framed: none is a TTC / DRAC conflict
        return empty
    ego, foe = c["ego_id"].to_numpy(np.int64)[keep], c["foe_id"].to_numpy(np.int64)[keep]
    t = np.where(by_ttc, c["min_ttc_time"].to_numpy(float), c["max_drac_time"].to_numpy(float))[keep]
    breach: dict[int, np.ndarray] = {}
    if steps is not None and len(steps):
        st = steps[(steps["ttc"].to_numpy(float) < ttc_thr) | (steps["drac"].to_numpy(float) > drac_thr)]
        breach = {int(k): g.to_numpy(float) for k, g in st.groupby("conflict")["time"]}
    ev = pd.DataFrame({"a": np.minimum(ego, foe), "b": np.maximum(ego, foe), "extreme_time": t,
                       "measure": np.where(by_ttc[keep], "ttc", "drac"), "min_ttc": ttc[keep],
                       "max_drac": drac[keep], "begin": c["begin"].to_numpy(float)[keep],
                       "end": c["end"].to_numpy(float)[keep] if "end" in c else c["begin"].to_numpy(float)[keep],
                       "stepped": [breach.get(int(r), np.empty(0)) for r in np.flatnonzero(keep)]})
    # the device logs an encounter from both sides (begin may differ by a step): rows of one pair whose
    # [begin, end] intervals overlap are one encounter, its breach steps the union of both sides'
    ev = ev.sort_values(["a", "b", "begin"]).reset_index(drop=True)
    same_pair = (ev["a"].to_numpy()[1:] == ev["a"].to_numpy()[:-1]) & (ev["b"].to_numpy()[1:] == ev["b"].to_numpy()[:-1])
    prev_end = ev.groupby(["a", "b"])["end"].cummax().to_numpy()[:-1]
    new = np.r_[True, ~(same_pair & (ev["begin"].to_numpy()[1:] <= prev_end + 0.1 + _EPS))]
    ev["encounter"] = np.cumsum(new) - 1
    ev = (ev.sort_values("extreme_time").groupby("encounter", as_index=False)
          .agg(a=("a", "first"), b=("b", "first"), extreme_time=("extreme_time", "min"), measure=("measure", "first"),
               min_ttc=("min_ttc", "min"), max_drac=("max_drac", "max"), begin=("begin", "min"),
               stepped=("stepped", lambda v: np.unique(np.round(np.concatenate(list(v)), 6)))))
    episodes = [_episodes(inst, episode_gap_s) if len(inst) else [np.array([tx])]
                for inst, tx in zip(ev["stepped"], ev["extreme_time"])]
    ev = ev.loc[np.repeat(ev.index, [len(e) for e in episodes])].reset_index(drop=True)
    ev["instants"] = [i for e in episodes for i in e]
    ev["time"] = [float(i[0]) for i in ev["instants"]]
    return ev[cols].sort_values(["time", "a", "b"]).reset_index(drop=True)


def _episodes(instants: np.ndarray, gap_s: float) -> list[np.ndarray]:
    """Sorted breach steps split where more than ``gap_s`` passes between two of them."""
    return np.split(instants, np.flatnonzero(np.diff(instants) > gap_s + _EPS) + 1)


def ticks_covering(tick_t: np.ndarray, instants: np.ndarray, horizon_s: float) -> np.ndarray:
    """Indices of the (sorted) tick times t whose horizon covers one of the (sorted) ``instants``: some
    instant in (t, t + H]. The H predicted steps of tick t are the instants t + dt … t + H; the state at t itself
    is observed, not predicted."""
    instants = np.asarray(instants, dtype=float)
    first_after = np.searchsorted(instants, tick_t + _EPS, side="right")          # first instant > t
    first_beyond = np.searchsorted(instants, tick_t + horizon_s + _EPS, side="right")   # first instant > t + H
    return np.flatnonzero(first_beyond > first_after)


def tick_spacing_steps(tick_t: np.ndarray, dt: float) -> list[int] | None:
    """``[min, max]`` steps between consecutive scored ticks (None with fewer than two). ``every_steps`` is
    the block length of ``ConflictPredictionScorer.wants``, not the spacing: with ``--predict-every`` 10 and
    ``--conflict-every`` 5 every tick is scored, 10 steps apart, and with 3 and 10 the first tick of each 10-step
    block, 9 or 12 steps apart; this is what a run's leads and per-tick counts were sampled at."""
    if len(tick_t) < 2:
        return None
    gaps = np.rint(np.diff(np.asarray(tick_t, dtype=float)) / dt).astype(np.int64)
    return [int(gaps.min()), int(gaps.max())]


def spacing_phrase(cp: dict) -> str:
    """How far apart the scored ticks were: the first tick of each block of ``every_steps`` steps, which is
    every ``every_steps`` steps only when that is a multiple of ``--predict-every`` (``tick_spacing_steps``; a
    pooled section spans its runs' spacings; one without ``spacing_steps``, made before it, says the block length
    alone)."""
    every, sp = cp["every_steps"], cp.get("spacing_steps")
    if not sp or sp == [every, every]:
        return f"every {every} steps"
    gaps = f"{sp[0]} steps" if sp[0] == sp[1] else f"{sp[0]}–{sp[1]} steps"
    return f"the first tick of every {every} steps, {gaps} apart"


@dataclass
class _TickNodes:
    t: float
    ids: np.ndarray       # sorted ids of all nodes
    scene: np.ndarray     # scene index aligned with ids


def paired_f1(counts: dict[str, np.ndarray], pairs: np.ndarray | Sequence[tuple[int, int]], reference: str,
              n_boot: int = N_BOOT, seed: int = 0, level: float = LEVEL, stratified: bool = False) -> dict:
    """F1 of ``reference`` minus every other predictor's over the same vehicle pairs: ``counts[name]`` is
    ``[C, 3]`` (TP, FP, FN instances per pair, rows aligned across predictors), ``pairs`` the two vehicles of
    each row (``[C, 2]``, array or list of tuples). F1 = 2·TP / (2·TP + FP + FN) is a ratio of sums, so
    resampling vehicles needs only these totals. ``p_higher`` = share of resamples in which the reference has
    the higher F1 (ties count half). ``stratified``: vehicles resampled apart per key group (a run when pooling, ``key_groups``)."""
    names = list(counts)
    c = np.stack([np.asarray(counts[n], dtype=float).reshape(-1, 3) for n in names], axis=1)   # [C, P, 3]
    num, den = 2 * c[..., 0], 2 * c[..., 0] + c[..., 1] + c[..., 2]
    ends = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    out = {"pairs": int(len(c)), "vehicles": int(len(np.unique(ends))), "versus": {}}
    if not len(c):
        return out
    with np.errstate(invalid="ignore", divide="ignore"):
        full = num.sum(axis=0) / den.sum(axis=0)
    boot = resampled_means(num, den, n_boot, seed, ends=ends, strata=key_groups(ends[:, 0]) if stratified else None)
    r = names.index(reference)
    for j, name in enumerate(names):
        if j == r:
            continue
        diff = boot[:, r] - boot[:, j]
        diff = diff[np.isfinite(diff)]
        whole = full[r] - full[j]
        out["versus"][name] = {
            "diff": float(whole) if np.isfinite(whole) else None,
            "diff_ci": percentile_interval(diff, level),
            "p_higher": share_ahead(diff)}
    return out


def precision_recall_f1(tp: int, fp: int, fn: int) -> tuple[float | None, float | None, float | None]:
    """Micro-averaged over instances; precision None when nothing was flagged, recall None when there was
    nothing to find. F1 = 2·TP / (2·TP + FP + FN), the form ``paired_f1`` resamples: 0 for a predictor that
    flagged nothing while the device logged conflicts, None only when there was neither."""
    prec = tp / (tp + fp) if tp + fp else None
    rec = tp / (tp + fn) if tp + fn else None
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else None
    return prec, rec, f1


PAIR_COLUMNS = ("horizon", "predictor", "a", "b", "tp", "fp", "fn")


def pair_count_rows(horizon: str, flagged: dict[str, set], truth: dict) -> pd.DataFrame:
    """The run's conflict scoring per vehicle pair, one row per (predictor, pair) with any instance: TP / FP /
    FN (tick, pair) instances of each predictor's ``flagged`` set against the ``truth`` instances of one
    horizon. Lossless for what follows from it (every F1 and ``paired_f1``), so runs can be pooled later
    (``sim_bridge.pool``); a device pair has a row for every predictor (its TP or FN)."""
    recs = []
    for name, keys in flagged.items():
        cnt: dict[tuple[int, int], list[int]] = {}
        for col, inst in ((0, keys & truth.keys()), (1, keys - truth.keys()), (2, truth.keys() - keys)):
            for key in inst:
                cnt.setdefault(key[1:], [0, 0, 0])[col] += 1
        recs += [(horizon, name, a, b, *c) for (a, b), c in sorted(cnt.items())]
    df = pd.DataFrame.from_records(recs, columns=list(PAIR_COLUMNS))
    return df.astype({"a": np.int64, "b": np.int64, "tp": np.int64, "fp": np.int64, "fn": np.int64})


LEAD_COLUMNS = ("horizon", "predictor", "a", "b", "time", "lead_s")


def lead_rows(detections: list[tuple]) -> pd.DataFrame:
    """The run's detected device conflicts, one row per (horizon, predictor, conflict): its pair, instant and
    lead time. What a median lead over several runs needs (``sim_bridge.pool``); sorted, so runs compare."""
    df = pd.DataFrame.from_records(detections, columns=list(LEAD_COLUMNS))
    df = df.astype({"a": np.int64, "b": np.int64, "time": float, "lead_s": float})
    return df.sort_values(["horizon", "predictor", "time", "a", "b"], kind="stable").reset_index(drop=True)


def median_lead(leads) -> float | None:
    """The median lead time (s) over detected conflicts; None when none was detected."""
    leads = np.asarray(leads, dtype=float)
    return float(np.median(leads)) if len(leads) else None


def paired_leads(table: pd.DataFrame, compared: list[str], stratified: bool = False) -> dict | None:
    """``compared[0]`` against each other predictor from one horizon's ``lead_rows``: on the device conflicts
    both detected, the mean of (reference's lead − other's) in seconds (positive = the reference warned
    earlier), with a percentile interval resampling vehicles as ``paired_f1`` does (a conflict weighted by both
    its vehicles' draws); ``p_earlier`` = share of resamples in which the reference's mean lead is longer (ties
    count half); and
    how many conflicts only one of the two detected (a lead is only defined where a predictor detected).
    None with fewer than two predictors."""
    if len(compared) < 2:
        return None
    key = ["a", "b", "time"]
    ref, out = compared[0], {"versus": {}}
    mine = table[table["predictor"] == ref][key + ["lead_s"]]
    for other in compared[1:]:
        theirs = table[table["predictor"] == other][key + ["lead_s"]]
        both = mine.merge(theirs, on=key, suffixes=("", "_other"))
        diff = (both["lead_s"] - both["lead_s_other"]).to_numpy(float)
        ends = both[["a", "b"]].to_numpy(np.int64)
        row = {"conflicts": int(len(both)), "only_reference": int(len(mine) - len(both)),
               "only_other": int(len(theirs) - len(both)), "diff_s": None, "diff_ci": None, "p_earlier": None}
        if len(both):
            boot = resampled_means(diff[:, None], np.ones(len(diff)), N_BOOT, 0, ends=ends,
                                   strata=key_groups(ends[:, 0]) if stratified else None)[:, 0]
            boot = boot[np.isfinite(boot)]
            row.update(diff_s=float(diff.mean()), diff_ci=percentile_interval(boot, LEVEL),
                       p_earlier=share_ahead(boot))
        out["versus"][other] = row
    return out


def paired_from_pairs(table: pd.DataFrame, compared: list[str], stratified: bool = False) -> dict | None:
    """``compared[0]`` against each other predictor from one horizon's pair rows: ``paired_f1`` of the two over
    the pairs either of them flagged or the device logged, with their count and vehicles. Each comparison
    takes only its own pairs, so it does not depend on which other predictors ran beside (a pair that only a
    third one flagged would add its vehicles to those resampled). None with fewer than two predictors."""
    if len(compared) < 2:
        return None
    ref, out = compared[0], {"versus": {}}
    for other in compared[1:]:
        t = table[table["predictor"].isin([ref, other])]
        pairs = sorted(set(zip(t["a"].tolist(), t["b"].tolist())))
        row = {p: i for i, p in enumerate(pairs)}
        counts = {}
        for name in (ref, other):
            mine = t[t["predictor"] == name]
            cnt = np.zeros((len(pairs), 3))
            at = [row[p] for p in zip(mine["a"].tolist(), mine["b"].tolist())]
            cnt[at] = mine[["tp", "fp", "fn"]].to_numpy(float)
            counts[name] = cnt
        res = paired_f1(counts, pairs, ref, stratified=stratified)
        versus = res["versus"].get(other, {"diff": None, "diff_ci": None, "p_higher": None})
        out["versus"][other] = {**versus, "pairs": res["pairs"], "vehicles": res["vehicles"]}
    return out


class ConflictPredictionScorer:
    """Collects predicted conflict pairs per scored tick; matches them with the device at the end."""

    def __init__(self, names: list[str], ttc_thr: float = 1.5, drac_thr: float = 3.4, dt: float = 0.1,
                 every_steps: int = 10) -> None:
        self.names = [*names, GROUND_TRUTH]
        self.ttc_thr, self.drac_thr, self.dt = ttc_thr, drac_thr, dt
        self.every_steps = max(1, int(every_steps))
        self._rows: list[np.ndarray] = []     # [k, 5]: tick index, horizon index, predictor index, a, b
        self.ticks: list[_TickNodes] = []
        self._origin: int | None = None      # frame of the first tick offered: where the blocks start
        self._last: int | None = None
        self.pair_table = pd.DataFrame(columns=list(PAIR_COLUMNS))   # set by ``result`` (pair_count_rows)
        self.lead_table = pd.DataFrame(columns=list(LEAD_COLUMNS))   # set by ``result``: one row per detection

    def wants(self, frame: int) -> bool:
        """Whether the (completed, in order) tick of ``frame`` is scored: the first tick of each block of
        ``every_steps`` frames, the blocks counted from the first tick offered. Blocks on the frame number itself
        cut the first one short wherever the first tick is not a multiple of ``every_steps`` (frame 630 on
        sqm_w2, after 60 s of warm-up and 3 s of history: 630 and 640 with blocks of 20)."""
        if self._origin is None:
            self._origin = frame
        block = (frame - self._origin) // self.every_steps
        if block == self._last:
            return False
        self._last = block
        return True

    def add(self, p: PendingTick) -> None:
        """Predicted (and true) conflict pairs of one completed tick, all horizons, all predictors."""
        tick = len(self.ticks)
        order = np.argsort(p.ids)
        self.ticks.append(_TickNodes(t=p.t, ids=p.ids[order], scene=p.scene[order]))
        b = p.pred.batch
        length, width = b.length.numpy().astype(np.float64), b.width.numpy().astype(np.float64)
        means = {n: p.pred.means(n) for n in self.names if n != GROUND_TRUTH}
        for s in np.unique(p.scene):
            rows = np.flatnonzero(p.scene == s)
            if len(rows) < 2:
                continue
            ids, L, W = p.ids[rows], length[rows], width[rows]
            start, pres = p.last_pos[rows], p.present[rows]
            for k, name in enumerate(self.names):
                for hi, h in enumerate(HORIZON_STEPS):
                    traj = (p.future[rows, :h] if name == GROUND_TRUTH
                            else start[:, None] + means[name][h][rows].astype(np.float64))
                    i, j = flagged_pairs(traj, L, W, pres[:, :h], start, self.ttc_thr, self.drac_thr, self.dt)
                    if len(i):
                        a, bb = np.minimum(ids[i], ids[j]), np.maximum(ids[i], ids[j])
                        self._rows.append(np.stack([np.full(len(i), tick), np.full(len(i), hi),
                                                    np.full(len(i), k), a, bb], axis=1).astype(np.int64))

    def _in_scope(self, tick: _TickNodes, a: int, b: int) -> bool:
        pos = np.searchsorted(tick.ids, [a, b])
        ok = (pos < len(tick.ids))
        if not ok.all():
            return False
        if tick.ids[pos[0]] != a or tick.ids[pos[1]] != b:
            return False
        return tick.scene[pos[0]] == tick.scene[pos[1]]

    def result(self, conflicts: pd.DataFrame, steps: pd.DataFrame | None = None, partial: bool = False) -> dict:
        """The ``conflict_prediction`` section, from the parsed device conflicts of the same run and their
        per-step values (``ssm_device.read_ssm``; None: each conflict dated by its extreme alone)."""
        events = device_events(conflicts, self.ttc_thr, self.drac_thr, steps)
        tick_t = np.array([k.t for k in self.ticks])
        pred = (np.concatenate(self._rows) if self._rows else np.zeros((0, 5), np.int64))
        out: dict = {"ttc_threshold_s": self.ttc_thr, "drac_threshold_mps2": self.drac_thr,
                     "ticks": len(self.ticks), "every_steps": self.every_steps,
                     "spacing_steps": tick_spacing_steps(tick_t, self.dt),
                     "device_conflicts": int(len(events)),
                     "device_encounters": int(events["encounter"].nunique()) if len(events) else 0,
                     "partial": partial,
                     "time_of_device_conflict": (
                         f"a breach episode of an encounter (the device's per-step TTC below / DRAC above the "
                         f"threshold, on the frames' clock; breach steps more than {EPISODE_GAP_S:g} s apart are two "
                         f"episodes): in conflict within H of tick t when one of its breach steps lies in (t, t+H]; "
                         f"lead = onset − first warning" if steps is not None else
                         "an encounter dated at the instant of its min TTC (max DRAC when only DRAC breached, on "
                         "the frames' clock): in conflict within H of tick t when it lies in (t, t+H]; lead = that "
                         "instant − first warning")}
        paired: dict[str, dict] = {}         # horizon -> paired_f1 section
        paired_lead: dict[str, dict] = {}    # horizon -> paired_leads section
        rows: list[pd.DataFrame] = []        # per horizon, the pair table (``pair_count_rows``)
        detections: list[tuple] = []         # LEAD_COLUMNS rows
        for hi, h in enumerate(HORIZON_STEPS):
            hs = h * self.dt
            pair_keys: dict[str, set] = {}       # predictor -> its flagged (tick, a, b) instances
            # truth instances (tick, a, b) and the events behind them
            truth: dict[tuple[int, int, int], list[int]] = {}
            for e, (a, b, inst) in enumerate(zip(events["a"], events["b"], events["instants"])):
                for k in ticks_covering(tick_t, inst, hs):
                    if self._in_scope(self.ticks[k], int(a), int(b)):
                        truth.setdefault((k, int(a), int(b)), []).append(e)
            scoped = {e for es in truth.values() for e in es}
            hname = HORIZON_NAMES[h]
            for pi, name in enumerate(self.names):
                sel = pred[(pred[:, 1] == hi) & (pred[:, 2] == pi)]
                keys = {(int(k), int(a), int(b)) for k, _, _, a, b in sel}
                tp_keys = keys & truth.keys()
                tp, fp, fn = len(tp_keys), len(keys) - len(tp_keys), len(truth) - len(tp_keys)
                first: dict[int, float] = {}
                for key in tp_keys:
                    for e in truth[key]:
                        t = tick_t[key[0]]
                        first[e] = min(first.get(e, math.inf), t)
                leads = [float(events["time"].iloc[e] - t) for e, t in first.items()]
                detections += [(hname, name, int(events["a"].iloc[e]), int(events["b"].iloc[e]),
                                float(events["time"].iloc[e]), lead) for e, lead in zip(first, leads)]
                prec, rec, f1 = precision_recall_f1(tp, fp, fn)
                out.setdefault(name, {})[hname] = {
                    "precision": prec, "recall": rec, "f1": f1, "tp": tp, "fp": fp, "fn": fn,
                    "predicted_pairs": len(keys), "device_pairs": len(truth),
                    "device_conflicts_in_scope": len(scoped), "device_conflicts_detected": len(first),
                    "median_lead_s": median_lead(leads),
                }
                pair_keys[name] = keys
            rows.append(pair_count_rows(hname, pair_keys, truth))
            paired_h = paired_from_pairs(rows[-1], [n for n in self.names if n != GROUND_TRUTH])
            if paired_h is not None:
                paired[hname] = paired_h
        self.pair_table = pd.concat(rows, ignore_index=True)
        self.lead_table = lead_rows(detections)
        compared = [n for n in self.names if n != GROUND_TRUTH]
        for h in map(HORIZON_NAMES.get, HORIZON_STEPS):
            sec = paired_leads(self.lead_table[self.lead_table["horizon"] == h], compared)
            if sec is not None:
                paired_lead[h] = sec
        if paired:
            out["paired_f1"] = paired_section(self.names[0], paired)
        if paired_lead:
            out["paired_lead"] = paired_section(self.names[0], paired_lead)
        return out


def scored_predictors(section: dict) -> list[str]:
    """The predictors (and ground truth) of a ``conflict_prediction`` section, in its order."""
    return [k for k, v in section.items() if isinstance(v, dict) and HORIZON_NAMES[HORIZON_STEPS[0]] in v]


def paired_section(reference: str, horizons: dict, **extra) -> dict:
    """A ``paired_f1`` / ``paired_lead`` section: its reference, how it was resampled, the per-horizon results."""
    return {"reference": reference, "unit": "vehicle", "resamples": N_BOOT, "level": LEVEL, **extra,
            "horizons": horizons}


def conflict_table_lines(section: dict) -> list[str]:
    """Markdown: P / R / F1 and median lead per predictor and horizon, then the paired F1 and lead differences,
    of a ``conflict_prediction`` section (a run's, or runs pooled by ``sim_bridge.pool``)."""
    lines = ["| predictor | P 1s | R 1s | F1 1s | P 3s | R 3s | F1 3s | P 5s | R 5s | F1 5s | median lead (s) at 1/3/5 s |",
             "|---" * 11 + "|"]
    for name in scored_predictors(section):
        s = section[name]
        cells = []
        for h in ("1s", "3s", "5s"):
            cells += [fmt_cell(s[h][k]) for k in ("precision", "recall", "f1")]
        cells.append("/".join(fmt_cell(s[h]["median_lead_s"], "{:.1f}") for h in ("1s", "3s", "5s")))
        label = f"{name} (upper reference)" if name == GROUND_TRUTH else name
        lines.append(f"| {label} | {' | '.join(cells)} |")
    return lines + paired_f1_lines(section.get("paired_f1")) + paired_lead_lines(section.get("paired_lead"))


def paired_f1_lines(pf: dict | None) -> list[str]:
    return _paired_lines(
        pf, lambda ref, iv: f"Paired F1 differences, {ref} − other (positive = {ref} better), {iv} (each pair "
                            f"weighted by both its vehicles' draws); P = share of resamples in which {ref} has the "
                            f"higher F1 (ties count half):",
        ["pairs", "vehicles", "F1 difference", "P"],
        lambda v: [str(v["pairs"]), str(v["vehicles"]), _diff_cell(v, "diff"), fmt_cell(v["p_higher"], "{:.3f}")])


def paired_lead_lines(pl: dict | None) -> list[str]:
    return _paired_lines(
        pl, lambda ref, iv: f"Paired lead times on the device conflicts both detected, {ref} − other (s; positive "
                            f"= {ref} warned earlier), mean with {iv}; P = share of resamples in which {ref}'s mean "
                            f"lead is longer (ties count half):",
        ["both detected", "only the reference", "only the other", "lead difference", "P"],
        lambda v: [str(v["conflicts"]), str(v["only_reference"]), str(v["only_other"]), _diff_cell(v, "diff_s"),
                   fmt_cell(v["p_earlier"], "{:.3f}")])


def _paired_lines(section: dict | None, caption, columns: list[str], cells) -> list[str]:
    """A paired section's table (none without one): ``caption(reference, the intervals' description)``, then a
    row per horizon and predictor compared, ``cells(its versus entry)``."""
    if not section or not section.get("horizons"):
        return []
    intervals = (f"{100 * section['level']:.0f} % intervals from {section['resamples']} resamples of whole "
                 f"vehicles{strata_phrase(section)}")
    lines = ["", caption(section["reference"], intervals), "", f"| horizon | versus | {' | '.join(columns)} |",
             "|---" * (len(columns) + 2) + "|"]
    for h, sec in section["horizons"].items():
        lines += [f"| {h} | {name} | {' | '.join(cells(v))} |" for name, v in sec["versus"].items()]
    return lines


def _diff_cell(v: dict, key: str) -> str:
    return "—" if v[key] is None or v["diff_ci"] is None else format_interval(v[key], v["diff_ci"])


def fmt_cell(v, fmt: str = "{:.2f}") -> str:
    """A table cell: "—" for a missing or non-finite value."""
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)
