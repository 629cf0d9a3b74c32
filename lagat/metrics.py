"""Displacement metrics and SSM rates (DESIGN §6), accumulated over batches.

Samples: target nodes (``target_mask``). For ADE/FDE/NLL/miss rate at horizon H (T_H steps) only samples
whose known future covers all T_H steps count, using that horizon's own head; ``n`` is reported.
``coverage50`` / ``coverage95``: shares of those samples whose true position at H lies inside the predicted
50 % / 95 % ellipse. NLL alone cannot say whether a model's spreads are too narrow or too wide; these can
(below the level: too narrow), and the two together show heavy tails (50 % over, 95 % under).
RMSE at 1..5 s follows the CS-LSTM protocol: from the 5 s head, sqrt of the mean over samples of the
squared Euclidean error at that step (samples with a known future at that step). ``first_step_rmse``: the same
at the first predicted step (0.1 s) of the 1 s head, the step a closed-loop rollout applies (``sim_bridge.rollout``),
where a model's error feeds back into its own history.
SSM rates: share of the same samples with ≥ 1 event within H, on predicted futures (horizon H's head) and
on the true futures, with the true presence mask for both (pairs and steps are identical in the two).
"""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import torch
from torch import Tensor

from lagat.bootstrap import ClusterTotals, paired_bootstrap
from lagat.losses import bivariate_nll, displacement_error, ellipse_d2, mahalanobis_sq
from lagat.schema import DT, HORIZON_NAMES, HORIZON_STEPS
from lagat.ssm import SSM_KINDS, ssm_events

MISS_THRESHOLD_M = 2.0
COVERAGE_LEVELS = (0.5, 0.95)
RMSE_STEPS = (10, 20, 30, 40, 50)


def horizon_samples(batch, steps: int) -> Tensor:
    """Target nodes whose future is known for all of the first ``steps`` steps."""
    return batch.target_mask & batch.fut_mask[:, :steps].all(dim=1)


class MetricAccumulator:
    """Sums over batches; ``result()`` gives ``{"1s": {ade, fde, nll?, coverage50?, coverage95?, miss_rate, n},
    ..., "rmse": {...}}`` (the ``?`` keys for probabilistic predictors)."""

    def __init__(self, probabilistic: bool = True, miss_threshold: float = MISS_THRESHOLD_M) -> None:
        self.probabilistic = probabilistic
        self.miss_threshold = miss_threshold
        # per-vehicle ADE / FDE sums per horizon when ``update`` gets cluster keys (paired bootstrap intervals)
        self.clusters: dict[str, dict[str, ClusterTotals]] = defaultdict(lambda: defaultdict(ClusterTotals))
        self.sums: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.rmse_sq = defaultdict(float)
        self.rmse_n = defaultdict(int)
        self.first_sq, self.first_n = 0.0, 0

    @torch.no_grad()
    def update(self, preds: dict[int, Tensor], batch, clusters: np.ndarray | None = None) -> None:
        """Add a batch; ``clusters`` (one key per node, e.g. ``lagat.bootstrap.cluster_keys``) also keeps
        per-vehicle sums for ``paired_bootstrap``."""
        for t in HORIZON_STEPS:
            keep = horizon_samples(batch, t)
            if not keep.any():
                continue
            p, y = preds[t][keep], batch.fut[keep, :t]
            err = displacement_error(p, y)
            s = self.sums[HORIZON_NAMES[t]]
            s["n"] += int(keep.sum())
            s["ade"] += float(err.mean(dim=1).sum())
            s["fde"] += float(err[:, -1].sum())
            s["miss"] += float((err[:, -1] > self.miss_threshold).sum())
            if self.probabilistic:
                s["nll"] += float(bivariate_nll(p, y).mean(dim=1).sum())
                d2 = mahalanobis_sq(p[:, -1], y[:, -1])[0]
                for level in COVERAGE_LEVELS:
                    s[_coverage_key(level)] += float((d2 <= ellipse_d2(level)).sum())
            if clusters is not None:
                key = clusters[keep.numpy()]
                self.clusters[HORIZON_NAMES[t]]["ade"].add(key, err.mean(dim=1).numpy())
                self.clusters[HORIZON_NAMES[t]]["fde"].add(key, err[:, -1].numpy())
        for k in RMSE_STEPS:
            sq, n = _squared_error(preds[max(HORIZON_STEPS)], batch, k)
            self.rmse_sq[k] += sq
            self.rmse_n[k] += n
        sq, n = _squared_error(preds[min(HORIZON_STEPS)], batch, 1)
        self.first_sq += sq
        self.first_n += n

    def result(self) -> dict:
        out: dict = {}
        for t in HORIZON_STEPS:
            name = HORIZON_NAMES[t]
            s = self.sums.get(name)
            n = int(s["n"]) if s else 0
            row = {"n": n, "ade": math.nan, "fde": math.nan, "miss_rate": math.nan}
            if n:
                row.update(ade=s["ade"] / n, fde=s["fde"] / n, miss_rate=s["miss"] / n)
            if self.probabilistic:
                row["nll"] = s["nll"] / n if n else math.nan
                for key in map(_coverage_key, COVERAGE_LEVELS):
                    row[key] = s[key] / n if n else math.nan
            out[name] = row
        out["rmse"] = {f"{k // 10}s": (math.sqrt(self.rmse_sq[k] / self.rmse_n[k]) if self.rmse_n[k] else math.nan)
                       for k in RMSE_STEPS}
        out["rmse_n"] = {f"{k // 10}s": int(self.rmse_n[k]) for k in RMSE_STEPS}
        out["first_step_rmse"] = math.sqrt(self.first_sq / self.first_n) if self.first_n else math.nan
        out["first_step_n"] = self.first_n
        return out


