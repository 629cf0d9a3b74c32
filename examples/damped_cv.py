"""A predictor of one's own, scored beside LA-GAT and the baselines (README, "Your own predictor"):

    python -m sim_bridge.run --scenario sqm_w2 --predictors damped=examples.damped_cv:DampedCV,lagat,cv

Constant velocity with the lateral velocity decaying exponentially: a lane change under way at t is mostly
finished within a few seconds, so extrapolating its lateral speed for 5 s overshoots the target lane.
"""
from __future__ import annotations

import torch
from torch import Tensor

from lagat.schema import DT, HORIZON_STEPS


class DampedCV:
    """x: ``last_vel[0]`` × t; y: ``last_vel[1]`` × τ (1 − e^(−t/τ)), the distance of a speed that decays with
    time constant τ. A mean only (log σ = 0, ρ_raw = 0), so ``probabilistic = False``: no NLL is reported."""
    name = "damped_cv"          # the label given on the command line replaces it
    probabilistic = False

    def __init__(self, tau_s: float = 1.5) -> None:
        self.tau_s = tau_s

    def predict(self, batch) -> dict[int, Tensor]:
        """``{10|30|50: [N, T, 5]}``: (μx, μy, log σx, log σy, ρ_raw) of displacement from ``batch.last_pos``."""
        v = batch.last_vel                                                       # [N, 2] m/s
        out = {}
        for steps in HORIZON_STEPS:
            t = torch.arange(1, steps + 1, dtype=v.dtype, device=v.device) * DT   # [T] s
            x = v[:, 0:1] * t
            y = v[:, 1:2] * self.tau_s * (1.0 - torch.exp(-t / self.tau_s))
            mu = torch.stack([x, y], dim=-1)                                     # [N, T, 2]
            out[steps] = torch.cat([mu, mu.new_zeros(mu.shape[:-1] + (3,))], dim=-1)
        return out
