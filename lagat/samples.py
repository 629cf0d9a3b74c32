"""Samples: canonical tables -> scene graphs at each prediction time, vehicle-level splits, cache.

At every prediction frame t on the stride grid (``frame % stride == 0``) the nodes are the vehicles whose
last 30 frames t-29..t are present (one gap-free segment), their targets are frames t+1..t+50 of the same
track, and ``fut_mask`` marks the future frames actually present (short futures are masked, not dropped).

Stride: the paper samples every ``step_sample = 300`` (undefined unit; ~700-800 batches of 32 per NGSIM
epoch). We default to 10 frames (one scene per second of each recording): adjacent scenes still share
two thirds of their history, and the value is a setting that is part of the cache key.

Splits are by vehicle, keyed by (location, recording, vehicle_id), seeded, and stored with the processed
dataset. Every vehicle stays in every graph as context; the split only decides ``target_mask``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch_geometric.data import Data
from tqdm import tqdm

from .atomic import atomic_torch_save
from .cache import DATASET_CACHE
from .features import N_NODE_FEATURES
from .provenance import file_digest
from . import harmonise
from .readers import ReaderOptions, default_location, read_tables
from .report import DataError, DataReport, require_file
from .scene import HIST_FIELDS, T_FUT, SceneWindow, build_scene
from .schema import T_OBS, TRACK_KEY
from .textfile import inner_name

CACHE_VERSION = 1
SPLITS: dict[str, tuple[tuple[str, float], ...]] = {
    "70/15/15": (("train", 0.70), ("val", 0.15), ("test", 0.15)),
    "70/30": (("train", 0.70), ("val", 0.30)),
}
R_MAX_PERCENTILE = 95.0
NODE_KEYS = ("hist", "last_pos", "last_vel", "last_acc", "fut", "fut_mask", "length", "width", "vehicle_id")


def assign_splits(df: pd.DataFrame, split: str = "70/15/15", seed: int = 0) -> pd.DataFrame:
    """Seeded vehicle-level split: one row per (location, recording, vehicle_id) with its ``part`` code."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, not {split!r}")
    keys = df[TRACK_KEY].drop_duplicates().sort_values(TRACK_KEY, kind="stable").reset_index(drop=True)
    n = len(keys)
    perm = np.random.default_rng(seed).permutation(n)
    cuts = np.rint(np.cumsum([f for _, f in SPLITS[split]]) * n).astype(int)
    cuts[-1] = n
    part = np.zeros(n, dtype=np.int8)
    part[perm] = np.searchsorted(cuts, np.arange(n), side="right").astype(np.int8)
    keys["part"] = part
    return keys


def compute_r_max(df: pd.DataFrame, in_train: np.ndarray) -> float:
    """95th percentile of recorded leader gaps (leader present, gap > 0) of the training vehicles."""
    gap = df["leader_gap"].to_numpy(dtype=float)
    ok = in_train & (df["leader_id"].to_numpy() != 0) & (gap > 0) & np.isfinite(gap)
    if not ok.any():
        raise DataError("cannot compute R_max (the 95th percentile of the training vehicles' leader gaps): no "
                        "training vehicle follows another; record more traffic, or fine-tune from a checkpoint "
                        "(--init), whose R_max is kept (in the API: r_max=)")
    return float(np.percentile(gap[ok], R_MAX_PERCENTILE))


def scene_count(df: pd.DataFrame, stride: int) -> int:
    """Number of prediction times (scenes) `scene_windows` yields for this table."""
    return len(_scene_index(harmonise.sort_tracks(df), stride)[2]) - 1


def _scene_index(df: pd.DataFrame, stride: int):
    """Node rows (sorted by recording, frame, vehicle), scene bounds, and a code per (track, segment)."""
    n = len(df)
    code = df.groupby(TRACK_KEY, sort=False, observed=True).ngroup().to_numpy(np.int64)
    seg = df["segment"].to_numpy(np.int64)
    frame = df["frame"].to_numpy(np.int64)
    new_seg = np.r_[True, (code[1:] != code[:-1]) | (seg[1:] != seg[:-1])]
    seg_start = np.maximum.accumulate(np.where(new_seg, np.arange(n), 0))
    pos_in_seg = np.arange(n) - seg_start
    node = np.flatnonzero((pos_in_seg >= T_OBS - 1) & (frame % stride == 0))
    rec = df.groupby(["location", "recording"], sort=False, observed=True).ngroup().to_numpy(np.int64)
    node = node[np.lexsort((df["vehicle_id"].to_numpy()[node], frame[node], rec[node]))]
    scene_key = rec[node] * (int(frame.max()) + 1) + frame[node] if n else node
    bounds = np.r_[0, np.flatnonzero(np.diff(scene_key)) + 1, len(node)] if len(node) else np.zeros(1, int)
    piece = np.cumsum(new_seg) - 1
    return piece, node, bounds, rec, frame


