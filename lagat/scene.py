"""One prediction time -> one PyG scene graph. THE function both the offline samples and the online loop call.

``build_scene(window, r_max)`` turns a `SceneWindow` (numpy arrays of the N vehicles with a full 30-frame
history at frame t) into a ``torch_geometric.data.Data`` with exactly the fields of docs/ARCHITECTURE.md.
Batch scenes with ``torch_geometric.data.Batch.from_data_list`` (edge indices are offset per scene).
``scene_fields`` is the same scene as plain tensors and ``plain_batch`` batches them as PyG does, without
importing PyG (~3 s of CPU): what an online run whose predictors are all baselines predicts on.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from types import ModuleType, SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:
    from torch_geometric.data import Data

from .features import node_features
from .graph import build_edges
from .schema import DT, HORIZON_STEPS, T_OBS

HIST_FIELDS = ("x", "y", "v", "a", "lane", "lane_count")
T_FUT = max(HORIZON_STEPS)
_F = {name: k for k, name in enumerate(HIST_FIELDS)}


def require_batch(batch: object) -> None:
    """Refuse a list (or tuple) of scenes given to a predictor's ``predict``: it takes one scene or a ``Batch``,
    whose outputs are per node of that batch; a list was an AttributeError ('list' object has no attribute …)."""
    if isinstance(batch, (list, tuple)):
        raise TypeError(f"predict() takes one scene or a Batch, got a {type(batch).__name__} of {len(batch)} "
                        "scenes; batch them with torch_geometric.data.Batch.from_data_list(scenes)")


@dataclass
class SceneWindow:
    """Inputs of `build_scene`; row order = node order.

    ``hist [N, 30, 6]`` holds the canonical fields `HIST_FIELDS` oldest first (last = frame t); the
    current-frame fields are ``[N]``; ``leader_id``/``follower_id`` are vehicle ids (0 = none), mapped to rows
    inside `build_scene`. ``future [N, 50, 2]`` absolute x, y and ``future_mask [N, 50]`` are offline only.
    ``target_mask [N]`` (added to the contract) defaults to all True (online).
    """

    vehicle_id: np.ndarray
    hist: np.ndarray
    length: np.ndarray
    width: np.ndarray
    is_merge_lane: np.ndarray
    leader_id: np.ndarray
    follower_id: np.ndarray
    leader_gap: np.ndarray
    future: np.ndarray | None = None
    future_mask: np.ndarray | None = None
    target_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.vehicle_id)
        if self.hist.shape != (n, T_OBS, len(HIST_FIELDS)):
            raise ValueError(f"SceneWindow.hist must be [{n}, {T_OBS}, {len(HIST_FIELDS)}], got {self.hist.shape}")
        if (self.future is None) != (self.future_mask is None):
            raise ValueError("SceneWindow: give both future and future_mask, or neither")
        if self.future is not None and self.future.shape != (n, T_FUT, 2):
            raise ValueError(f"SceneWindow.future must be [{n}, {T_FUT}, 2], got {self.future.shape}")


def ids_to_rows(vehicle_id: np.ndarray, ref_id: np.ndarray) -> np.ndarray:
    """Row index of each ``ref_id`` in ``vehicle_id`` (-1 for 0 / not in the scene), vectorised."""
    vehicle_id = np.asarray(vehicle_id, dtype=np.int64)
    ref_id = np.asarray(ref_id, dtype=np.int64)
    if len(vehicle_id) == 0:
        return np.full(len(ref_id), -1, dtype=np.int64)
    order = np.argsort(vehicle_id, kind="stable")
    sorted_ids = vehicle_id[order]
    pos = np.clip(np.searchsorted(sorted_ids, ref_id), 0, len(sorted_ids) - 1)
    found = (sorted_ids[pos] == ref_id) & (ref_id != 0)
    return np.where(found, order[pos], -1).astype(np.int64)


def build_scene(window: SceneWindow, r_max: float) -> Data:
    """Scene graph at one prediction time: node features, edges with features, kinematics, targets."""
    return pyg_data().Data(**scene_fields(window, r_max))


@cache
def pyg_data() -> ModuleType:
    """``torch_geometric.data``, imported at the first scene that needs PyG (~3 s of CPU, which a baselines-only
    run never spends) and looked up once: scenes are built and batched at every tick, no import statement there."""
    import torch_geometric.data
    return torch_geometric.data


def scene_fields(window: SceneWindow, r_max: float) -> dict[str, Tensor | int]:
    """``build_scene``'s fields (``num_nodes`` included) as a dict: the scene without PyG's ``Data``."""
    h = np.asarray(window.hist, dtype=np.float64)
    n = h.shape[0]
    feats = node_features(*(h[:, :, _F[f]] for f in HIST_FIELDS))
    pos = h[:, :, [_F["x"], _F["y"]]]
    last_pos = pos[:, -1]
    last_vel = (pos[:, -1] - pos[:, -2]) / DT
    last_acc = (pos[:, -1] - 2 * pos[:, -2] + pos[:, -3]) / DT**2
    lane = h[:, -1, _F["lane"]].astype(np.int64)
    leader = ids_to_rows(window.vehicle_id, window.leader_id)
    follower = ids_to_rows(window.vehicle_id, window.follower_id)
    edge_index, edge_attr = build_edges(last_pos, h[:, -1, _F["v"]], lane, window.is_merge_lane, leader,
                                        follower, r_max)
    if window.future is not None:
        fmask = np.asarray(window.future_mask, dtype=bool)
        fut = np.where(fmask[..., None], np.asarray(window.future, dtype=np.float64) - last_pos[:, None], 0.0)
    else:
        fmask = np.zeros((n, T_FUT), dtype=bool)
        fut = np.zeros((n, T_FUT, 2))
    target = np.ones(n, dtype=bool) if window.target_mask is None else np.asarray(window.target_mask, bool)
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return dict(
        hist=torch.from_numpy(feats),
        edge_index=torch.from_numpy(edge_index),
        edge_attr=torch.from_numpy(edge_attr),
        last_pos=f32(last_pos), last_vel=f32(last_vel), last_acc=f32(last_acc),
        fut=f32(fut), fut_mask=torch.from_numpy(fmask),
        length=f32(window.length), width=f32(window.width),
        vehicle_id=torch.from_numpy(np.asarray(window.vehicle_id, dtype=np.int64)),
        target_mask=torch.from_numpy(target),
        num_nodes=n,
    )


def plain_batch(scenes: list[dict[str, Tensor | int]]) -> SimpleNamespace:
    """``scene_fields`` of several scenes batched as ``Batch.from_data_list`` batches their ``Data`` (node fields
    concatenated, ``edge_index`` offset, ``batch`` and ``ptr``; one scene stays unbatched, as the online loop
    keeps a single Data), in a namespace: the baselines read its fields alike, and PyG is never imported."""
    if len(scenes) == 1:
        return SimpleNamespace(**scenes[0])
    sizes = [int(s["num_nodes"]) for s in scenes]
    ptr = torch.tensor([0, *np.cumsum(sizes)], dtype=torch.long)
    fields = {k: torch.cat([s[k] for s in scenes]) for k in scenes[0] if k not in ("edge_index", "num_nodes")}
    fields["edge_index"] = torch.cat([s["edge_index"] + int(p) for s, p in zip(scenes, ptr)], dim=1)
    return SimpleNamespace(**fields, num_nodes=int(ptr[-1]), ptr=ptr,
                           batch=torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes)))
