"""The Predictor protocol (docs/ARCHITECTURE.md) and ``load_predictor(name_or_checkpoint)``.

``predict(batch) -> {T_H: [N, T_H, 5]}`` (μx, μy, log σx, log σy, ρ_raw) of displacement from ``last_pos``
in metres, for T_H in (10, 30, 50). Used identically offline (evaluate) and online (sim_bridge).
"""
from __future__ import annotations

import time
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
                 checkpoint: dict | None = None, path: Path | None = None) -> None:
        self.model = model.eval()
        self.path = path                        # the checkpoint file it was loaded from (provenance)
        self.name = name or model.config.kind
        self.r_max = r_max
        self.checkpoint = checkpoint or {}
        self._forward = self.model
        self.compile_s: float | None = None     # seconds spent compiling (None = eager)

    def compile(self, warmup_sizes: tuple[int, ...] = (1, 8)) -> float:
        """Opt-in ``torch.compile`` (inductor, dynamic shapes: the vehicle count changes every tick); returns
        the seconds it took. Outputs equal the eager model's to float rounding, not bit for bit (fused kernels
        round differently). Compiling happens on the first calls, so it is done here on synthetic scenes: one
        of each size PyTorch specialises (a single vehicle) and one general size, under ``inference_mode``
        as the online loop calls it — no tick pays for it later. Idempotent."""
        if self.compile_s is not None:
            return self.compile_s
        from lagat.synthetic import synthetic_scene
        t0 = time.perf_counter()
        self._forward = torch.compile(self.model, dynamic=True)
        with torch.inference_mode():
            for n in warmup_sizes:
                self.predict(synthetic_scene(n=n, seed=n))   # as the online loop calls it
        self.compile_s = time.perf_counter() - t0
        return self.compile_s

    def __getstate__(self) -> dict:
        """Pickled (for a worker process) without the compiled function, which does not pickle: the copy
        runs eager until it is compiled itself."""
        state = dict(self.__dict__)
        state["_forward"], state["compile_s"] = state["model"], None
        return state

    @torch.no_grad()
    def predict(self, batch) -> dict[int, Tensor]:
        return self._forward(batch)


def predictor_r_max(predictor: Predictor) -> float | None:
    """The graph radius a model was trained with (its scene graphs must use it); None for the baselines."""
    r = getattr(predictor, "r_max", None)
    return None if r is None else float(r)


def load_predictor(name_or_checkpoint: str | Path, name: str | None = None) -> Predictor:
    """``"cv"``/``"ca"`` → baseline; ``"lagat"`` → the shipped reference checkpoint; a path → that checkpoint."""
    key = str(name_or_checkpoint)
    if key.lower() in BASELINE_NAMES:
        return BASELINE_NAMES[key.lower()]()
    path = REFERENCE_CHECKPOINT if key.lower() == "lagat" else Path(key)
    model, ckpt = load_checkpoint(path)
    return ModelPredictor(model, name=name, r_max=ckpt["r_max"], checkpoint=ckpt, path=path)
