"""Scoring predictions against the futures the simulation then produces, incrementally.

Each prediction tick becomes a ``PendingTick``; every following frame is written once into a ring of the
last 5 s of frames (``FrameRing``), and a tick's true future (absolute x, y of its vehicles) is gathered from
it when the tick is 50 steps (5 s) old. Only the ≤ 50 pending ticks are held, never a run's predictions.

A vehicle that disappears from the stream ends its future at that step: ``teleported`` when SUMO reported a
teleport start for it, else ``departed`` (arrived at its destination or left the study area). A teleport
start also ends the future of a vehicle still in the frame (SUMO may put it back on a later edge within the
same step): its position there is after the jump, not where it drove to. A sample
counts for horizon H only if its future covers all H steps; vehicles that end earlier are masked and counted
per horizon (``masked_departed`` / ``masked_teleported``); at the end of a run, futures still open are
counted as ``unresolved_at_end``. Displacement metrics are ``lagat.metrics.MetricAccumulator`` — the same
definitions as offline evaluation (ADE/FDE per horizon from that horizon's head, RMSE at 1..5 s from the
5 s head, CS-LSTM style), on the same (tick, vehicle) samples for every predictor, with the mean
``lagat.metrics.step_jitter`` of each predictor's means and of the simulated futures on those samples (the
step-to-step noise that turns into false TTC / DRAC alarms, beside the truth's).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pandas as pd
import torch

from lagat.metrics import MetricAccumulator, horizon_samples, paired_horizons, step_jitter
from lagat.schema import HORIZON_NAMES, HORIZON_STEPS

from sim_bridge.online import TickPrediction
from sim_bridge.run_folder import VEHICLE_COLUMNS

T_FUT = max(HORIZON_STEPS)
TRUTH = "\0truth"          # key of the simulated futures' jitter sums (no predictor can be named so)
ALIVE, DEPARTED, TELEPORTED = 0, 1, 2


@dataclass
class PendingTick:
    """A tick waiting for its future: ids and kinematics at t, predictions; the future once resolved."""
    pred: TickPrediction
    t: float
    ids: np.ndarray                 # [N] vehicle ids (node order)
    scene: np.ndarray               # [N] scene index (recording) of each node
    last_pos: np.ndarray            # [N, 2]
    lane: np.ndarray                # [N] lane at t
    first: int = 0                  # global index (in FrameRing) of the first future frame
    future: np.ndarray | None = None       # [N, 50, 2] absolute (after resolve)
    present: np.ndarray | None = None      # [N, 50]
    end_reason: np.ndarray | None = None   # [N] ALIVE / DEPARTED / TELEPORTED
    steps: int = 0                  # future frames resolved (50, or fewer at the end of a run)

    def displacement_batch(self) -> SimpleNamespace:
        """What ``MetricAccumulator.update`` reads: targets, displacement futures and their mask."""
        fut = np.where(self.present[..., None], self.future - self.last_pos[:, None], 0.0)
        return SimpleNamespace(target_mask=torch.ones(len(self.ids), dtype=torch.bool),
                               fut=torch.from_numpy(fut.astype(np.float32)),
                               fut_mask=torch.from_numpy(self.present.copy()))


class FrameRing:
    """The last ``depth`` frames' positions, presence and teleport starts, dense by vehicle id.

    Writing a frame is one fancy-indexed assignment; a tick's 5 s future is gathered once, when complete,
    reading only its vehicles' cells (its cost does not grow with the run's length).
    Memory is ``depth × (largest id) × 18`` bytes — ids are the run's insertion counter, so about 0.9 kB per
    vehicle inserted (≈ 90 MB for 100,000 vehicles).
    """

    def __init__(self, depth: int = T_FUT + 1, capacity: int = 1024) -> None:
        self.depth = depth
        self.xy = np.zeros((depth, capacity, 2))
        self.present = np.zeros((depth, capacity), dtype=bool)
        self.teleported = np.zeros((depth, capacity), dtype=bool)
        self.count = 0

    def _fit(self, top: int) -> None:
        cap = self.xy.shape[1]
        if top < cap:
            return
        new = max(2 * cap, top + 1)
        grow = lambda a: np.concatenate([a, np.zeros((self.depth, new - cap, *a.shape[2:]), a.dtype)], axis=1)  # noqa: E731
        self.xy, self.present, self.teleported = grow(self.xy), grow(self.present), grow(self.teleported)

    def write(self, frame: dict[str, np.ndarray], teleported: set[int] | frozenset = frozenset()) -> None:
        ids = np.asarray(frame["vehicle_id"], dtype=np.int64)
        tele = np.fromiter(teleported, dtype=np.int64, count=len(teleported))
        self._fit(max(int(ids.max()) if len(ids) else 0, int(tele.max()) if len(tele) else 0))
        slot = self.count % self.depth
        self.present[slot] = False
        self.teleported[slot] = False
        self.xy[slot, ids, 0] = frame["x"]
        self.xy[slot, ids, 1] = frame["y"]
        self.present[slot, ids] = True
        self.teleported[slot, tele] = True
        self.count += 1

    def gather(self, ids: np.ndarray, first: int, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xy [N, steps, 2], present [N, steps], teleported [N, steps]) of frames first .. first+steps-1."""
        if first + steps > self.count or first < self.count - self.depth:
            raise ValueError(f"frames {first}..{first + steps - 1} are not in the ring (count {self.count})")
        # the ids' columns first (depth × N cells), then the frames: ``xy[slots][:, ids]`` copied every id's
        # column (steps × largest id, growing with every vehicle a run inserts: 8 ms a tick at 16,384 ids,
        # 120 ms at 131,072, i.e. a loop slowing down over hours of simulated time)
        slots = np.arange(first, first + steps) % self.depth
        ids = np.minimum(ids, self.xy.shape[1] - 1)
        return (self.xy[:, ids][slots].transpose(1, 0, 2), self.present[:, ids][slots].T,
                self.teleported[:, ids][slots].T)


