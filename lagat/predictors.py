"""The Predictor protocol (docs/ARCHITECTURE.md) and ``load_predictor(name_or_checkpoint)``.

``predict(batch) -> {T_H: [N, T_H, 5]}`` (μx, μy, log σx, log σy, ρ_raw) of displacement from ``last_pos``
in metres, for T_H in (10, 30, 50). Used identically offline (evaluate) and online (sim_bridge).
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from lagat.baselines import ConstantAcceleration, ConstantVelocity
from lagat.checkpoint import load_checkpoint
from lagat.model import LAGAT

REFERENCE_CHECKPOINT = Path(__file__).resolve().parent.parent / "results" / "reference" / "lagat_finetuned.pt"
BASELINE_NAMES = {"cv": ConstantVelocity, "constant_velocity": ConstantVelocity,
                  "ca": ConstantAcceleration, "constant_acceleration": ConstantAcceleration}


@runtime_checkable
class Predictor(Protocol):
    name: str
    probabilistic: bool

    def predict(self, batch) -> dict[int, Tensor]: ...


class ModelPredictor:
    """A trained LA-GAT / ablation in eval mode; ``r_max`` is the graph radius the model was trained with."""
    probabilistic = True

    def __init__(self, model: LAGAT, name: str | None = None, r_max: float | None = None,
                 checkpoint: dict | None = None) -> None:
        self.model = model.eval()
        self.name = name or model.config.kind
        self.r_max = r_max
        self.checkpoint = checkpoint or {}

    @torch.no_grad()
    def predict(self, batch) -> dict[int, Tensor]:
        return self.model(batch)


def load_predictor(name_or_checkpoint: str | Path, name: str | None = None) -> Predictor:
    """``"cv"``/``"ca"`` → baseline; ``"lagat"`` → the shipped reference checkpoint; a path → that checkpoint."""
    key = str(name_or_checkpoint)
    if key.lower() in BASELINE_NAMES:
        return BASELINE_NAMES[key.lower()]()
    path = REFERENCE_CHECKPOINT if key.lower() == "lagat" else Path(key)
    model, ckpt = load_checkpoint(path)
    return ModelPredictor(model, name=name, r_max=ckpt["r_max"], checkpoint=ckpt)
