"""The online half of the closed loop: a per-vehicle ring buffer of streamed frames and batched prediction.

``HistoryBuffer`` is fed one canonical frame per 0.1 s step (``push``) and yields, per recording (one per
carriageway), a ``lagat.scene.SceneWindow`` of the vehicles whose last 30 frames are all present — the
same node set, row order (vehicle id ascending) and fields as the offline ``lagat.samples.scene_windows``,
so ``lagat.scene.build_scene`` turns both into identical graphs. A vehicle that misses a frame (left the
study area, teleported) starts a new history, and so does one named in ``push(..., restart=)``: SUMO may put a
teleported vehicle back on a later edge within the same step, so a teleport need not leave a gap.

``OnlinePredictor`` builds one scene per recording with ``build_scene``, batches them, and runs ONE forward
pass per predictor per tick (``torch.inference_mode``); predictors that share an R_max share the graphs.
Where every predictor is a baseline (cv, ca), the same scene fields are batched without PyG
(``lagat.scene.plain_batch``): such a run never imports torch_geometric, whose import took ~3 s of CPU.
Both classes hold no SUMO state: the gym env and offline replays feed them frames the same way.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch

from lagat.baselines import ConstantAcceleration, ConstantVelocity
from lagat.predictors import MODEL_FILES, PredictorError, is_import_spec, predictor_r_max
from lagat.scene import HIST_FIELDS, SceneWindow, build_scene, plain_batch, pyg_data, scene_fields
from lagat.schema import BASELINES, HORIZON_STEPS, T_OBS
from sim_bridge.conflict_prediction import GROUND_TRUTH

if TYPE_CHECKING:
    from torch_geometric.data import Data

CURRENT_FIELDS = ("length", "width", "is_merge_lane", "leader_id", "follower_id", "leader_gap")
DEFAULT_R_MAX_M = 50.0   # graph radius when only baselines run (they ignore edges)


class HistoryBuffer:
    """Ring buffer of the last ``t_obs`` frames of every vehicle, updated with vectorised numpy per step.

    Storage is dense by slot: ``hist[slot, k]`` is frame ``k mod t_obs`` of the vehicle in ``slot``; all
    vehicles present in a step are written in one fancy-indexed assignment. Slots are recycled when a vehicle
    disappears, so memory is bounded by the peak number of simultaneous vehicles, not by the run length.
    """

    def __init__(self, t_obs: int = T_OBS, capacity: int = 256) -> None:
        self.t_obs = t_obs
        self.capacity = capacity
        k = len(HIST_FIELDS)
        self.hist = np.zeros((capacity, t_obs, k))
        self.run = np.zeros(capacity, dtype=np.int64)          # consecutive frames stored, 0 = free slot
        self.slot_of: dict[int, int] = {}
        self.free: list[int] = list(range(capacity - 1, -1, -1))
        self.count = 0                                          # frames pushed
        self.frame_index: int | None = None
        self._current: dict[str, np.ndarray] = {}
        self._slots = np.zeros(0, dtype=np.int64)

    def _grow(self) -> None:
        old = self.capacity
        self.capacity *= 2
        self.hist = np.concatenate([self.hist, np.zeros_like(self.hist)])
        self.run = np.concatenate([self.run, np.zeros(old, dtype=np.int64)])
        self.free.extend(range(self.capacity - 1, old - 1, -1))

    def push(self, frame: dict[str, np.ndarray], restart: set[int] | frozenset = frozenset()) -> None:
        """Append one frame (canonical columns, one row per vehicle); the vehicles in ``restart`` (ids) begin a
        new history with it (a teleport: their position in it is after the jump)."""
        ids = np.asarray(frame["vehicle_id"], dtype=np.int64)
        if len(np.unique(ids)) != len(ids):
            raise ValueError("HistoryBuffer.push: a frame lists a vehicle id twice")
        present = set(ids.tolist())
        for vid in [v for v in self.slot_of if v not in present]:      # gone: free its slot
            slot = self.slot_of.pop(vid)
            self.run[slot] = 0
            self.free.append(slot)
        for vid in restart:
            if vid in self.slot_of:
                self.run[self.slot_of[vid]] = 0
        slots = np.empty(len(ids), dtype=np.int64)
        for r, vid in enumerate(ids.tolist()):
            slot = self.slot_of.get(vid)
            if slot is None:
                if not self.free:
                    self._grow()
                slot = self.free.pop()
                self.slot_of[vid] = slot
            slots[r] = slot
        col = self.count % self.t_obs
        self.hist[slots, col] = np.stack([np.asarray(frame[f], dtype=np.float64) for f in HIST_FIELDS], axis=1)
        self.run[slots] += 1
        self.count += 1
        self._slots = slots
        self._current = {c: np.asarray(frame[c]) for c in (*CURRENT_FIELDS, "vehicle_id", "recording")}
        f = frame.get("frame")
        self.frame_index = int(f[0]) if f is not None and len(f) else self.frame_index

    def ready(self) -> np.ndarray:
        """Rows of the last frame whose vehicles have a full history."""
        return np.flatnonzero(self.run[self._slots] >= self.t_obs)

    def windows(self) -> list[tuple[str, SceneWindow]]:
        """``(recording, SceneWindow)`` per recording of the last frame, nodes sorted by vehicle id."""
        rows = self.ready()
        if len(rows) == 0:
            return []
        cur = self._current
        order = (np.arange(self.count - self.t_obs, self.count)) % self.t_obs   # oldest first
        rec = cur["recording"][rows]
        out = []
        for name in sorted(set(rec.tolist())):
            r = rows[rec == name]
            r = r[np.argsort(cur["vehicle_id"][r], kind="stable")]
            hist = self.hist[self._slots[r]][:, order]
            out.append((str(name), SceneWindow(
                vehicle_id=cur["vehicle_id"][r].astype(np.int64), hist=hist,
                length=cur["length"][r].astype(np.float64), width=cur["width"][r].astype(np.float64),
                is_merge_lane=cur["is_merge_lane"][r].astype(bool),
                leader_id=cur["leader_id"][r].astype(np.int64), follower_id=cur["follower_id"][r].astype(np.int64),
                leader_gap=cur["leader_gap"][r].astype(np.float64))))
        return out


@dataclass
class TickPrediction:
    """One prediction tick: the scene batch (one scene per recording) and each predictor's output.

    ``means[name][T_H]`` are ``[N, T_H, 2]`` displacement means from ``batch.last_pos``; ``raw`` keeps the full
    ``[N, T_H, 5]`` outputs (for NLL); ``recordings[k]`` names scene k; ``failed`` maps predictors whose output
    was non-finite or raised to the reason (their entries are absent from ``means``).
    """
    frame: int
    batch: Data
    recordings: list[str]
    raw: dict[str, dict[int, torch.Tensor]]
    failed: dict[str, str]
    lane: np.ndarray | None = None       # [N] canonical lane at t (node order)

    @property
    def n(self) -> int:
        return int(self.batch.num_nodes)

    def means(self, name: str) -> dict[int, np.ndarray]:
        return {t: p[..., 0:2].numpy() for t, p in self.raw[name].items()}

    def scenes(self) -> np.ndarray:
        """[N] index of each node's scene (into ``recordings``)."""
        ptr = getattr(self.batch, "ptr", None)
        return (np.zeros(self.n, dtype=np.int64) if ptr is None
                else np.repeat(np.arange(len(ptr) - 1), np.diff(ptr.numpy())))

    def absolute(self, name: str, horizon: int = 50) -> tuple[np.ndarray, np.ndarray]:
        """``(vehicle_id [N], mean positions [N, horizon, 2])`` in the canonical frame (last_pos + displacement)."""
        mu = self.raw[name][horizon][..., 0:2].numpy().astype(np.float64)
        return self.batch.vehicle_id.numpy(), self.batch.last_pos.numpy().astype(np.float64)[:, None] + mu