class FutureScorer:
    """Holds pending ticks, resolves their futures from a 5 s frame ring, scores completed ones per predictor.

    Completed ticks are scored in blocks (``block`` ticks concatenated into one ``MetricAccumulator.update``
    per predictor): the metrics are sums over samples, so this is exact and saves per-call overhead.
    """

    def __init__(self, names: list[str], probabilistic: dict[str, bool], block: int = 16) -> None:
        self.names = list(names)
        self.acc = {n: MetricAccumulator(probabilistic=probabilistic.get(n, False)) for n in self.names}
        self.pending: deque[PendingTick] = deque()
        self.ring = FrameRing()
        self.block = max(1, int(block))
        self._queue: list[PendingTick] = []
        zero = {HORIZON_NAMES[t]: 0 for t in HORIZON_STEPS}
        self.masked = {"departed": dict(zero), "teleported": dict(zero), "unresolved_at_end": dict(zero)}
        self.jitter = {n: dict.fromkeys(zero, 0.0) for n in [*self.names, TRUTH]}   # sums over samples
        self.ticks_scored = 0
        self.samples = 0

    def add(self, pred: TickPrediction, t: float, first: int | None = None) -> None:
        """Register a tick whose every predictor succeeded; ``first`` = ring index of its first future frame
        (default: the next frame, i.e. the tick was made on the frame last observed)."""
        b = pred.batch
        n = pred.n
        scene = pred.scenes()
        lane = pred.lane if pred.lane is not None else np.zeros(n, dtype=np.int64)
        self.pending.append(PendingTick(pred=pred, t=t, ids=b.vehicle_id.numpy().copy(), scene=scene,
                                        last_pos=b.last_pos.numpy().astype(np.float64), lane=lane,
                                        first=self.ring.count if first is None else first))

    def observe(self, frame: dict[str, np.ndarray], teleported: set[int] | frozenset = frozenset()) -> list[PendingTick]:
        """Store ``frame`` as the next future step; return the ticks whose 5 s future is now complete."""
        self.ring.write(frame, teleported)
        done = []
        while self.pending and self.ring.count - self.pending[0].first >= T_FUT:
            done.append(self._resolve(self.pending.popleft(), T_FUT))
        return done

    def _resolve(self, p: PendingTick, steps: int) -> PendingTick:
        xy, here, tele = self.ring.gather(p.ids, p.first, steps)
        alive = np.cumprod(here & ~tele, axis=1).astype(bool)    # the first absence or teleport ends a future
        n = len(p.ids)
        p.future = np.zeros((n, T_FUT, 2))
        p.present = np.zeros((n, T_FUT), dtype=bool)
        p.future[:, :steps] = np.where(alive[..., None], xy, 0.0)
        p.present[:, :steps] = alive
        p.end_reason = np.full(n, ALIVE, dtype=np.int8)
        ended = ~alive[:, -1] if steps else np.zeros(n, dtype=bool)
        if ended.any():
            k = alive.sum(axis=1)                            # index of the first frame that ended it
            rows = np.flatnonzero(ended)
            p.end_reason[rows] = np.where(tele[rows, k[rows]], TELEPORTED, DEPARTED)
        p.steps = steps
        return p

    def score(self, p: PendingTick, at_end: bool = False) -> None:
        """Count one resolved tick's masks and queue it for the block-wise metric update."""
        self.ticks_scored += 1
        self.samples += len(p.ids)
        for t in HORIZON_STEPS:
            h = HORIZON_NAMES[t]
            short = ~p.present[:, :t].all(axis=1)
            self.masked["departed"][h] += int((short & (p.end_reason == DEPARTED)).sum())
            self.masked["teleported"][h] += int((short & (p.end_reason == TELEPORTED)).sum())
            if at_end:
                self.masked["unresolved_at_end"][h] += int((short & (p.end_reason == ALIVE)).sum())
        self._queue.append(p)
        if len(self._queue) >= self.block:
            self._drain()

    def _drain(self) -> None:
        if not self._queue:
            return
        parts = [p.displacement_batch() for p in self._queue]
        batch = SimpleNamespace(**{k: torch.cat([getattr(b, k) for b in parts]) for k in ("target_mask", "fut", "fut_mask")})
        vehicles = np.concatenate([p.ids for p in self._queue])     # ids are unique within a run
        keep = {t: horizon_samples(batch, t).numpy() for t in HORIZON_STEPS}
        for name in self.names:
            preds = {t: torch.cat([p.pred.raw[name][t] for p in self._queue]) for t in HORIZON_STEPS}
            self.acc[name].update(preds, batch, vehicles)
            self._add_jitter(name, preds, keep)
        self._add_jitter(TRUTH, {t: batch.fut[:, :t] for t in HORIZON_STEPS}, keep)
        self._queue = []

    def _add_jitter(self, name: str, disp: dict[int, torch.Tensor], keep: dict[int, np.ndarray]) -> None:
        """Sum of ``step_jitter`` over the horizon samples ``keep`` (displacements from the position at t;
        computed for every row and summed over the kept ones: cheaper than gathering them first)."""
        for t in HORIZON_STEPS:
            if keep[t].any():
                per_row = step_jitter(None, disp[t][..., 0:2].numpy())
                self.jitter[name][HORIZON_NAMES[t]] += float(per_row[keep[t]].sum())

    def flush(self) -> list[PendingTick]:
        """End of the run: the still-pending ticks resolved with the future frames there are (score them with
        ``at_end=True``)."""
        out = [self._resolve(p, self.ring.count - p.first) for p in self.pending]
        self.pending.clear()
        return out

    def paired(self) -> dict:
        """The first predictor against each other one: paired differences with vehicle-bootstrap intervals."""
        self._drain()
        return paired_horizons(self.acc, self.names[0]) if len(self.names) > 1 else {}

    def vehicle_table(self) -> pd.DataFrame:
        """Per predictor, horizon, metric (ade / fde) and vehicle (cluster key): scored samples and error sum —
        what ``paired`` resamples, written as ``prediction_vehicles.parquet`` so runs can be pooled
        (``sim_bridge.pool``)."""
        self._drain()
        parts = []
        for name in self.names:
            for h, metrics in self.acc[name].clusters.items():
                for m, totals in metrics.items():
                    keys, sums, counts = totals.table()
                    parts.append(pd.DataFrame({"predictor": name, "horizon": h, "metric": m, "vehicle": keys,
                                               "n": counts.astype(np.int64), "sum": sums}))
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=list(VEHICLE_COLUMNS))

    def result(self) -> dict:
        """The ``prediction`` section: ``{predictor: {"1s"|"3s"|"5s": {...}, "rmse_by_second": {...}}}``."""
        self._drain()
        out: dict = {}
        for name in self.names:
            r = self.acc[name].result()
            sec: dict = {}
            for t in HORIZON_STEPS:
                h = HORIZON_NAMES[t]
                row = dict(r[h])
                row["rmse"] = r["rmse"].get(h)
                n = row["n"]
                row["jitter_m"] = self.jitter[name][h] / n if n else float("nan")
                row["truth_jitter_m"] = self.jitter[TRUTH][h] / n if n else float("nan")
                row["masked_departed"] = self.masked["departed"][h]
                row["masked_teleported"] = self.masked["teleported"][h]
                row["unresolved_at_end"] = self.masked["unresolved_at_end"][h]
                sec[h] = row
            sec["rmse_by_second"] = r["rmse"]
            sec["rmse_n_by_second"] = r["rmse_n"]
            out[name] = sec
        return out
