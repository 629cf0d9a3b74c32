"""Surrogate safety measures (DESIGN §6): ONE function for predicted and true futures alike.

``ssm_events`` looks at every ordered pair (i, j), i ≠ j, of vehicles of ONE scene (same time t), at every
step where both are present, vectorised over pairs and steps:
- collision (centre): centre distance < ``collision_dist`` (2.0 m, paper);
- collision (bbox): axis-aligned boxes in the road frame overlap (|Δx| < (Lᵢ+Lⱼ)/2 and |Δy| < (Wᵢ+Wⱼ)/2);
- TTC, for j ahead of i (Δx = xⱼ − xᵢ > 0) with lateral overlap (|Δy| < (Wᵢ+Wⱼ)/2):
  gap = Δx − (Lᵢ+Lⱼ)/2 (bumper to bumper), closing = vᵢ − vⱼ (longitudinal speeds from the
  trajectories, below), TTC = gap / closing when gap > 0 and closing > ``CLOSING_EPS`` (1e-6 m/s: below it
  the closing is the line fit's round-off, so equal speeds have no TTC); violation if TTC < ``ttc_thr``;
- DRAC = closing² / (2·gap) under the same conditions; exceedance if > ``drac_thr``.
Longitudinal speeds are the slope of a least-squares line through the positions of the steps k − m … k + m
(m = ``SPEED_HALF_WINDOW``, present steps only; ``start`` = positions at t, when given, is one more point
before step 0). Why not finite differences: a model's predicted means are regressed step by step and jitter
(LA-GAT's reference checkpoint on the sqm_w2 test recording: median |second difference| of x 0.67 m per
0.1 s step, simulated truth 0.006 m), so (xₖ − xₖ₋₁)/dt swings by several m/s from step to step, and most
"predicted" TTC violations were those swings (28.5 % of the samples at 5 s, 5.9 % with the window; truth
0.4 % either way). m = 2 (±0.2 s) is the widest window that leaves the Jaccard overlap with SUMO's SSM device
on the simulated truth unchanged on both sites (0.82 / 0.77) while its speeds are closer to SUMO's own than
finite differences (RMS 0.04 / 0.07 vs 0.08 / 0.11 m/s on sqm_w2 / sqm_w1). m = 0 gives the backward finite
differences vₖ = (xₖ − xₖ₋₁)/dt (v₀ = v₁, or (x₀ − x_t)/dt with ``start``), for comparison. Results are per
target (booleans and first-event step) and per pair (min TTC, max DRAC, first-event steps) so that the closed
loop can compare pairs with SUMO's SSM device.
A scene with no vehicles or no steps has no events; a non-finite position at a present step (or in
``start``) is a ``ValueError`` naming it (it used to drop the pair from every SSM silently).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SSM_KINDS = ("collision_centre", "collision_bbox", "ttc_violation", "drac_exceedance")
SPEED_HALF_WINDOW = 2      # steps each side of the local line fit that gives the speeds (see above)
# closing speeds at or below this (m/s) are the line fit's round-off, not closing: two vehicles at the same
# 27.7 m/s got a "closing" of ~1e-11 m/s and a finite TTC of 3.6e12 s instead of none
CLOSING_EPS = 1e-6


def _np(a, dtype=None) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=dtype)


def _first_step(flags: np.ndarray) -> np.ndarray:
    """First True index along the last axis, -1 where none (also for no steps at all)."""
    if flags.shape[-1] == 0:
        return np.full(flags.shape[:-1], -1, dtype=np.int64)
    any_ = flags.any(axis=-1)
    return np.where(any_, flags.argmax(axis=-1), -1)


def _first_over_others(pair_first: np.ndarray) -> np.ndarray:
    """Per target i: earliest first-event step over all j (``pair_first [N, N]`` with -1 = none)."""
    big = np.iinfo(np.int64).max
    m = np.where(pair_first >= 0, pair_first, big).min(axis=1, initial=big)     # initial: N = 0
    return np.where(m == big, -1, m)


@dataclass
class SSMEvents:
    """Per-target (``[N]``) and per-pair (``[N, N]``, row = i the follower/target, column = j) results.

    ``first_*`` are step indices into the given trajectories, -1 = no event; ``min_ttc`` is +inf and
    ``max_drac`` 0 for pairs that never are in a closing car-following configuration. Rows not asked for
    (``rows``) carry no events.
    """
    collision_centre: np.ndarray
    collision_bbox: np.ndarray
    ttc_violation: np.ndarray
    drac_exceedance: np.ndarray
    first_step: dict[str, np.ndarray]
    min_ttc: np.ndarray
    max_drac: np.ndarray
    pair_first_step: dict[str, np.ndarray]

    def within(self, steps: int) -> dict[str, np.ndarray]:
        """Per-target booleans for events in the first ``steps`` steps (horizon H = steps · dt)."""
        return {k: (f >= 0) & (f < steps) for k, f in self.first_step.items()}

    def pairs(self) -> list[dict]:
        """Pairs with at least one event or a finite TTC: dicts with i, j, min_ttc, max_drac, first steps."""
        has = np.isfinite(self.min_ttc) | np.stack([f >= 0 for f in self.pair_first_step.values()]).any(0)
        out = []
        for i, j in zip(*np.nonzero(has)):
            row = {"i": int(i), "j": int(j), "min_ttc": float(self.min_ttc[i, j]),
                   "max_drac": float(self.max_drac[i, j])}
            row.update({f"first_{k}": int(f[i, j]) for k, f in self.pair_first_step.items()})
            out.append(row)
        return out


def longitudinal_speed(x: np.ndarray, present: np.ndarray, dt: float, start: np.ndarray | None = None,
                       half_window: int = SPEED_HALF_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Speeds ``[N, T]`` and where they are valid: slope of the least-squares line through the present
    positions within ±``half_window`` steps (valid where the step is present and the window holds two or more
    points); ``half_window = 0``: backward finite differences. ``start`` [N] is a present point at step −1."""
    if half_window == 0:
        return _backward_differences(x, present, dt, start)
    if start is not None:
        x = np.concatenate([np.asarray(start, np.float64).reshape(-1, 1), x], axis=1)
        present = np.concatenate([np.ones((len(x), 1), bool), present], axis=1)
    w = present.astype(np.float64)
    k = np.arange(x.shape[1], dtype=np.float64) - 0.5 * (x.shape[1] - 1)   # centred: better conditioned sums
    wx = np.where(present, x, 0.0)
    s_w, s_k, s_kk, s_x, s_kx = (_window_sums(a, half_window) for a in (w, w * k, w * k * k, wx, wx * k))
    den = s_w * s_kk - s_k * s_k                     # > 0 iff the window holds two or more present steps
    ok = present & (den > 1e-9)
    v = np.where(ok, (s_w * s_kx - s_k * s_x) / np.where(ok, den, 1.0), 0.0) / dt
    return (v[:, 1:], ok[:, 1:]) if start is not None else (v, ok)


