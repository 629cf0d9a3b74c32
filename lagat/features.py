"""Node features (paper eq. 2/7): per frame [x, y, v, a, lane/lane_count, δ], δ from past frames only."""
from __future__ import annotations

import numpy as np

N_NODE_FEATURES = 6


def node_features(x: np.ndarray, y: np.ndarray, v: np.ndarray, a: np.ndarray, lane: np.ndarray,
                  lane_count: np.ndarray) -> np.ndarray:
    """Stack ``[N, T]`` arrays into ``[N, T, 6]`` float32 features in raw SI units (the model normalises).

    δ_k = 1 when the lane at frame k differs from frame k-1 inside the window; δ_0 = 0, so the flag never
    looks at a frame after k (no leakage from the future).
    """
    lane = np.asarray(lane, dtype=np.float64)
    lane_count = np.asarray(lane_count, dtype=np.float64)
    if lane.ndim != 2:
        raise ValueError(f"node_features expects [N, T] arrays, got lane of shape {lane.shape}")
    if np.any(lane_count <= 0):
        raise ValueError("lane_count must be positive")
    delta = np.zeros_like(lane)
    delta[:, 1:] = lane[:, 1:] != lane[:, :-1]
    return np.stack([np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64),
                     np.asarray(v, dtype=np.float64), np.asarray(a, dtype=np.float64),
                     lane / lane_count, delta], axis=-1).astype(np.float32)
