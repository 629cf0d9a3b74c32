"""Scene-graph edges and edge features (DESIGN §4, paper §3.2), vectorised over all pairs.

Directed edge j -> i (PyG: ``edge_index[0]`` = source j, ``edge_index[1]`` = target i) when
(a) ‖p_i − p_j‖ ≤ R_max, (b) j is i's recorded leader or follower, or (c) j is in an adjacent lane within
±10 m longitudinally. Features ``[Δx, Δy, Δv, TTC, r]`` with Δ = j − i. TTC uses the corrected sign:
Δx / (v_i − v_j) when j is ahead and i is closing on it, else 999, clipped to [0, 999] (the paper's eq. 11
divides by v_j − v_i, which measures an opening gap). r: 0 same lane, 1 left (j's lane number is smaller),
2 right, 3 merging = exactly one of i, j on a merge lane and |Δx| ≤ 10 m (takes precedence).
"""
from __future__ import annotations

import numpy as np

ADJACENT_DX_M = 10.0
MERGE_DX_M = 10.0
TTC_MAX_S = 999.0
R_SAME, R_LEFT, R_RIGHT, R_MERGING = 0, 1, 2, 3
N_EDGE_FEATURES = 5


def build_edges(pos: np.ndarray, v: np.ndarray, lane: np.ndarray, is_merge: np.ndarray,
                leader_idx: np.ndarray, follower_idx: np.ndarray,
                r_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Edges of one frame: ``edge_index [2, E] int64`` (rows j, i) and ``edge_attr [E, 5] float32``."""
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    n = len(pos)
    v = np.asarray(v, dtype=np.float64)
    lane = np.asarray(lane, dtype=np.int64)
    is_merge = np.asarray(is_merge, dtype=bool)
    if n == 0:
        return np.zeros((2, 0), np.int64), np.zeros((0, N_EDGE_FEATURES), np.float32)
    # pairwise [i, j] arrays: row = target i, column = source j
    dx = pos[None, :, 0] - pos[:, None, 0]
    dy = pos[None, :, 1] - pos[:, None, 1]
    dlane = lane[None, :] - lane[:, None]
    adj = dx * dx + dy * dy <= float(r_max) ** 2
    adj |= (np.abs(dlane) == 1) & (np.abs(dx) <= ADJACENT_DX_M)
    rows = np.arange(n)
    for nb in (np.asarray(leader_idx, dtype=np.int64), np.asarray(follower_idx, dtype=np.int64)):
        ok = nb >= 0
        adj[rows[ok], nb[ok]] = True
    adj[rows, rows] = False
    i, j = np.nonzero(adj)
    ddx, ddy = dx[i, j], dy[i, j]
    closing = v[i] - v[j]
    ahead_closing = (ddx > 0) & (closing > 0)
    ttc = np.where(ahead_closing, ddx / np.where(ahead_closing, closing, 1.0), TTC_MAX_S)
    ttc = np.clip(ttc, 0.0, TTC_MAX_S)
    dl = dlane[i, j]
    r = np.where(dl == 0, R_SAME, np.where(dl < 0, R_LEFT, R_RIGHT))
    merging = (is_merge[i] != is_merge[j]) & (np.abs(ddx) <= MERGE_DX_M)
    r = np.where(merging, R_MERGING, r)
    edge_attr = np.stack([ddx, ddy, v[j] - v[i], ttc, r], axis=1).astype(np.float32)
    return np.stack([j, i]).astype(np.int64), edge_attr
