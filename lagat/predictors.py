"""The Predictor protocol (docs/ARCHITECTURE.md) and ``load_predictor(name_or_checkpoint)``.

``predict(batch) -> {T_H: [N, T_H, 5]}`` (μx, μy, log σx, log σy, ρ_raw) of displacement from ``last_pos``
in metres, for T_H in (10, 30, 50). Used identically offline (evaluate) and online (sim_bridge). A predictor of
one's own is named ``module.path:attribute`` (``import_predictor``).
"""
from __future__ import annotations

import importlib
import importlib.util
import math
import numbers
import os
import re
import sys
import time
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Protocol, Sequence, runtime_checkable

import torch
from torch import Tensor, nn

from lagat.baselines import ConstantAcceleration, ConstantVelocity
from lagat.scene import require_batch
from lagat.schema import HORIZON_STEPS

if TYPE_CHECKING:     # the model (and PyG under it) is imported where a checkpoint is loaded: not for cv / ca
    from lagat.model import LAGAT

# the shipped checkpoints (results/reference/), by model name: load_predictor("nolane"), --predictors nolane
MODEL_FILES = {"lagat": "lagat_finetuned.pt", "nolane": "nolane_finetuned.pt", "lstm": "lstm_finetuned.pt"}
REFERENCE_CHECKPOINT = Path(__file__).resolve().parent.parent / "results" / "reference" / MODEL_FILES["lagat"]
BASELINE_NAMES = {"cv": ConstantVelocity, "constant_velocity": ConstantVelocity,
                  "ca": ConstantAcceleration, "constant_acceleration": ConstantAcceleration}
IMPORT_SPEC = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")   # module.path:attribute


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
        self.compile_s: float | None = None     # seconds spent compiling (None = not compiled)
        self.jit_s: float | None = None         # seconds spent tracing (None = not traced)

    def compile(self, warmup_sizes: tuple[int, ...] = (1, 8)) -> float:
        """Opt-in ``torch.compile`` (inductor, dynamic shapes: the vehicle count changes every tick); returns
        the seconds it took. Outputs equal the eager model's to float rounding, not bit for bit (fused kernels
        round differently). Compiling happens on the first calls, so it is done here on synthetic scenes: one
        of each size PyTorch specialises (a single vehicle) and one general size, in each layout the loop hands
        over (``loop_layouts``), under ``inference_mode`` as the online loop calls it — no tick pays for it
        later. Idempotent."""
        if self.compile_s is not None:
            return self.compile_s
        self._refuse_both("compile")
        from lagat.synthetic import synthetic_scene
        t0 = time.perf_counter()
        self._forward = torch.compile(self.model, dynamic=True)
        scenes = [s for n in warmup_sizes for s in loop_layouts(synthetic_scene(n=n, seed=n))]
        with torch.inference_mode():
            for scene in scenes:
                self.predict(scene)   # as the online loop calls it
        self.compile_s = time.perf_counter() - t0
        return self.compile_s

    def jit(self) -> float:
        """Opt-in TorchScript (``--jit``): ``torch.jit.trace`` + ``freeze`` of the model as a function of the scene
        tensors it reads (``TracedForward``); returns the seconds it took. The trace runs the same ATen ops as
        eager without the Python around them (PyG's message passing, the module calls), so outputs are equal
        bit for bit and the forward pass ~1.4x faster on sqm_w2's ticks (``python -m sim_bridge.forward_bench``).
        Every size is traced symbolically (no specialising per vehicle count); the executor optimises the graph
        on its first two calls, made here, so no tick pays for it. Trace after the weights are final (they are
        frozen into the graph). Idempotent."""
        if self.jit_s is not None:
            return self.jit_s
        self._refuse_both("jit")
        from lagat.synthetic import synthetic_scene
        t0 = time.perf_counter()
        self._forward = TracedForward(self.model, synthetic_scene(n=8, seed=8))
        with torch.inference_mode():
            for n in (8, 1):
                self.predict(synthetic_scene(n=n, seed=n))   # as the online loop calls it
        self.jit_s = time.perf_counter() - t0
        return self.jit_s

    def _refuse_both(self, how: str) -> None:
        if (self.compile_s if how == "jit" else self.jit_s) is not None:
            raise ValueError(f"predictor {self.name!r}: --compile and --jit exclude each other (it is already "
                             f"{'compiled' if how == 'jit' else 'traced'})")

    def __getstate__(self) -> dict:
        """Pickled (for a worker process) without the compiled or traced function, which does not pickle: the
        copy runs eager until it is compiled or traced itself."""
        state = dict(self.__dict__)
        state["_forward"], state["compile_s"], state["jit_s"] = state["model"], None, None
        return state

    @torch.no_grad()
    def predict(self, batch) -> dict[int, Tensor]:
        require_batch(batch)
        return self._forward(batch)


