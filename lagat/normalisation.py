"""Input/target normalisation of LA-GAT, fitted on training scenes and stored with the model.

Why each choice (documented contract, see docs/ARCHITECTURE.md):
- History positions are made relative to the last observed position before z-scoring, so a model trained
  on a 640 m NGSIM site transfers to a 386 m SQM site (translation invariance). The feature set stays
  ``[x, y, v, a, lane/lane_count, δ]`` (DESIGN §5); only the origin of x, y moves.
- Edge features: Δx, Δy, Δv are divided by their training RMS (zero stays zero, sign is kept); TTC
  (0..999 s, 999 = no conflict) is mapped to ``1 / (1 + TTC)`` ∈ (0, 1] so that "no conflict" ≈ 0 and an
  imminent conflict ≈ 1; the lane code r is left raw so the learnable λ bias acts on it as the paper says.
- Targets: the heads emit displacements in units of a per-step training RMS (``target_scale [50, 2]``) so
  that 1 s and 5 s outputs are both O(1); the model returns metres (μ scaled, log σ shifted).
"""
from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn

from lagat.schema import HORIZON_STEPS, T_OBS

NODE_FEATURES = ("x", "y", "v", "a", "lane/lane_count", "delta")
EDGE_FEATURES = ("dx", "dy", "dv", "ttc", "r")
TTC_SENTINEL = 999.0
T_MAX = max(HORIZON_STEPS)


def relative_history(hist: Tensor) -> Tensor:
    """History with x, y relative to the last observed frame (translation invariance)."""
    out = hist.clone()
    out[..., 0:2] = hist[..., 0:2] - hist[:, -1:, 0:2]
    return out


def ttc_transform(ttc: Tensor) -> Tensor:
    """Bounded TTC scale: 1/(1+TTC), TTC clipped to [0, 999] first."""
    return 1.0 / (1.0 + ttc.clamp(0.0, TTC_SENTINEL))


def cv_displacement(last_vel: Tensor, steps: int, dt: float = 0.1) -> Tensor:
    """Constant-velocity displacement ``[N, steps, 2]`` from the last velocity."""
    k = torch.arange(1, steps + 1, dtype=last_vel.dtype, device=last_vel.device) * dt
    return last_vel[:, None, :] * k[None, :, None]


class Normaliser(nn.Module):
    """Buffers (not parameters) holding the training statistics; saved in the state dict and checkpoint."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("hist_mean", torch.zeros(6))
        self.register_buffer("hist_std", torch.ones(6))
        self.register_buffer("edge_scale", torch.ones(3))
        self.register_buffer("target_scale", torch.ones(T_MAX, 2))

    def node_input(self, hist: Tensor) -> Tensor:
        return (relative_history(hist) - self.hist_mean) / self.hist_std

    def edge_input(self, edge_attr: Tensor) -> Tensor:
        kin = edge_attr[:, 0:3] / self.edge_scale
        return torch.cat([kin, ttc_transform(edge_attr[:, 3:4]), edge_attr[:, 4:5]], dim=1)

    def to_dict(self) -> dict[str, list]:
        return {k: v.tolist() for k, v in self.state_dict().items()}


def fit_normaliser(scenes: Iterable, cv_residual: bool = False, eps: float = 1e-3) -> Normaliser:
    """Fit statistics on training scenes (all nodes for inputs; target nodes with valid steps for targets)."""
    n = 0
    s1 = torch.zeros(6, dtype=torch.float64)
    s2 = torch.zeros(6, dtype=torch.float64)
    e_n = 0
    e2 = torch.zeros(3, dtype=torch.float64)
    t2 = torch.zeros(T_MAX, 2, dtype=torch.float64)
    tn = torch.zeros(T_MAX, 1, dtype=torch.float64)
    for sc in scenes:
        h = relative_history(sc.hist).double().reshape(-1, 6)
        n += h.shape[0]
        s1 += h.sum(0)
        s2 += (h * h).sum(0)
        if sc.edge_attr.shape[0]:
            e = sc.edge_attr[:, 0:3].double()
            e_n += e.shape[0]
            e2 += (e * e).sum(0)
        y = sc.fut.double()
        if cv_residual:
            y = y - cv_displacement(sc.last_vel.double(), T_MAX)
        m = (sc.fut_mask & sc.target_mask[:, None]).double()[..., None]
        t2 += (y * y * m).sum(0)
        tn += m.sum(0)
    if n == 0:
        raise ValueError("fit_normaliser: no training scenes / nodes")
    norm = Normaliser()
    mean = s1 / n
    std = (s2 / n - mean * mean).clamp(min=0).sqrt().clamp(min=eps)
    norm.hist_mean.copy_(mean.float())
    norm.hist_std.copy_(std.float())
    if e_n:
        norm.edge_scale.copy_((e2 / e_n).sqrt().clamp(min=eps).float())
    if tn.sum() > 0:
        rms = (t2 / tn.clamp(min=1)).sqrt()
        # Steps without any valid target (short recordings) borrow the nearest earlier step's scale.
        for k in range(T_MAX):
            if tn[k, 0] == 0:
                rms[k] = rms[k - 1] if k else 1.0
        norm.target_scale.copy_(rms.clamp(min=0.05).float())
    return norm


__all__ = ["NODE_FEATURES", "EDGE_FEATURES", "Normaliser", "fit_normaliser", "relative_history",
           "ttc_transform", "cv_displacement", "T_OBS", "T_MAX"]
