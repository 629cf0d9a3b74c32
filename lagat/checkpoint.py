"""Checkpoints: weights + model config + R_max + normalisation + data provenance, loadable with
``torch.load(weights_only=True)`` (plain dicts / lists / tensors / str / numbers only), written atomically.

A checkpoint whose format, version or feature layout differs from this code is refused with a clear error,
so a model is never silently fed features in another order.
"""
from __future__ import annotations

import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lagat.atomic import atomic_torch_save
from lagat.model import LAGAT, ModelConfig
from lagat.normalisation import EDGE_FEATURES, NODE_FEATURES, Normaliser
from lagat.schema import DT, HORIZON_STEPS, T_OBS

CHECKPOINT_FORMAT = "lagat-checkpoint"
CHECKPOINT_VERSION = 1
FEATURE_LAYOUT = {"node": list(NODE_FEATURES), "edge": list(EDGE_FEATURES), "t_obs": T_OBS,
                  "horizons": list(HORIZON_STEPS), "dt": DT,
                  "history_positions": "relative_to_last", "output": "displacement_from_last_pos"}


REQUIRED_KEYS = ("model_config", "state_dict", "r_max")


class CheckpointError(ValueError):
    """A checkpoint cannot be used by this code (missing, corrupt, other format/version/layout)."""


def plain(obj: Any) -> Any:
    """Recursively convert to types ``weights_only`` loading accepts (numpy → python, Path → str)."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def save_checkpoint(path: str | Path, model: LAGAT, r_max: float, provenance: dict | None = None,
                    training: dict | None = None, extra_state: dict | None = None) -> Path:
    """Write a checkpoint atomically; ``extra_state`` (optimizer/scheduler state for resuming) is optional."""
    if r_max is None or not (math.isfinite(float(r_max)) and float(r_max) > 0):
        raise CheckpointError(f"r_max must be a graph radius in metres > 0, got {r_max!r}")
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "feature_layout": FEATURE_LAYOUT,
        "model_config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "r_max": float(r_max),
        "normalisation": model.normaliser.to_dict(),
        "provenance": plain(provenance or {}),
        "training": plain(training or {}),
    }
    if extra_state:
        # Kept as is: optimizer state is keyed by int parameter ids, which plain() would turn into str.
        ckpt["resume"] = extra_state
    return atomic_torch_save(ckpt, path)


def read_checkpoint(path: str | Path) -> dict:
    """Load and validate the raw checkpoint dict (CPU, ``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt / not a torch file / unsafe pickle
        raise CheckpointError(unreadable_message(path, exc)) from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} file")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ckpt.get('version')!r}, this code reads "
                              f"version {CHECKPOINT_VERSION}")
    layout = ckpt.get("feature_layout")
    if layout != FEATURE_LAYOUT:
        diff = {k: (layout.get(k) if isinstance(layout, dict) else None, v) for k, v in FEATURE_LAYOUT.items()
                if not isinstance(layout, dict) or layout.get(k) != v}
        raise CheckpointError(f"{path}: feature layout mismatch (checkpoint, code): {diff}")
    missing = [k for k in REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {missing}")
    r_max = ckpt["r_max"]
    if isinstance(r_max, bool) or not isinstance(r_max, (int, float)) or not (math.isfinite(r_max) and r_max > 0):
        raise CheckpointError(f"{path}: r_max must be a graph radius in metres > 0, got {r_max!r}")
    return ckpt


def unreadable_message(path: Path, exc: Exception) -> str:
    """The one line for a file ``torch.load`` refused: what is likely wrong, in words read off the file itself
    (torch's messages name its internals: ``EOFError``, ``KeyError: 101``, a miniz error), then torch's first
    sentence (not its advice to load the file unsafely)."""
    try:
        with path.open("rb") as f:
            head, size = f.read(4096), path.stat().st_size
    except OSError as err:                          # unreadable (permissions): the reason is the OS's
        head, size, why = b"", -1, f"cannot be read ({err.strerror})"
    if size == 0:
        why = "empty file"
    elif head.startswith(b"PK\x03\x04"):           # torch's zip format
        why = ("a complete archive that torch will not load as tensors and plain values (a whole pickled model, "
               "other objects, or a zip file that is no torch checkpoint)" if zipfile.is_zipfile(path)
               else f"cut short or damaged (a torch archive without its end, {size} bytes)")
    elif size > 0 and _looks_like_text(head):
        why = "a text file, not a torch checkpoint"
    elif size > 0:
        why = f"cut short or not a torch checkpoint ({size} bytes)"
    first = str(exc).strip().split("\n", 1)[0].split(". ", 1)[0][:120]
    detail = type(exc).__name__ + (f": {first}" if first else "")
    return f"{path}: not a checkpoint this code can read: {why} ({detail}; torch.load with weights_only=True)"


def _looks_like_text(head: bytes) -> bool:
    """UTF-8 without NUL bytes (a character cut by the end of ``head`` still counts as text)."""
    if b"\0" in head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        return exc.start >= len(head) - 3
    return True


def model_from_checkpoint(ckpt: dict) -> LAGAT:
    try:
        config = ModelConfig.from_dict(ckpt["model_config"])
    except (TypeError, KeyError, ValueError) as exc:
        raise CheckpointError(f"bad model_config in checkpoint: {exc}") from exc
    _check_model_inputs(config)
    model = LAGAT(config, Normaliser())
    try:
        missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
    except (RuntimeError, TypeError, AttributeError) as exc:    # tensor sizes that do not fit the config
        raise CheckpointError(f"checkpoint weights do not fit its model_config ({config.kind!r}): "
                              f"{str(exc).strip().splitlines()[-1].strip()}") from exc
    if missing or unexpected:
        raise CheckpointError(f"checkpoint weights do not fit model kind {config.kind!r}: "
                              f"missing {missing[:5]}, unexpected {unexpected[:5]}")
    broken = [k for k, v in model.state_dict().items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if broken:      # a damaged file: every prediction would be NaN, found only after a whole run
        raise CheckpointError(f"checkpoint weights hold NaN or inf: {broken[:5]}")
    model.eval()
    return model


def _check_model_inputs(config: ModelConfig) -> None:
    """A model built for other inputs or horizons would fail on every forward pass: refuse it at load time."""
    want = {"in_dim": len(NODE_FEATURES), "edge_dim": len(EDGE_FEATURES), "horizons": tuple(HORIZON_STEPS)}
    got = {"in_dim": config.in_dim, "edge_dim": config.edge_dim, "horizons": tuple(config.horizons)}
    wrong = {k: (got[k], v) for k, v in want.items() if got[k] != v}
    if wrong:
        raise CheckpointError(f"model_config does not fit the feature layout (checkpoint, code): {wrong}")


def load_checkpoint(path: str | Path) -> tuple[LAGAT, dict]:
    """``(model in eval mode, checkpoint dict)``; the dict carries r_max, provenance, training log."""
    ckpt = read_checkpoint(path)
    try:
        return model_from_checkpoint(ckpt), ckpt
    except CheckpointError as exc:
        raise CheckpointError(f"{path}: {exc}") from exc
