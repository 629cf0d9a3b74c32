"""Synthetic multi-lane scenes in the Scene ``Data`` layout, for tests and the training benchmark.

Vehicles drive straight in their lanes with their own speed and (optionally) a constant acceleration and a
sinusoidal lateral drift, so a learned model has something nontrivial to fit while constant velocity is
exact when ``accel_std = 0`` and ``drift = 0``. Edges follow DESIGN §4 loosely (all pairs within ``r_max``,
edge features [Δx, Δy, Δv, TTC, r] with Δ = j − i); real scenes come from ``lagat.scene.build_scene``.
"""
from __future__ import annotations

import numpy as np
import torch
from torch_geometric.data import Data

from lagat.schema import DT, T_OBS

LANE_WIDTH = 3.6
T_FUT = 50


def _edges(x: np.ndarray, y: np.ndarray, v: np.ndarray, lane: np.ndarray, r_max: float):
    dx = x[None, :] - x[:, None]          # [i, j] = x_j - x_i
    dy = y[None, :] - y[:, None]
    dv = v[None, :] - v[:, None]
    near = np.hypot(dx, dy) <= r_max
    np.fill_diagonal(near, False)
    ti, tj = np.nonzero(near)
    closing = v[ti] - v[tj]
    ttc = np.where((dx[ti, tj] > 0) & (closing > 0), dx[ti, tj] / np.maximum(closing, 1e-9), 999.0)
    dl = lane[tj] - lane[ti]
    r = np.select([dl == 0, dl < 0], [0, 1], default=2).astype(np.float32)
    attr = np.stack([dx[ti, tj], dy[ti, tj], dv[ti, tj], np.clip(ttc, 0, 999), r], axis=1)
    return torch.tensor(np.stack([tj, ti]), dtype=torch.long), torch.tensor(attr, dtype=torch.float32)


def synthetic_scene(n: int = 12, lanes: int = 3, seed: int = 0, accel_std: float = 0.0, drift: float = 0.0,
                    r_max: float = 60.0, fut_valid: int = T_FUT) -> Data:
    """One scene of ``n`` vehicles; ``fut_valid`` < 50 truncates the known future (masking tests)."""
    rng = np.random.default_rng(seed)
    lane = rng.integers(1, lanes + 1, size=n)
    x0 = rng.uniform(0, 200, size=n)
    v0 = rng.uniform(18, 30, size=n)
    acc = rng.normal(0, accel_std, size=n) if accel_std else np.zeros(n)
    phase = rng.uniform(0, 2 * np.pi, size=n)
    t = (np.arange(T_OBS + T_FUT) - (T_OBS - 1)) * DT     # 0 at the last observed frame
    v = v0[:, None] + acc[:, None] * t[None]
    x = x0[:, None] + v0[:, None] * t[None] + 0.5 * acc[:, None] * t[None] ** 2
    y = (lane[:, None] - 0.5) * LANE_WIDTH + drift * np.sin(0.8 * t[None] + phase[:, None])
    a = np.broadcast_to(acc[:, None], x.shape)
    hist = np.stack([x, y, v, a, np.broadcast_to((lane / lanes)[:, None], x.shape),
                     np.zeros_like(x)], axis=-1)[:, :T_OBS]
    pos = np.stack([x, y], axis=-1)
    last = pos[:, T_OBS - 1]
    vel = (pos[:, T_OBS - 1] - pos[:, T_OBS - 2]) / DT
    accv = (pos[:, T_OBS - 1] - 2 * pos[:, T_OBS - 2] + pos[:, T_OBS - 3]) / DT ** 2
    fut = pos[:, T_OBS:] - last[:, None]
    fut_mask = np.zeros((n, T_FUT), dtype=bool)
    fut_mask[:, :fut_valid] = True
    ei, ea = _edges(last[:, 0], last[:, 1], v[:, T_OBS - 1], lane, r_max)
    f = lambda arr: torch.tensor(np.ascontiguousarray(arr), dtype=torch.float32)  # noqa: E731
    return Data(hist=f(hist), edge_index=ei, edge_attr=ea, last_pos=f(last), last_vel=f(vel),
                last_acc=f(accv), fut=f(fut), fut_mask=torch.tensor(fut_mask),
                length=f(rng.uniform(4, 5, size=n)), width=f(np.full(n, 1.8)),
                vehicle_id=torch.arange(1, n + 1, dtype=torch.long) + 1000 * seed,
                target_mask=torch.ones(n, dtype=torch.bool), num_nodes=n)


def synthetic_scenes(count: int, seed: int = 0, **kw) -> list[Data]:
    return [synthetic_scene(seed=seed * 100_003 + k, **kw) for k in range(count)]