def scene_windows(df: pd.DataFrame, stride: int, chunk_scenes: int = 2000):
    """Yield (recording_index, frame, SceneWindow, node_rows) per prediction time, vectorised per chunk.

    ``df`` is a harmonised table (canonical columns + ``segment``); ``node_rows`` index the table sorted by
    track and frame (``harmonise.sort_tracks(df)``). Histories and futures are gathered ``chunk_scenes``
    scenes at a time, which bounds memory on large datasets.
    """
    df = harmonise.sort_tracks(df)
    n = len(df)
    if n == 0:
        return
    piece, node, bounds, rec, frame = _scene_index(df, stride)
    cols = {f: df[f].to_numpy(dtype=np.float64) for f in HIST_FIELDS}
    xy = df[["x", "y"]].to_numpy(dtype=np.float64)
    cur_all = {c: df[c].to_numpy() for c in ("vehicle_id", "length", "width", "is_merge_lane", "leader_id",
                                             "follower_id", "leader_gap")}
    # future rows of the same track segment via a sorted composite key piece * span + frame: after a gap longer
    # than the readers fill the id may be another vehicle (NGSIM re-uses ids), so the future ends there
    span = int(frame.max() - frame.min()) + T_FUT + 2
    key = piece * span + (frame - frame.min())
    for c0 in range(0, len(bounds) - 1, chunk_scenes):
        c1 = min(c0 + chunk_scenes, len(bounds) - 1)
        nodes = node[bounds[c0]:bounds[c1]]
        hist_rows = nodes[:, None] + np.arange(-(T_OBS - 1), 1)[None, :]
        hist = np.stack([cols[f][hist_rows] for f in HIST_FIELDS], axis=-1)
        q = key[nodes][:, None] + np.arange(1, T_FUT + 1)[None, :]
        at = np.clip(np.searchsorted(key, q), 0, n - 1)
        fmask = key[at] == q
        future = np.where(fmask[..., None], xy[at], 0.0)
        cur = {c: v[nodes] for c, v in cur_all.items()}
        for s in range(c0, c1):
            a, b = bounds[s] - bounds[c0], bounds[s + 1] - bounds[c0]
            w = SceneWindow(
                vehicle_id=cur["vehicle_id"][a:b].astype(np.int64), hist=hist[a:b],
                length=cur["length"][a:b], width=cur["width"][a:b], is_merge_lane=cur["is_merge_lane"][a:b],
                leader_id=cur["leader_id"][a:b], follower_id=cur["follower_id"][a:b],
                leader_gap=cur["leader_gap"][a:b], future=future[a:b], future_mask=fmask[a:b])
            yield int(rec[nodes[a]]), int(frame[nodes[a]]), w, nodes[a:b]


def build_packed(df: pd.DataFrame, part_of_row: np.ndarray, stride: int, r_max: float,
                 progress: bool = True) -> dict[str, torch.Tensor]:
    """All scenes of a table, packed as concatenated tensors + offsets (compact, one file, weights_only).

    ``df`` sorted by track and frame (``harmonise.sort_tracks``); ``part_of_row`` aligned with it."""
    datas, split_codes, recs, frames = [], [], [], []
    it = scene_windows(df, stride)
    total = scene_count(df, stride)
    for rec, frame, w, rows in tqdm(it, total=total, desc="scenes", unit="scene",
                                    disable=None if progress else True):
        split_codes.append(torch.from_numpy(part_of_row[rows].astype(np.int8)))
        datas.append(build_scene(w, r_max))
        recs.append(rec)
        frames.append(frame)
    n_nodes = torch.tensor([d.num_nodes for d in datas], dtype=torch.long)
    n_edges = torch.tensor([d.edge_index.shape[1] for d in datas], dtype=torch.long)
    zero = torch.zeros(1, dtype=torch.long)
    packed = {k: torch.cat([getattr(d, k) for d in datas]) for k in NODE_KEYS} if datas else _empty_nodes()
    packed["edge_index"] = torch.cat([d.edge_index for d in datas], 1) if datas else torch.zeros(2, 0).long()
    packed["edge_attr"] = torch.cat([d.edge_attr for d in datas]) if datas else torch.zeros(0, 5)
    packed["split_code"] = torch.cat(split_codes) if datas else torch.zeros(0, dtype=torch.int8)
    packed["node_ptr"] = torch.cat([zero, n_nodes.cumsum(0)])
    packed["edge_ptr"] = torch.cat([zero, n_edges.cumsum(0)])
    packed["scene_recording"] = torch.tensor(recs, dtype=torch.long)
    packed["scene_frame"] = torch.tensor(frames, dtype=torch.long)
    return packed


