"""Paired cluster-bootstrap intervals: how much one predictor beats another on the same samples.

Why clusters: a vehicle appears in every scene (one per second offline, every tick in the closed loop) of its
passage, so its samples are strongly correlated, and an i.i.d. bootstrap over samples would give intervals
several times too narrow. Resampling whole vehicles keeps that dependence (vehicles interacting at the same
time are not resampled jointly, so the intervals may still be a little narrow). Why paired: every predictor
is scored on the same samples, so each resample takes the same vehicles for all of them and the interval is
the difference's own, much tighter than two separate intervals would suggest.

Only per-vehicle error sums and sample counts are kept (``ClusterTotals``): memory grows with vehicles, not
with samples, so an hour-long closed-loop run costs the same as a short one per vehicle.
"""
from __future__ import annotations

import numpy as np

N_BOOT = 2000
LEVEL = 0.95
_CHUNK = 250        # resamples per multinomial draw (bounds memory at 250 × clusters weights)


GROUP_BITS = 32     # a cluster key is group << 32 | vehicle id (ids 0 … 2³² − 1)


def cluster_keys(group: np.ndarray | int, vehicle_id: np.ndarray) -> np.ndarray:
    """One int64 key per sample for (group, vehicle id): ids repeat across recordings (offline) or runs
    (``sim_bridge.pool``), so the group — recording or run — is part of the key."""
    return np.asarray(group, dtype=np.int64) * (1 << GROUP_BITS) + np.asarray(vehicle_id, dtype=np.int64)


def key_groups(keys: np.ndarray) -> np.ndarray:
    """The group of each ``cluster_keys`` key (the strata of a stratified bootstrap)."""
    return np.asarray(keys, dtype=np.int64) >> GROUP_BITS


