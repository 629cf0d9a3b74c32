"""Scoring predictions against the futures the simulation then produces, incrementally.

Each prediction tick becomes a ``PendingTick``; every following frame fills one step of its true future
(absolute x, y of the tick's vehicles). A tick is complete after 50 steps (5 s), or earlier when all its
vehicles are gone; only the ≤ 50 pending ticks are held, never a run's predictions.

A vehicle that disappears from the stream ends its future at that step: ``teleported`` when SUMO reported a
teleport start for it, else ``departed`` (arrived at its destination or left the study area). A sample
counts for horizon H only if its future covers all H steps; vehicles that end earlier are masked and counted
per horizon (``masked_departed`` / ``masked_teleported``); at the end of a run, futures still open are
counted as ``unresolved_at_end``. Displacement metrics are ``lagat.metrics.MetricAccumulator`` — the same
definitions as offline evaluation (ADE/FDE per horizon from that horizon's head, RMSE at 1..5 s from the
5 s head, CS-LSTM style), on the same (tick, vehicle) samples for every predictor.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import torch

from lagat.metrics import MetricAccumulator
from lagat.schema import HORIZON_NAMES, HORIZON_STEPS

from sim_bridge.online import TickPrediction

T_FUT = max(HORIZON_STEPS)
ALIVE, DEPARTED, TELEPORTED = 0, 1, 2


@dataclass
class PendingTick:
    """A tick waiting for its future: ids and kinematics at t, predictions, and the future filled so far."""
    pred: TickPrediction
    t: float
    ids: np.ndarray                 # [N] vehicle ids (node order)
    scene: np.ndarray               # [N] scene index (recording) of each node
    last_pos: np.ndarray            # [N, 2]
    lane: np.ndarray                # [N] lane at t
    future: np.ndarray = field(init=False)     # [N, 50, 2] absolute
    present: np.ndarray = field(init=False)    # [N, 50]
    end_reason: np.ndarray = field(init=False)  # [N] ALIVE / DEPARTED / TELEPORTED
    steps: int = 0

    def __post_init__(self) -> None:
        n = len(self.ids)
        self.future = np.zeros((n, T_FUT, 2))
        self.present = np.zeros((n, T_FUT), dtype=bool)
        self.end_reason = np.zeros(n, dtype=np.int8)

    @property
    def complete(self) -> bool:
        return self.steps >= T_FUT or not (self.end_reason == ALIVE).any()

    def displacement_batch(self) -> SimpleNamespace:
        """What ``MetricAccumulator.update`` reads: targets, displacement futures and their mask."""
        fut = np.where(self.present[..., None], self.future - self.last_pos[:, None], 0.0)
        return SimpleNamespace(target_mask=torch.ones(len(self.ids), dtype=torch.bool),
                               fut=torch.from_numpy(fut.astype(np.float32)),
                               fut_mask=torch.from_numpy(self.present.copy()))


def dense_rows(ids: np.ndarray) -> np.ndarray:
    """Map vehicle id → row of this frame (-1 absent) as a dense array (ids are small positive ints)."""
    top = int(ids.max()) if len(ids) else 0
    rows = np.full(top + 2, -1, dtype=np.int64)
    rows[ids] = np.arange(len(ids))
    return rows


def lookup(rows: np.ndarray, ids: np.ndarray) -> np.ndarray:
    inside = ids < len(rows)
    return np.where(inside, rows[np.where(inside, ids, 0)], -1)


class FutureScorer:
    """Holds pending ticks, fills their futures frame by frame, scores completed ones per predictor."""

    def __init__(self, names: list[str], probabilistic: dict[str, bool]) -> None:
        self.names = list(names)
        self.acc = {n: MetricAccumulator(probabilistic=probabilistic.get(n, False)) for n in self.names}
        self.pending: deque[PendingTick] = deque()
        zero = {HORIZON_NAMES[t]: 0 for t in HORIZON_STEPS}
        self.masked = {"departed": dict(zero), "teleported": dict(zero), "unresolved_at_end": dict(zero)}
        self.ticks_scored = 0
        self.samples = 0

    def add(self, pred: TickPrediction, t: float) -> None:
        """Register a tick whose every predictor succeeded (failed ticks are never added)."""
        b = pred.batch
        n = pred.n
        ptr = getattr(b, "ptr", None)
        scene = (np.zeros(n, dtype=np.int64) if ptr is None
                 else np.repeat(np.arange(len(ptr) - 1), np.diff(ptr.numpy())))
        lane = pred.lane if pred.lane is not None else np.zeros(n, dtype=np.int64)
        self.pending.append(PendingTick(pred=pred, t=t, ids=b.vehicle_id.numpy().copy(), scene=scene,
                                        last_pos=b.last_pos.numpy().astype(np.float64), lane=lane))

    def observe(self, frame: dict[str, np.ndarray], teleported: set[int] | frozenset = frozenset()) -> list[PendingTick]:
        """Fill one future step of every pending tick from ``frame``; return the ticks completed now."""
        if not self.pending:
            return []
        ids = np.asarray(frame["vehicle_id"], dtype=np.int64)
        xy = np.stack([np.asarray(frame["x"], float), np.asarray(frame["y"], float)], axis=1)
        rows = dense_rows(ids)
        tele = np.array(sorted(teleported), dtype=np.int64)
        done: list[PendingTick] = []
        for p in self.pending:
            k = p.steps
            r = lookup(rows, p.ids)
            alive = p.end_reason == ALIVE
            here = alive & (r >= 0)
            p.future[here, k] = xy[r[here]]
            p.present[here, k] = True
            gone = alive & (r < 0)
            if gone.any():
                p.end_reason[gone] = np.where(np.isin(p.ids[gone], tele), TELEPORTED, DEPARTED)
            p.steps += 1
        while self.pending and self.pending[0].complete:
            done.append(self.pending.popleft())
        # ticks later in the queue can complete early (all vehicles gone) only if earlier ones did too
        return done

    def score(self, p: PendingTick, at_end: bool = False) -> None:
        """Add one completed (or, at the end of the run, incomplete) tick to every predictor's metrics."""
        batch = p.displacement_batch()
        for name in self.names:
            self.acc[name].update(p.pred.raw[name], batch)
        self.ticks_scored += 1
        self.samples += len(p.ids)
        for t in HORIZON_STEPS:
            h = HORIZON_NAMES[t]
            short = ~p.present[:, :t].all(axis=1)
            self.masked["departed"][h] += int((short & (p.end_reason == DEPARTED)).sum())
            self.masked["teleported"][h] += int((short & (p.end_reason == TELEPORTED)).sum())
            if at_end:
                self.masked["unresolved_at_end"][h] += int((short & (p.end_reason == ALIVE)).sum())

    def flush(self) -> list[PendingTick]:
        """End of the run: the still-pending ticks, in order (score them with ``at_end=True``)."""
        out = list(self.pending)
        self.pending.clear()
        return out

    def result(self) -> dict:
        """The ``prediction`` section: ``{predictor: {"1s"|"3s"|"5s": {...}, "rmse_by_second": {...}}}``."""
        out: dict = {}
        for name in self.names:
            r = self.acc[name].result()
            sec: dict = {}
            for t in HORIZON_STEPS:
                h = HORIZON_NAMES[t]
                row = dict(r[h])
                row["rmse"] = r["rmse"].get(h)
                row["masked_departed"] = self.masked["departed"][h]
                row["masked_teleported"] = self.masked["teleported"][h]
                row["unresolved_at_end"] = self.masked["unresolved_at_end"][h]
                sec[h] = row
            sec["rmse_by_second"] = r["rmse"]
            sec["rmse_n_by_second"] = r["rmse_n"]
            out[name] = sec
        return out
