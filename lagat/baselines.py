"""Baselines behind the Predictor protocol (DESIGN §9): constant velocity and constant acceleration. The
trainable ablations, LSTM-only (encoder + heads, no graph) and LA-GAT without lane bias (λ fixed at 0), are
``lagat.model.ModelConfig(kind="lstm")`` / ``kind="nolane"`` (``load_predictor("lstm")`` / ``"nolane"``).

The deterministic baselines return their mean with log σ = 0 and ρ_raw = 0 and set ``probabilistic =
False`` (no NLL is reported for them).
"""
from __future__ import annotations

import torch
from torch import Tensor

from lagat.normalisation import cv_displacement
from lagat.scene import require_batch
from lagat.schema import DT, HORIZON_STEPS


def _pack(mu: Tensor) -> Tensor:
    """Mean [N, T, 2] → [N, T, 5] with log σ = 0, ρ_raw = 0."""
    return torch.cat([mu, mu.new_zeros(mu.shape[:-1] + (3,))], dim=-1)


def constant_acceleration_displacement(v0: Tensor, a: Tensor, steps: int, dt: float = DT) -> Tensor:
    """Per-axis s = v0·t + ½a·t², except that the longitudinal speed is clamped at 0 (a braking vehicle
    stops, it does not reverse); lateral motion is not clamped."""
    t = torch.arange(1, steps + 1, dtype=v0.dtype, device=v0.device)[None, :] * dt   # [1, T]
    y = v0[:, 1:2] * t + 0.5 * a[:, 1:2] * t * t
    vx = v0[:, 0:1].clamp(min=0.0)
    ax = a[:, 0:1]
    x_free = vx * t + 0.5 * ax * t * t
    braking = ax < 0
    t_stop = torch.where(braking, vx / (-ax).clamp(min=1e-9), torch.full_like(vx, float("inf")))
    x_stop = torch.where(braking, vx * vx / (2.0 * (-ax).clamp(min=1e-9)), torch.zeros_like(vx))
    x = torch.where(t >= t_stop, x_stop.expand_as(x_free), x_free)
    return torch.stack([x, y], dim=-1)


class ConstantVelocity:
    """Mean = ``last_vel`` × t."""
    name = "cv"
    probabilistic = False

    def predict(self, batch) -> dict[int, Tensor]:
        require_batch(batch)
        return {t: _pack(cv_displacement(batch.last_vel, t, DT)) for t in HORIZON_STEPS}


class ConstantAcceleration:
    """Mean from the velocity at t and ``last_acc`` (no reversing, see constant_acceleration_displacement).

    ``last_vel`` is the backward difference, the velocity half a step (0.05 s) before t, so it is carried on to t
    by a·dt/2: on an exactly constant-acceleration track the mean is then exact, as constant velocity's is on a
    constant-velocity one (from ``last_vel`` itself the mean was off by a·dt·τ/2, 0.25·|a| m at 5 s)."""
    name = "ca"
    probabilistic = False

    def predict(self, batch) -> dict[int, Tensor]:
        require_batch(batch)
        v_t = batch.last_vel + 0.5 * DT * batch.last_acc
        return {t: _pack(constant_acceleration_displacement(v_t, batch.last_acc, t, DT))
                for t in HORIZON_STEPS}