class OnlinePredictor:
    """Runs a set of predictors on the current scenes: one graph build per R_max, one forward pass each."""

    def __init__(self, predictors: Sequence, r_max: float | None = None) -> None:
        if not predictors:
            raise ValueError("OnlinePredictor needs at least one predictor")
        names = [p.name for p in predictors]
        if len(set(names)) != len(names):
            raise ValueError(f"predictor names must be unique, got {names}")
        self.predictors = list(predictors)
        model_r = {predictor_r_max(p) for p in predictors} - {None}
        self.default_r_max = r_max or (min(model_r) if model_r else DEFAULT_R_MAX_M)
        self.plain = all(type(p) in (ConstantVelocity, ConstantAcceleration) for p in predictors)
        self.timing: dict[str, float] = {"scenes": 0.0, **{p.name: 0.0 for p in predictors}}   # seconds

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.predictors]

    def scene_batch(self, windows: list[tuple[str, SceneWindow]], r_max: float) -> Data:
        """THE offline scene code (``build_scene``) per recording, batched (a single scene stays a Data); for
        baselines only (``plain``), its fields batched without PyG."""
        if self.plain:
            return plain_batch([scene_fields(w, r_max) for _, w in windows])
        scenes = [build_scene(w, r_max) for _, w in windows]
        return scenes[0] if len(scenes) == 1 else pyg_data().Batch.from_data_list(scenes)

    def r_max_of(self, predictor) -> float:
        return predictor_r_max(predictor) or self.default_r_max

    def scene_batches(self, windows: list[tuple[str, SceneWindow]]) -> dict[float, Data]:
        """One scene batch per distinct R_max among the predictors (predictors that share one share graphs)."""
        t0 = time.perf_counter()
        batches: dict[float, Data] = {}
        for p in self.predictors:
            r = self.r_max_of(p)
            if r not in batches:
                batches[r] = self.scene_batch(windows, r)
        self.timing["scenes"] += time.perf_counter() - t0
        return batches

    @torch.inference_mode()
    def forward(self, batches: dict[float, Data]) -> tuple[dict[str, dict[int, torch.Tensor]], dict[str, str]]:
        """``(raw outputs, failures)``: one forward pass per predictor on its batch. A predictor whose output
        is non-finite or that raises is reported in the failures (with the reason), never raised."""
        raw: dict[str, dict[int, torch.Tensor]] = {}
        failed: dict[str, str] = {}
        for p in self.predictors:
            t0 = time.perf_counter()
            try:
                out = p.predict(batches[self.r_max_of(p)])
                bad = [t for t in HORIZON_STEPS if t not in out or not bool(torch.isfinite(out[t]).all())]
                if bad:
                    failed[p.name] = f"non-finite or missing output for horizon(s) {bad}"
                    continue
                raw[p.name] = {t: out[t].detach().float().cpu() for t in HORIZON_STEPS}
            except Exception as exc:   # one failed forward pass must not stop the run: logged and skipped
                failed[p.name] = f"{type(exc).__name__}: {exc}"
            finally:
                self.timing[p.name] += time.perf_counter() - t0
        return raw, failed

    def tick(self, windows: list[tuple[str, SceneWindow]], batches: dict[float, Data], raw: dict, failed: dict,
             frame: int = -1) -> TickPrediction:
        """The ``TickPrediction`` of ``forward``'s outputs on ``scene_batches(windows)``."""
        batch = batches.get(self.default_r_max) or next(iter(batches.values()))
        lane = np.concatenate([w.hist[:, -1, HIST_FIELDS.index("lane")] for _, w in windows]).astype(np.int64)
        return TickPrediction(frame=frame, batch=batch, recordings=[n for n, _ in windows], raw=raw,
                              failed=failed, lane=lane)

    def predict(self, windows: list[tuple[str, SceneWindow]], frame: int = -1) -> TickPrediction | None:
        """Predictions of every predictor for the given windows; None when no vehicle has a full history."""
        if not windows:
            return None
        batches = self.scene_batches(windows)
        return self.tick(windows, batches, *self.forward(batches), frame=frame)