def _empty_nodes() -> dict[str, torch.Tensor]:
    """Zero-node fields of their real shapes, so data too short for one window read as an empty dataset (and
    the callers' "no scenes" errors) instead of failing on a missing dimension."""
    z = lambda *shape, dtype=torch.float32: torch.zeros(0, *shape, dtype=dtype)  # noqa: E731
    return {"hist": z(T_OBS, N_NODE_FEATURES), "last_pos": z(2), "last_vel": z(2), "last_acc": z(2),
            "fut": z(T_FUT, 2), "fut_mask": z(T_FUT, dtype=torch.bool), "length": z(), "width": z(),
            "vehicle_id": z(dtype=torch.long)}


class SceneDataset:
    """Scenes of a processed dataset; ``scenes(part)`` gives the Data list whose targets are that part."""

    def __init__(self, packed: dict, parts: tuple[str, ...], r_max: float, report: DataReport,
                 provenance: dict, split_table: pd.DataFrame, recordings: list[str]):
        self.packed = packed
        self.parts = parts
        self.r_max = float(r_max)
        self.report = report
        self.provenance = provenance
        self.split_table = split_table
        self.recordings = recordings

    def __len__(self) -> int:
        return len(self.packed["scene_frame"])

    def scene_indices(self, name: str) -> np.ndarray:
        """Scenes with at least one target of part ``name`` that has a future frame."""
        code = self._code(name)
        p = self.packed
        has = ((p["split_code"] == code) & p["fut_mask"].any(1)).numpy().astype(np.int64)
        ptr = p["node_ptr"].numpy()
        counts = np.add.reduceat(has, ptr[:-1]) if len(has) else np.zeros(len(self), np.int64)
        counts[ptr[1:] == ptr[:-1]] = 0
        return np.flatnonzero(counts > 0)

    def scene(self, s: int, name: str | None = None) -> Data:
        """One scene as a Data object; ``target_mask`` = nodes of part ``name`` (all nodes when None)."""
        p = self.packed
        a, b = int(p["node_ptr"][s]), int(p["node_ptr"][s + 1])
        ea, eb = int(p["edge_ptr"][s]), int(p["edge_ptr"][s + 1])
        fields = {k: p[k][a:b] for k in NODE_KEYS}
        target = torch.ones(b - a, dtype=torch.bool) if name is None else p["split_code"][a:b] == self._code(name)
        return Data(edge_index=p["edge_index"][:, ea:eb], edge_attr=p["edge_attr"][ea:eb], target_mask=target,
                    num_nodes=b - a, **fields)

    def scenes(self, name: str) -> list[Data]:
        return [self.scene(int(s), name) for s in self.scene_indices(name)]

    def summary(self) -> dict:
        """Counts per part: scenes, target nodes, target future frames."""
        out = {"scenes": len(self), "nodes": int(len(self.packed["split_code"])), "r_max_m": self.r_max}
        for name in self.parts:
            tgt = self.packed["split_code"] == self._code(name)
            out[name] = {"vehicles": int((self.split_table["part"] == name).sum()),
                         "scenes": int(len(self.scene_indices(name))),
                         "target_nodes": int(tgt.sum()),
                         "target_future_frames": int(self.packed["fut_mask"][tgt].sum())}
        return out

    def _code(self, name: str) -> int:
        if name not in self.parts:
            raise KeyError(f"part {name!r} not in this split {self.parts}")
        return self.parts.index(name)


# ------------------------------------------------------------------------------------------- loading
CODE_MODULES = ("readers", "harmonise", "quality", "features", "graph", "scene", "samples", "schema", "formats")


def code_fingerprint() -> str:
    """sha256 of the data-layer sources: a code change invalidates cached scenes instead of serving stale ones."""
    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in CODE_MODULES:
        h.update((here / f"{name}.py").read_bytes())
    return h.hexdigest()[:16]