class ClusterTotals:
    """Running error sum and sample count per cluster key."""

    def __init__(self) -> None:
        self._index: dict[int, int] = {}
        self._sum = np.zeros(256)
        self._n = np.zeros(256)

    def add(self, clusters: np.ndarray, errors: np.ndarray) -> None:
        if len(clusters) != len(errors):
            raise ValueError(f"{len(errors)} errors for {len(clusters)} cluster keys")
        keys, inv = np.unique(np.asarray(clusters, dtype=np.int64), return_inverse=True)
        idx = np.fromiter((self._index.setdefault(int(k), len(self._index)) for k in keys), np.int64, len(keys))
        if len(self._index) > len(self._sum):
            grow = 2 * len(self._index) - len(self._sum)
            self._sum, self._n = np.r_[self._sum, np.zeros(grow)], np.r_[self._n, np.zeros(grow)]
        self._sum[idx] += np.bincount(inv, weights=np.asarray(errors, dtype=float), minlength=len(keys))
        self._n[idx] += np.bincount(inv, minlength=len(keys))

    @classmethod
    def from_table(cls, keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> "ClusterTotals":
        """The totals ``table()`` gave (e.g. written to a file and read back, or several runs' concatenated
        with keys kept apart): rebuilt, not re-added sample by sample."""
        keys = np.asarray(keys, dtype=np.int64)
        if len(np.unique(keys)) != len(keys):
            raise ValueError("cluster keys repeat")
        out = cls()
        out._index = {int(k): i for i, k in enumerate(keys)}
        out._sum, out._n = np.asarray(sums, dtype=float).copy(), np.asarray(counts, dtype=float).copy()
        return out

    def table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keys, sums, counts), sorted by key."""
        k = len(self._index)
        keys = np.fromiter(self._index, np.int64, k)
        order = np.argsort(keys)
        return keys[order], self._sum[:k][order], self._n[:k][order]


def resampled_means(sums: np.ndarray, counts: np.ndarray, n_boot: int = N_BOOT, seed: int = 0,
                    ends: np.ndarray | None = None, strata: np.ndarray | None = None) -> np.ndarray:
    """``[n_boot, P]`` ratios of sums over resamples of whole clusters: ``sums`` ``[C, P]`` over ``counts``
    ``[C]`` (mean errors: the same samples for every column) or ``[C, P]`` (a denominator per column, e.g.
    F1 = 2·TP / (2·TP + FP + FN)); not finite where a resample's denominator is 0.

    ``ends`` ``[C, 2]``: the rows are pairs of vehicles (any int keys), and the vehicles are resampled, not the
    pairs: a pair counts as often as the product of its two vehicles' draws (the vertex bootstrap of dyadic
    data), so the pairs that share a vehicle — a follower in conflict with two leaders in turn — move together
    and the interval keeps their dependence. It errs wide: a pair's own weight has variance 3 (both draws
    vary), so where pairs share no vehicle the interval is about √3 as wide as resampling pairs would give;
    resampling pairs errs narrow wherever they do share one.

    ``strata`` ``[C]``: a label per row (e.g. the run it came from, ``key_groups``); the clusters of each
    stratum are resampled apart, so every resample keeps each stratum's cluster count — independent runs of
    fixed size pooled, where resampling them together would let a run's share vary. With ``ends``, both
    vehicles of a row must lie in its stratum. One stratum draws exactly what no strata draws."""
    rng = np.random.default_rng(seed)
    rows = np.zeros(len(counts), np.int64) if strata is None else np.asarray(strata, dtype=np.int64)
    if len(rows) != len(counts):
        raise ValueError(f"{len(rows)} strata for {len(counts)} rows")
    if ends is not None:
        ends = np.asarray(ends, dtype=np.int64).reshape(-1, 2)
        if len(ends) != len(counts):
            raise ValueError(f"{len(ends)} vehicle pairs for {len(counts)} rows")
        keys, inv = np.unique(ends, return_inverse=True)
        a, b = inv.reshape(-1, 2).T
        unit_stratum = np.zeros(len(keys), np.int64)
        unit_stratum[a], unit_stratum[b] = rows, rows
        if not (np.array_equal(unit_stratum[a], rows) and np.array_equal(unit_stratum[b], rows)):
            raise ValueError("a vehicle lies in more than one stratum")
    else:
        unit_stratum = rows
    groups = [np.flatnonzero(unit_stratum == s) for s in np.unique(unit_stratum)]
    c = len(unit_stratum)
    out = []
    for k in range(0, n_boot, _CHUNK):
        size = min(_CHUNK, n_boot - k)
        w = np.zeros((size, c))
        for g in groups:
            w[:, g] = rng.multinomial(len(g), np.full(len(g), 1.0 / len(g)), size=size)
        if ends is not None:
            w = w[:, a] * w[:, b]
        den = w @ counts
        with np.errstate(invalid="ignore", divide="ignore"):
            out.append((w @ sums) / (den if den.ndim == 2 else den[:, None]))
    return np.concatenate(out)


def percentile_interval(values: np.ndarray, level: float = LEVEL) -> list[float] | None:
    """Central ``level`` percentile interval of the finite resampled values; None when there are none."""
    v = values[np.isfinite(values)]
    return [float(x) for x in np.percentile(v, [50 * (1 - level), 50 * (1 + level)])] if len(v) else None


def paired_bootstrap(totals: dict[str, ClusterTotals], reference: str, n_boot: int = N_BOOT, seed: int = 0,
                     level: float = LEVEL, stratified: bool = False) -> dict:
    """Reference vs every other predictor on the same samples: mean difference (reference − other) and ratio
    (reference / other) with percentile intervals, and ``p_lower``, the share of resamples in which the
    reference has the lower mean error (``share_ahead``). ``stratified``: the vehicles of each key group (``key_groups``: a run
    when pooling runs) are resampled apart (``resampled_means``)."""
    names = list(totals)
    if reference not in totals:
        raise ValueError(f"reference predictor {reference!r} not among {names}")
    keys, _, counts = totals[reference].table()
    cols = []
    for name in names:
        k, s, n = totals[name].table()
        if not (np.array_equal(k, keys) and np.array_equal(n, counts)):
            raise ValueError(f"{name!r} was not scored on the same samples as {reference!r}")
        cols.append(s)
    out = {"reference": reference, "n": int(counts.sum()), "clusters": int(len(keys)), "resamples": n_boot,
           "level": level, "versus": {}}
    strata = key_groups(keys) if stratified else None
    if stratified:
        out["strata"] = int(len(np.unique(strata)))
    if not len(keys):
        return out
    sums = np.stack(cols, axis=1)
    full = sums.sum(axis=0) / counts.sum()
    boot = resampled_means(sums, counts, n_boot, seed, strata=strata)
    r = names.index(reference)
    for j, name in enumerate(names):
        if j == r:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):     # an error of 0 (a stopped vehicle's CV): no ratio
            diff, ratio = boot[:, r] - boot[:, j], boot[:, r] / boot[:, j]
            out["versus"][name] = {
                "diff": float(full[r] - full[j]), "diff_ci": percentile_interval(diff, level),
                "ratio": float(full[r] / full[j]), "ratio_ci": percentile_interval(ratio, level),
                "p_lower": share_ahead(-diff),
            }
    return out


def share_ahead(diff: np.ndarray) -> float | None:
    """The share of resamples whose difference is positive, ties counted half: a resample in which two
    predictors do equally well favours neither (leads quantised by the tick spacing often tie exactly)."""
    diff = np.asarray(diff, dtype=float)
    return float((diff > 0).mean() + 0.5 * (diff == 0).mean()) if len(diff) else None


def strata_phrase(section: dict) -> str:
    """``, drawn within each of the K runs`` for a table's caption when its resamples were stratified."""
    k = section.get("strata", 1)
    return f", drawn within each of the {k} runs" if k > 1 else ""