# ------------------------------------------------------------------------------------- predictor loading
LABEL = re.compile(r"[a-z][a-z0-9_-]*")   # a predictor's name: a key of metrics.json and a table row


def sibling_checkpoint(reference: Path, kind: str) -> Path | None:
    """The ablation checkpoint stored beside the reference one (several names are tried, first wins)."""
    if kind == "lagat":
        return reference
    stem = reference.name.replace("lagat", kind)
    for name in dict.fromkeys([stem, MODEL_FILES[kind], f"{kind}.pt", f"{kind}_finetuned.pt"]):
        p = reference.parent / name
        if p.is_file() and name != reference.name:   # a name without "lagat" (best.pt) is the reference itself
            return p
    return None


def resolve_predictors(names: Sequence[str] | None, checkpoint: Path) -> list[tuple[str, Path | str | None]]:
    """``[(name, checkpoint, or a predictor of one's own as its "module.path:attribute", or None for a
    baseline)]``.

    ``names=None`` (the CLI default) = every model whose checkpoint exists (LA-GAT from ``checkpoint``,
    the ablations beside it) plus cv and ca. ``"lstm=FILE"`` names a model's checkpoint explicitly, and
    ``"LABEL=FILE"`` adds a checkpoint under a name of one's own (its model kind is read from the file), so
    two checkpoints of one model — say the reference and a λ₂ variant — are scored on the same ticks and
    paired in one run; ``"LABEL=module.path:attribute"`` (no existing file: ``lagat.predictors.is_import_spec``)
    adds a predictor of one's own, imported and checked by ``load_predictors``. Naming a model whose checkpoint
    is missing, or one name twice, is an error.
    """
    if names is None:
        out: list[tuple[str, Path | None]] = []
        for kind in MODEL_FILES:
            p = sibling_checkpoint(checkpoint, kind)
            if p is not None and p.is_file():
                out.append((kind, p))
        return out + [(b, None) for b in BASELINES]
    out = []
    for raw in names:
        name, _, path = raw.strip().partition("=")
        name = name.strip().lower()
        if path and is_import_spec(path.strip()):    # "LABEL=module.path:attribute": a predictor of one's own
            if name in (*MODEL_FILES, *BASELINES, GROUND_TRUTH) or not LABEL.fullmatch(name):
                raise PredictorError(f"predictor {raw!r}: a predictor of one's own takes a label of its own: a "
                                     f"letter, then letters, digits, '_' or '-', no built-in predictor's name "
                                     f"(e.g. mine={path.strip()})")
            out.append((name, path.strip()))
        elif path:                     # "kind=FILE" or "LABEL=FILE": an explicit checkpoint
            if name in BASELINES or not LABEL.fullmatch(name) or name == GROUND_TRUTH:
                raise ValueError(f"predictor {raw!r}: a checkpoint takes a model name ({', '.join(MODEL_FILES)}) or "
                                 f"a label: a letter, then letters, digits, '_' or '-' "
                                 f"(not {', '.join(BASELINES)} or {GROUND_TRUTH})")
            if not Path(path).is_file():
                raise FileNotFoundError(f"predictor {name!r}: checkpoint {path} not found")
            out.append((name, Path(path)))
        elif name in BASELINES:
            out.append((name, None))
        elif name in MODEL_FILES:
            p = sibling_checkpoint(checkpoint, name)
            if p is None or not p.is_file():
                raise FileNotFoundError(f"predictor {name!r}: no checkpoint found (looked for "
                                        f"{checkpoint if name == 'lagat' else checkpoint.parent / MODEL_FILES[name]})")
            out.append((name, p))
        else:
            raise ValueError(f"unknown predictor {raw!r}; choose from {', '.join((*MODEL_FILES, *BASELINES))} "
                             f"or give LABEL=CHECKPOINT or LABEL=module.path:attribute")
    twice = sorted({n for n, _ in out if [m for m, _ in out].count(n) > 1})
    if twice:
        raise ValueError(f"predictor name(s) {', '.join(twice)} given twice; give each checkpoint its own label")
    return out