def loop_layouts(scene) -> list:
    """``scene`` as the closed loop hands scenes to a model: ``hist`` time-major (``HistoryBuffer`` → ``build_scene``
    in the main process: strides (6, 6N, 1)) and contiguous (a worker process's, unpickled; a batch of two
    carriageways). ``torch.compile`` guards on strides and on a tensor being an inference tensor, so a warm-up
    on contiguous scenes made under ``inference_mode`` recompiled at the first real tick (1.1–2.8 s); call this
    outside ``inference_mode``, as the loop builds its scenes."""
    n, t, f = scene.hist.shape
    time_major = scene.clone()   # a tensor of its own, not a view: Dynamo guards on a view's base too
    time_major.hist = torch.empty_strided((n, t, f), (f, n * f, 1)).copy_(scene.hist)
    return [scene, time_major]


#: the scene fields LA-GAT's forward reads (``last_vel`` only with ``cv_residual``), the traced function's inputs
TRACED_FIELDS = ("hist", "edge_index", "edge_attr", "last_vel")


class _SceneTensors(nn.Module):
    """The model as a function of tensors (what ``torch.jit.trace`` takes) rather than of a scene ``Data``."""

    def __init__(self, model: LAGAT) -> None:
        super().__init__()
        self.model = model

    def forward(self, *tensors: Tensor) -> tuple[Tensor, ...]:
        out = self.model(SimpleNamespace(**dict(zip(TRACED_FIELDS, tensors))))
        return tuple(out[t] for t in self.model.config.horizons)


class TracedForward:
    """``model(batch)`` run as a frozen TorchScript trace (``ModelPredictor.jit``). ``torch.jit`` is deprecated
    in torch 2.x but works in the pinned 2.13: its DeprecationWarnings are silenced here, and so is the one
    TracerWarning, about PyG's check that a layer's source and target nodes are equally many (the same tensor
    here), which the trace does not repeat."""

    def __init__(self, model: LAGAT, example) -> None:
        self.horizons = tuple(model.config.horizons)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(_SceneTensors(model).eval(), self._inputs(example))
            self.traced = torch.jit.freeze(traced)

    @staticmethod
    def _inputs(batch) -> tuple[Tensor, ...]:
        return tuple(getattr(batch, f) for f in TRACED_FIELDS)

    def __call__(self, batch) -> dict[int, Tensor]:
        return dict(zip(self.horizons, self.traced(*self._inputs(batch))))


def prepare_models(predictors: Sequence, compile: bool = False, jit: bool = False) -> dict[str, float]:
    """``compile()`` (``--compile``) or ``jit()`` (``--jit``) every trained model, before a run's first step so no
    tick pays for it: ``{name: seconds}``, empty with neither (baselines and predictors of one's own are left
    as they are). The two exclude each other (``ValueError``)."""
    if compile and jit:
        raise ValueError("--compile and --jit exclude each other; choose one")
    how = "compile" if compile else "jit" if jit else None
    return {p.name: getattr(p, how)() for p in predictors if how is not None and isinstance(p, ModelPredictor)}


def predictor_r_max(predictor: Predictor) -> float | None:
    """The graph radius a model was trained with (its scene graphs must use it); None for the baselines."""
    r = getattr(predictor, "r_max", None)
    return None if r is None else float(r)