def format_interval(value: float, interval: list[float]) -> str:
    """``+0.059 [+0.033, +0.085]``: a signed difference with its interval (``—`` where there is none)."""
    if value is None or not np.isfinite(value):
        return "—"
    if interval is None:
        return f"{value:+.3f}"
    return f"{value:+.3f} [{interval[0]:+.3f}, {interval[1]:+.3f}]"


def format_ratio(value: float, interval: list[float] | None) -> str:
    """``0.912 [0.870, 0.955]``; ``—`` where the other predictor's mean error is 0 (no finite ratio, no interval:
    the table's write failed on it, a TypeError that left an evaluation without results)."""
    if value is None or not np.isfinite(value):
        return "—"
    return f"{value:.3f}" if interval is None else f"{value:.3f} [{interval[0]:.3f}, {interval[1]:.3f}]"


def paired_markdown(paired: dict, pretty: dict[str, str] | None = None) -> list[str]:
    """Markdown lines of ``{horizon: {ade|fde: paired_bootstrap(...)}}``: differences with intervals, ratio."""
    first = next((v["ade"] for v in paired.values() if v["ade"]["versus"]), None)
    if first is None:
        return []
    label = (pretty or {}).get
    ref = label(first["reference"], first["reference"])
    lines = ["", f"Paired differences on the same samples, {ref} − other (m; negative = {ref} better), "
             f"{100 * first['level']:.0f} % cluster-bootstrap intervals ({first['resamples']} resamples of "
             f"whole vehicles{strata_phrase(first)}; P = share of resamples in which {ref} has the lower ADE):", "",
             "| Horizon | versus | vehicles | ADE difference | ADE ratio | FDE difference | P |",
             "|---|---|---|---|---|---|---|"]
    for h, pm in paired.items():
        for name, a in pm["ade"]["versus"].items():
            f = pm["fde"]["versus"][name]
            lines.append(f"| {h} | {label(name, name)} | {pm['ade']['clusters']} | "
                         f"{format_interval(a['diff'], a['diff_ci'])} | "
                         f"{format_ratio(a['ratio'], a['ratio_ci'])} | "
                         f"{format_interval(f['diff'], f['diff_ci'])} | {a['p_lower']:.3f} |")
    return lines