def load_predictors(spec: list[tuple[str, Path | str | None]]) -> list:
    """Load each predictor (checkpoints are validated by lagat.checkpoint: a feature-layout mismatch raises
    ``CheckpointError`` here, before any simulation starts; a predictor of one's own is imported and checked on
    a synthetic scene by ``lagat.predictors.import_predictor``, which raises ``PredictorError``). A model's name
    promises its kind: ``lstm=FILE`` holding an LA-GAT would put LA-GAT's figures in the LSTM-only row, so it is
    refused (a label is the way)."""
    from lagat.predictors import load_predictor
    out = []
    for name, path in spec:
        p = load_predictor(name if path is None else path, name=name)
        kind = getattr(getattr(p, "model", None), "config", None)
        if name in MODEL_FILES and kind is not None and kind.kind != name:
            from lagat.checkpoint import CheckpointError     # a model was loaded: its module is imported
            raise CheckpointError(f"predictor {name!r}: {path} holds a {kind.kind!r} model, not {name!r}; score it "
                                  f"under a label of its own (e.g. mine={path})")
        p.name = name
        out.append(p)
    return out


def set_torch_threads(threads: int | None) -> int:
    """Intra-op threads for the online forward passes; 1 by default because SUMO shares the process and
    a second thread only pays off for scenes much larger than a merge zone's (measured in the bench); with
    more, ``lagat.omp.passive_omp_wait`` (the CLIs call it before torch loads) keeps idle pool threads from spinning."""
    n = 1 if threads is None else max(1, int(threads))
    torch.set_num_threads(n)
    return n