def _squared_error(pred: Tensor, batch, step: int) -> tuple[float, int]:
    """Sum of squared Euclidean errors at ``step`` (1-based) over the target nodes whose future is known there, and
    their count: the parts of an RMSE that add up over batches."""
    ok = batch.target_mask & batch.fut_mask[:, step - 1]
    if not ok.any():
        return 0.0, 0
    e = pred[ok, step - 1, 0:2] - batch.fut[ok, step - 1]
    return float((e * e).sum()), int(ok.sum())


def _coverage_key(level: float) -> str:
    return f"coverage{round(100 * level)}"


def paired_horizons(acc: dict[str, MetricAccumulator], reference: str) -> dict:
    """``{horizon: {ade|fde: paired_bootstrap(...)}}``: the reference predictor against each other one, from
    the per-vehicle sums the accumulators kept (``update(..., clusters)``)."""
    return {h: {m: paired_bootstrap({name: a.clusters[h][m] for name, a in acc.items()}, reference)
                for m in ("ade", "fde")} for h in (HORIZON_NAMES[t] for t in HORIZON_STEPS)}


def scene_slices(batch) -> list[slice]:
    """Node ranges of the scenes in a PyG batch (a single Data is one scene)."""
    ptr = getattr(batch, "ptr", None)
    if ptr is None:
        return [slice(0, int(batch.num_nodes))]
    ptr = ptr.tolist()
    return [slice(a, b) for a, b in zip(ptr[:-1], ptr[1:])]


def step_jitter(start: np.ndarray | None, traj: np.ndarray) -> np.ndarray:
    """Per trajectory, the mean ‖pₖ₊₁ − 2pₖ + pₖ₋₁‖ over its steps (``traj [N, T, 2]``, ``start [N, 2]`` = p at
    t; None: the origin, i.e. ``traj`` are displacements from p at t): the step-to-step noise of a trajectory,
    which any speed taken from its positions inherits (predicted means of per-step heads jitter; simulated
    motion hardly does). x and y are taken apart: a norm over a trailing axis of two is several times slower
    on these arrays, and the closed loop computes this for every scored sample."""
    n, steps = traj.shape[:2]
    if steps < 2:
        return np.zeros(n)
    x, y = np.ascontiguousarray(traj[..., 0]), np.ascontiguousarray(traj[..., 1])
    sx, sy = (0.0, 0.0) if start is None else (start[:, 0], start[:, 1])
    fx, fy = x[:, 1] - 2 * x[:, 0] + sx, y[:, 1] - 2 * y[:, 0] + sy          # the step around p₁ (p₀ = start)
    ax, ay = x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2], y[:, 2:] - 2 * y[:, 1:-1] + y[:, :-2]
    return (np.sqrt(fx * fx + fy * fy) + np.sqrt(ax * ax + ay * ay).sum(axis=1)) / (steps - 1)


class SSMRateAccumulator:
    """SSM event counts over the horizon samples, on predicted futures of one predictor and optionally on
    the true futures (``truth=True``: predictions are ignored and the true futures are scored), and the mean
    ``step_jitter`` of those futures beside them."""

    def __init__(self, truth: bool = False, dt: float = DT) -> None:
        self.truth = truth
        self.dt = dt
        self.counts = {HORIZON_NAMES[t]: dict.fromkeys(SSM_KINDS, 0) | {"n": 0, "jitter_m": 0.0}
                       for t in HORIZON_STEPS}

    def update(self, preds: dict[int, Tensor] | None, batch) -> None:
        last = batch.last_pos.detach().cpu().numpy().astype(np.float64)
        fut = batch.fut.detach().cpu().numpy().astype(np.float64)
        mask = batch.fut_mask.detach().cpu().numpy()
        tgt = batch.target_mask.detach().cpu().numpy()
        length = batch.length.detach().cpu().numpy()
        width = batch.width.detach().cpu().numpy()
        mu = None if self.truth else {t: p[..., 0:2].detach().cpu().numpy().astype(np.float64)
                                      for t, p in preds.items()}
        for sl in scene_slices(batch):
            samples = {t: tgt[sl] & mask[sl, :t].all(axis=1) for t in HORIZON_STEPS}
            if not any(s.any() for s in samples.values()):
                continue
            start = last[sl]
            # Each horizon's futures are scored on their own H steps, the true ones too: a speed fit that saw
            # steps past H would give the truth events a perfect prediction of those H steps cannot have.
            disp = {t: fut[sl, :t] if self.truth else mu[t][sl] for t in HORIZON_STEPS}
            per_h = {t: ssm_events(start[:, None] + disp[t], length[sl], width[sl], mask[sl, :t], self.dt,
                                   start=start, rows=samples[t]).within(t)
                     for t in HORIZON_STEPS if samples[t].any()}
            for t in HORIZON_STEPS:
                c = self.counts[HORIZON_NAMES[t]]
                s = samples[t]
                c["n"] += int(s.sum())
                if t in per_h:
                    for k in SSM_KINDS:
                        c[k] += int((per_h[t][k] & s).sum())
                    c["jitter_m"] += float(step_jitter(None, disp[t][s]).sum())

    def result(self) -> dict:
        kinds = (*SSM_KINDS, "jitter_m")
        return {h: {"n": c["n"], **{k: (c[k] / c["n"] if c["n"] else math.nan) for k in kinds}}
                for h, c in self.counts.items()}
