"""Training objective (paper eq. 18–21, DESIGN §5): bivariate Gaussian NLL + 0.5·ADE, plus an optional
vectorised TTC penalty over graph edges (λ₂; the paper left it off as "O(n²) on CPU").

Averaging: within one horizon, NLL and ADE are means over the valid (node, step) entries — valid =
``fut_mask & target_mask`` — then the per-horizon terms are averaged over the horizons (eq. 21).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from lagat.schema import DT
from lagat.ssm import SPEED_HALF_WINDOW, longitudinal_speed

LOG_2PI = math.log(2.0 * math.pi)
RHO_MAX = 0.999  # ρ = tanh(ρ_raw) (paper), clamped to ±0.999 so 1 − ρ² never underflows to 0 in float32
TTC_PENALTY_THRESHOLD = 3.0


def gaussian_params(pred: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(μx, μy, σx, σy, ρ) from the 5 output channels."""
    return pred[..., 0], pred[..., 1], pred[..., 2].exp(), pred[..., 3].exp(), torch.tanh(pred[..., 4]).clamp(-RHO_MAX, RHO_MAX)


def mahalanobis_sq(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """(d², 1 − ρ²) per entry: d² = z/(1−ρ²), the squared Mahalanobis distance of ``target [..., 2]`` from the
    bivariate Gaussian ``pred [..., 5]`` (χ² with 2 degrees of freedom when the target is drawn from it)."""
    mx, my, sx, sy, rho = gaussian_params(pred)
    dx = (target[..., 0] - mx) / sx
    dy = (target[..., 1] - my) / sy
    one_m = 1.0 - rho * rho
    return (dx * dx + dy * dy - 2.0 * rho * dx * dy) / one_m, one_m


def bivariate_nll(pred: Tensor, target: Tensor) -> Tensor:
    """Per-entry negative log-density of ``target [..., 2]`` under the bivariate Gaussian ``pred [..., 5]``.

    Textbook form (paper eq. 18–19): z/(2(1−ρ²)) + log σx + log σy + ½ log(1−ρ²) + log 2π.
    """
    d2, one_m = mahalanobis_sq(pred, target)
    return d2 / 2.0 + pred[..., 2] + pred[..., 3] + 0.5 * torch.log(one_m) + LOG_2PI


def ellipse_d2(level: float) -> float:
    """The d² bound of a bivariate Gaussian's ``level`` ellipse: P(d² ≤ c) = 1 − e^(−c/2) (χ², 2 degrees of
    freedom), so a calibrated predictor has a share ``level`` of its targets with ``mahalanobis_sq`` ≤ c."""
    return -2.0 * math.log(1.0 - level)


def displacement_error(pred: Tensor, target: Tensor) -> Tensor:
    """Per-entry Euclidean error of the mean (eq. 20)."""
    return torch.linalg.vector_norm(pred[..., 0:2] - target, dim=-1)


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1.0)


def valid_mask(batch, steps: int) -> Tensor:
    """Valid (node, step) entries of the first ``steps`` future steps: known future and a target node."""
    return batch.fut_mask[:, :steps] & batch.target_mask[:, None]


@lru_cache(maxsize=8)
def speed_filter(steps: int, dt: float, half_window: int = SPEED_HALF_WINDOW) -> np.ndarray:
    """``[steps + 1, steps]`` matrix W with speeds = [x_t, x_1 … x_T] @ W: the SSM function's speeds
    (``lagat.ssm.longitudinal_speed``) are linear in the positions when every step is present, so the penalty
    takes them from that very function (applied to unit vectors) and stays differentiable."""
    eye = np.eye(steps + 1)
    v, ok = longitudinal_speed(eye[:, 1:], np.ones((steps + 1, steps), bool), dt, start=eye[:, 0],
                               half_window=half_window)
    assert ok.all()
    return v


def ttc_penalty(pred: Tensor, batch, threshold: float = TTC_PENALTY_THRESHOLD, dt: float = DT) -> Tensor:
    """Mean over graph edges × steps of relu(threshold − TTC) on PREDICTED positions, vectorised.

    For edge j→i (j = source, i = target) at every predicted step: j ahead of i (x_j > x_i), same lane code
    (r = 0) or lateral overlap (|y_j − y_i| < (w_i + w_j)/2), closing (v_i > v_j, longitudinal speeds as the
    SSM function takes them: the slope of a line through ±``SPEED_HALF_WINDOW`` steps, ``last_pos`` one more
    point before the first step — so the step-to-step jitter of the means is not counted as closing);
    gap = bumper-to-bumper. Differentiable in the predicted means; the conditions only select entries.
    """
    ei = batch.edge_index
    if ei.shape[1] == 0:
        return pred.new_zeros(())
    j, i = ei[0], ei[1]
    pos = batch.last_pos[:, None, :] + pred[..., 0:2]                     # [N, T, 2] absolute
    xs = torch.cat([batch.last_pos[:, None, 0], pos[..., 0]], dim=1)      # [N, T + 1], position at t first
    vel = xs @ torch.as_tensor(speed_filter(pos.shape[1], dt), dtype=xs.dtype)   # [N, T] longitudinal speed
    dx = pos[j, :, 0] - pos[i, :, 0]
    dy = (pos[j, :, 1] - pos[i, :, 1]).abs()
    gap = dx - 0.5 * (batch.length[i] + batch.length[j])[:, None]
    closing = vel[i] - vel[j]
    overlap = (dy < 0.5 * (batch.width[i] + batch.width[j])[:, None]) | (batch.edge_attr[:, 4:5] == 0)
    active = (dx > 0) & overlap & (closing > 1e-3) & batch.target_mask[i][:, None]
    ttc = gap.clamp(min=0.0) / closing.clamp(min=1e-3)
    pen = F.relu(threshold - ttc) * active
    return pen.mean()


@dataclass(frozen=True)
class LossConfig:
    ade_weight: float = 0.5     # λ₁ (paper)
    ttc_weight: float = 0.0     # λ₂ (paper: 0; ours: optional, vectorised)
    ttc_threshold: float = TTC_PENALTY_THRESHOLD


def lagat_loss(preds: dict[int, Tensor], batch, config: LossConfig = LossConfig()) -> dict[str, Tensor]:
    """Total loss and its parts; ``total`` = mean over horizons of (NLL + λ₁·ADE) [+ λ₂·TTC penalty]."""
    nll_terms, ade_terms = [], []
    for t, p in preds.items():
        m = valid_mask(batch, t)
        y = batch.fut[:, :t]
        nll_terms.append(masked_mean(bivariate_nll(p, y), m))
        ade_terms.append(masked_mean(displacement_error(p, y), m))
    nll = torch.stack(nll_terms).mean()
    ade = torch.stack(ade_terms).mean()
    total = nll + config.ade_weight * ade
    out = {"nll": nll, "ade": ade}
    if config.ttc_weight > 0:
        pen = ttc_penalty(preds[max(preds)], batch, config.ttc_threshold)
        total = total + config.ttc_weight * pen
        out["ttc"] = pen
    out["total"] = total
    return out