class PredictorError(ValueError):
    """A predictor of one's own that cannot be imported or built, or whose output breaks the protocol."""


class ImportedPredictor:
    """A predictor of one's own, as built by its ``module.path:attribute``; the user's object is left as it is:
    the name is the label it was given, ``probabilistic`` and ``r_max`` (a graph radius for its scenes) are read
    from it when it has them (default False / None), and ``path`` is its module's file (provenance)."""

    def __init__(self, spec: str, inner: object, name: str, path: Path | None) -> None:
        self.spec, self.inner, self.name, self.path = spec, inner, name, path
        self.probabilistic = bool(getattr(inner, "probabilistic", False))
        self.r_max = getattr(inner, "r_max", None)

    def predict(self, batch) -> dict[int, Tensor]:
        require_batch(batch)        # as every predictor here: the user's own need not check it
        return self.inner.predict(batch)


def is_import_spec(value: str | Path) -> bool:
    """``module.path:attribute`` (dotted Python names) that is no existing file or folder. A checkpoint path may
    hold ':' too: one with a '/' (``runs/lr:0.1/best.pt``) never matches, an existing file is always a file, and
    a missing ``a:b.pt`` is refused as a module that cannot be imported, saying there is no such file either."""
    return bool(IMPORT_SPEC.fullmatch(str(value))) and not Path(value).exists()


def import_predictor(spec: str, name: str | None = None) -> ImportedPredictor:
    """Build ``module.path:attribute`` (a zero-argument class or function returning an object with
    ``predict(batch)``) and check it on a synthetic scene, so a wrong one is refused before a run starts.

    The module is looked up on ``sys.path``, to which the working directory is appended when absent (as ``python
    -m`` puts it first): a module beside the user's command then imports in-process, as from a gym env script,
    and in the closed loop's spawned worker process, which inherits ``sys.path`` and the working directory."""
    what = _what(spec, name)
    module_name, _, attr = spec.partition(":")
    _cwd_on_path()
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:          # a missing module, or one that fails on import
        raise _cannot_import(what, spec, exc) from exc
    factory = module
    for part in attr.split("."):
        if not hasattr(factory, part):
            raise PredictorError(f"{what}: {module_name} has no attribute {attr}")
        factory = getattr(factory, part)
    if not callable(factory):
        raise PredictorError(f"{what}: {attr} is not callable; give a class or a function of no arguments")
    try:
        inner = factory()
    except Exception as exc:
        raise PredictorError(f"{what}: {attr}() failed: {_reason(exc)}") from exc
    if not callable(getattr(inner, "predict", None)):
        raise PredictorError(f"{what}: {attr}() gave a {type(inner).__name__}, which has no predict(batch) method")
    label = name or getattr(inner, "name", None)
    if not isinstance(label, str) or not label:
        raise PredictorError(f"{what}: it has no name; give it a label, LABEL={spec}")
    file = getattr(module, "__file__", None)
    predictor = ImportedPredictor(spec, inner, label, Path(file) if file else None)
    check_predictor(predictor, what)
    return predictor


def find_predictor_module(spec: str, name: str | None = None) -> None:
    """Refuse a ``module.path:attribute`` whose module is not on ``sys.path`` (as ``import_predictor`` looks it
    up), without running the module: a sweep checks its grid up front, and a user's module may load weights or
    data when imported. Only its packages' ``__init__`` run (Python imports them to find a submodule); a missing
    attribute or a module that fails when run is left to ``import_predictor``."""
    module_name = spec.partition(":")[0]
    _cwd_on_path()
    try:
        found = importlib.util.find_spec(module_name)
    except Exception as exc:          # a missing package, or a package whose __init__ fails
        raise _cannot_import(_what(spec, name), spec, exc) from exc
    if found is None:
        raise _cannot_import(_what(spec, name), spec, ModuleNotFoundError(f"No module named {module_name!r}"))


def _what(spec: str, name: str | None) -> str:
    return f"predictor {name!r} ({spec})" if name else f"predictor {spec}"