def _window_sums(a: np.ndarray, m: int) -> np.ndarray:
    """Sums of ``a`` over steps k − m … k + m (clipped to the trajectory) for every step k."""
    c = np.concatenate([np.zeros((a.shape[0], 1)), np.cumsum(a, axis=1)], axis=1)
    k = np.arange(a.shape[1])
    return c[:, np.minimum(k + m + 1, a.shape[1])] - c[:, np.maximum(k - m, 0)]


def _backward_differences(x: np.ndarray, present: np.ndarray, dt: float, start: np.ndarray | None):
    v = np.zeros_like(x)
    ok = np.zeros_like(present)
    v[:, 1:] = (x[:, 1:] - x[:, :-1]) / dt
    ok[:, 1:] = present[:, 1:] & present[:, :-1]
    if start is not None:
        v[:, 0] = (x[:, 0] - start) / dt
        ok[:, 0] = present[:, 0]
    elif x.shape[1] > 1:
        v[:, 0] = v[:, 1]
        ok[:, 0] = ok[:, 1]
    return v, ok


def candidate_pairs(y: np.ndarray, present: np.ndarray, half_w: np.ndarray, margin: float,
                    rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ordered pairs (i, j), i ≠ j, i in ``rows``, whose lateral ranges come within reach of each other.

    Every SSM here needs |Δy| < (Wᵢ+Wⱼ)/2 or < the collision distance at some step, impossible when the
    y-intervals (over present steps) stay farther apart; pruning them is exact and saves most of the work
    on multi-lane roads.
    """
    big = np.inf
    lo = np.where(present, y, big).min(axis=1)
    hi = np.where(present, y, -big).max(axis=1)
    reach = np.maximum(half_w, margin)
    ok = (lo[None, :] - hi[:, None] < reach) & (lo[:, None] - hi[None, :] < reach)
    ok &= rows[:, None] & present.any(1)[:, None] & present.any(1)[None, :]
    np.fill_diagonal(ok, False)
    return np.nonzero(ok)


def _require_finite(traj: np.ndarray, present: np.ndarray, start: np.ndarray | None) -> None:
    """A NaN / inf position at a present step (or in ``start``) would drop the pair from every SSM at every
    step without a word (its comparisons are all False): an error naming the first one instead."""
    bad = present & ~np.isfinite(traj).all(axis=-1)
    if bad.any():
        i, k = (int(a[0]) for a in np.nonzero(bad))
        raise ValueError(f"ssm_events: traj has a non-finite position at {int(bad.sum())} present step(s), first "
                         f"vehicle row {i} step {k}: {traj[i, k].tolist()} (mark absent steps False in present)")
    if start is not None and not np.isfinite(start).all():
        i = int(np.nonzero(~np.isfinite(start).all(axis=-1))[0][0])
        raise ValueError(f"ssm_events: start has a non-finite position at vehicle row {i}: {start[i].tolist()}")


def ssm_events(traj, length, width, present=None, dt: float = 0.1, ttc_thr: float = 1.5,
               drac_thr: float = 3.4, collision_dist: float = 2.0, start=None, rows=None,
               speed_half_window: int = SPEED_HALF_WINDOW) -> SSMEvents:
    """SSMs of one scene's trajectories ``traj [N, T, 2]`` (absolute road-frame x, y of vehicle centres).

    ``present [N, T]`` (default all True) masks steps where a vehicle is absent (left the area / unknown
    future); ``start [N, 2]`` optional positions at time t (one more point for the speeds); ``rows [N]``
    optional bool: evaluate only these vehicles as targets i (against every j) — a speed-up when only some
    vehicles are scored; ``speed_half_window`` see ``longitudinal_speed``.
    """
    traj = _np(traj, np.float64)
    if traj.ndim != 3 or traj.shape[-1] != 2:
        raise ValueError(f"ssm_events: traj must be [N, T, 2], got {traj.shape}")
    n, t, _ = traj.shape
    length = _np(length, np.float64).reshape(n)
    width = _np(width, np.float64).reshape(n)
    present = np.ones((n, t), bool) if present is None else _np(present, bool).reshape(n, t)
    rows = np.ones(n, bool) if rows is None else _np(rows, bool).reshape(n)
    start = None if start is None else _np(start, np.float64).reshape(n, 2)
    _require_finite(traj, present, start)
    x, y = traj[..., 0], traj[..., 1]
    vx, vok = longitudinal_speed(x, present, dt, None if start is None else start[:, 0], speed_half_window)

    half_w_all = 0.5 * (width[:, None] + width[None, :])
    i, j = candidate_pairs(y, present, half_w_all, collision_dist, rows) if t else (np.zeros(0, int),) * 2
    dx = x[j] - x[i]                                    # [P, T] = x_j − x_i
    dy = y[j] - y[i]
    both = present[i] & present[j]
    half_l = 0.5 * (length[i] + length[j])[:, None]
    half_w = half_w_all[i, j][:, None]
    centre = both & (dx * dx + dy * dy < collision_dist ** 2)
    lat = np.abs(dy) < half_w
    bbox = both & lat & (np.abs(dx) < half_l)
    gap = dx - half_l
    closing = vx[i] - vx[j]
    follow = both & lat & (dx > 0) & (gap > 0) & (closing > CLOSING_EPS) & vok[i] & vok[j]
    safe_gap = np.where(follow, gap, 1.0)
    ttc = np.where(follow, safe_gap / np.where(follow, closing, 1.0), np.inf)
    drac = np.where(follow, closing * closing / (2.0 * safe_gap), 0.0)

    def dense(vals: np.ndarray, fill) -> np.ndarray:
        out = np.full((n, n), fill, dtype=vals.dtype)
        out[i, j] = vals
        return out

    flags = {"collision_centre": centre, "collision_bbox": bbox, "ttc_violation": ttc < ttc_thr,
             "drac_exceedance": drac > drac_thr}
    pair_first = {k: dense(_first_step(f), -1) for k, f in flags.items()}
    # Collision matrices are symmetric (|Δx|, |Δy|, distance), so row i covers both roles; TTC/DRAC rows
    # are i as the follower, the vehicle that would have to brake.
    first = {k: _first_over_others(pf) for k, pf in pair_first.items()}
    return SSMEvents(
        collision_centre=first["collision_centre"] >= 0, collision_bbox=first["collision_bbox"] >= 0,
        ttc_violation=first["ttc_violation"] >= 0, drac_exceedance=first["drac_exceedance"] >= 0,
        first_step=first, min_ttc=dense(ttc.min(axis=1) if t else np.zeros(0), np.inf),
        max_drac=dense(drac.max(axis=1) if t else np.zeros(0), 0.0), pair_first_step=pair_first)