def _jsonable(obj):
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def load_dataset(paths, format: str | None = None, stride: int = 10, split: str = "70/15/15",
                 split_seed: int = 0, r_max: float | None = None,
                 cache_dir: str | os.PathLike | None = DATASET_CACHE, reader_options: dict | None = None,
                 progress: bool = True) -> SceneDataset:
    """Read, harmonise, split and build scenes (docs/ARCHITECTURE.md), cached by source sha256 + settings in
    ``cache_dir`` (default the user's cache, ``lagat.cache.dataset_cache_dir``; None: no cache)."""
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if not paths:
        raise ValueError("load_dataset needs at least one path")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, not {stride}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, not {split!r}")
    reader_options = dict(reader_options or {})
    ReaderOptions(**{k: v for k, v in reader_options.items()})  # validate option names early
    for p in paths:
        require_file(p)
    settings = {"format": format, "stride": int(stride), "split": split, "split_seed": int(split_seed),
                "r_max": None if r_max is None else float(r_max), "reader_options": _jsonable(reader_options),
                "cache_version": CACHE_VERSION, "code": code_fingerprint()}
    files = [{"path": str(p), "sha256": file_digest(p)["sha256"]} for p in paths]
    # the readers take a file's location and recording from its path (site table, lane roles): part of the key
    named = [[default_location(p), inner_name(p).stem] for p in paths]
    key = hashlib.sha256(json.dumps({"files": [f["sha256"] for f in files], "named": named, **settings},
                                    sort_keys=True, default=str).encode()).hexdigest()
    cache_file = Path(cache_dir) / f"scenes-{key[:20]}.pt" if cache_dir is not None else None
    parts = tuple(n for n, _ in SPLITS[split])
    if cache_file is not None and cache_file.is_file():
        try:
            blob = torch.load(cache_file, weights_only=True)
        except Exception as exc:       # truncated / corrupt (e.g. the disk filled): rebuild it, say so
            warnings.warn(f"{cache_file}: unreadable dataset cache ({exc.__class__.__name__}), rebuilding it")
            blob = {}
        if isinstance(blob, dict) and blob.get("key") == key:
            return _from_blob(blob, parts)
    df, report = read_tables(paths, format, reader_options)
    table = assign_splits(df, split, split_seed)
    part_of_row = df[TRACK_KEY].merge(table, on=TRACK_KEY, how="left")["part"].to_numpy(np.int8)
    try:
        rmax = float(r_max) if r_max is not None else compute_r_max(df, part_of_row == 0)
    except DataError as exc:
        raise DataError(f"{', '.join(map(str, paths))}: {exc}") from exc
    packed = build_packed(df, part_of_row, stride, rmax, progress)
    recordings = (df["location"].astype(str) + "/" + df["recording"].astype(str)).drop_duplicates().tolist()
    provenance = {"files": files, "settings": settings, "cache_key": key,
                  "r_max_source": "given" if r_max is not None else f"p{R_MAX_PERCENTILE:g} train leader gaps"}
    blob = {"key": key, "packed": packed, "r_max": rmax, "report": report.to_dict(), "provenance": provenance,
            "recordings": recordings,
            "split_table": {"location": table["location"].astype(str).tolist(),
                            "recording": table["recording"].astype(str).tolist(),
                            "vehicle_id": torch.from_numpy(table["vehicle_id"].to_numpy(np.int64).copy()),
                            "part": torch.from_numpy(table["part"].to_numpy(np.int8).copy())}}
    if cache_file is not None:
        try:
            atomic_torch_save(blob, cache_file)
        except OSError as exc:      # a cache is only a shortcut: one that cannot be written (read-only home) costs none
            warnings.warn(f"{cache_file}: dataset cache not written ({exc.strerror or exc}); the scenes are "
                          "built again next time (--cache-dir / $LAGAT_CACHE_DIR: a writable folder)")
    return _from_blob(blob, parts)


def _from_blob(blob: dict, parts: tuple[str, ...]) -> SceneDataset:
    st = blob["split_table"]
    table = pd.DataFrame({"location": pd.array(st["location"], dtype="string"),
                          "recording": pd.array(st["recording"], dtype="string"),
                          "vehicle_id": st["vehicle_id"].numpy(),
                          "part": np.asarray(parts, dtype=object)[st["part"].numpy()]})
    return SceneDataset(blob["packed"], parts, blob["r_max"], DataReport.from_dict(blob["report"]),
                        blob["provenance"], table, blob["recordings"])