def _cwd_on_path() -> None:
    """The working directory on ``sys.path`` when absent (``python -m`` puts it first; a script run may not)."""
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())


def _cannot_import(what: str, spec: str, exc: BaseException) -> PredictorError:
    return PredictorError(f"{what}: cannot import {spec.partition(':')[0]}: {_reason(exc)} (and no file {spec} "
                          "exists)")


def _reason(exc: BaseException) -> str:
    """An exception as one line of an error message (torch's are often several)."""
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


def check_predictor(predictor: Predictor, what: str, n: int = 5) -> None:
    """One forward pass on a synthetic ``n``-vehicle scene: every horizon's output present, a ``[n, T_H, 5]``
    tensor, finite; a usable ``r_max``. Raises ``PredictorError`` (one line, naming ``what``)."""
    from lagat.synthetic import synthetic_scene
    _check_r_max(getattr(predictor, "r_max", None), what)
    try:
        with torch.inference_mode():
            out = predictor.predict(synthetic_scene(n=n, seed=0))
    except Exception as exc:
        raise PredictorError(f"{what}: predict() failed on a synthetic {n}-vehicle scene: {_reason(exc)}") from exc
    if not isinstance(out, dict) or any(t not in out for t in HORIZON_STEPS):
        keys = sorted(map(str, out)) if isinstance(out, dict) else type(out).__name__
        raise PredictorError(f"{what}: predict() must return {{10: …, 30: …, 50: …}} (a tensor per horizon "
                             f"step), got {keys}")
    for t in HORIZON_STEPS:
        v = out[t]
        shape = list(v.shape) if isinstance(v, Tensor) else type(v).__name__
        if shape != [n, t, 5]:
            raise PredictorError(f"{what}: output {t} is {shape} on a {n}-vehicle scene, expected [{n}, {t}, 5] "
                                 "(vehicle, step, μx μy log σx log σy ρ_raw)")
        if not bool(torch.isfinite(v).all()):
            raise PredictorError(f"{what}: output {t} holds NaN or inf on a synthetic {n}-vehicle scene")


def _check_r_max(r: object, what: str) -> None:
    """A predictor's ``r_max``: None or a finite real number > 0. Any real number (a numpy float from the
    user's own arithmetic too; it is read with ``float``), not a bool (True would be a 1 m radius)."""
    if r is None:
        return
    if isinstance(r, bool) or not isinstance(r, numbers.Real):
        raise PredictorError(f"{what}: r_max {r!r} is a {type(r).__name__}, not a number; give a graph radius in "
                             "metres > 0 (or None)")
    if not (math.isfinite(r) and r > 0):
        raise PredictorError(f"{what}: r_max {r!r} is not a graph radius in metres > 0 (or None)")


def load_predictor(name_or_checkpoint: str | Path, name: str | None = None) -> Predictor:
    """``"cv"``/``"ca"`` → baseline; ``"lagat"`` / ``"nolane"`` / ``"lstm"`` → the shipped checkpoint of that
    model (``MODEL_FILES`` beside ``REFERENCE_CHECKPOINT``, as ``--predictors`` names them); ``module.path:attribute``
    → a predictor of one's own (``import_predictor``); a path → that checkpoint."""
    key = str(name_or_checkpoint)
    if is_import_spec(key):
        return import_predictor(key, name)
    if key.lower() in BASELINE_NAMES:
        return BASELINE_NAMES[key.lower()]()
    from lagat.checkpoint import CheckpointError, load_checkpoint
    named = key.lower() in MODEL_FILES
    path = REFERENCE_CHECKPOINT.parent / MODEL_FILES[key.lower()] if named else Path(key)
    if not named and not path.exists():
        raise CheckpointError(f"{key}: checkpoint file not found (a predictor is a checkpoint file, one of "
                              f"{', '.join([*MODEL_FILES, 'cv', 'ca'])}, or module.path:attribute)")
    model, ckpt = load_checkpoint(path)
    return ModelPredictor(model, name=name, r_max=ckpt["r_max"], checkpoint=ckpt, path=path)
