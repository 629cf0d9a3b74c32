"""Benchmarks CLI: ``python -m lagat.bench graphs`` and ``python -m lagat.bench train ...``.

``graphs`` prints the median time to build one scene graph with edge features for 100 vehicles (target
<= 1 ms on one core) and the dataset build throughput (rows/s) on a synthetic 1M-row NGSIM .txt file
generated in a temp dir. Figures are measured on the machine that runs it; nothing is asserted.
``train`` hands over to ``lagat.train_bench.main(argv)`` (the model part's benchmark).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from .cli_checks import interrupted, refuse_below_one
from .cache import add_cache_dir_argument
from .omp import parse_before_torch
from .reader_args import add_reader_arguments
from .readers import FORMATS
from .formats import FEET, NGSIM_TXT_COLUMNS
from .report import DataError
from .schema import DT, MODEL_KINDS, T_OBS

LANE_WIDTH_M = 3.7


def synthetic_traffic(n_vehicles: int, n_lanes: int = 5, road_m: float = 600.0, frames: int = 9000,
                      seed: int = 0, lane_change_share: float = 0.2) -> pd.DataFrame:
    """A 10 Hz multi-lane table (SI, centre positions): constant speeds, some single lane changes.

    Columns: vehicle_id, frame, x, y, v, a, lane, length, width, vclass. Vehicles enter at x = 0 at random
    frames and leave at ``road_m`` or at the end of the recording. Vectorised over all rows.
    """
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(12.0, 30.0, n_vehicles)
    enter = rng.integers(0, frames, n_vehicles)
    n_frames = np.minimum(np.ceil(road_m / (v0 * DT)).astype(np.int64), frames - enter)
    vid = np.repeat(np.arange(1, n_vehicles + 1), n_frames)
    k = np.arange(n_frames.sum()) - np.repeat(np.cumsum(n_frames) - n_frames, n_frames)
    frame = np.repeat(enter, n_frames) + k
    v = np.repeat(v0, n_frames)
    x = k * DT * v
    lane0 = rng.integers(1, n_lanes, n_vehicles)
    change_at = np.where(rng.random(n_vehicles) < lane_change_share, rng.integers(40, 200, n_vehicles), 10**9)
    lane = np.repeat(lane0, n_frames) + (k >= np.repeat(change_at, n_frames))
    y = (lane - 0.5) * LANE_WIDTH_M
    length = np.repeat(rng.uniform(4.0, 5.5, n_vehicles), n_frames)
    return pd.DataFrame({"vehicle_id": vid, "frame": frame + 1, "x": x, "y": y, "v": v, "a": np.zeros(len(vid)),
                         "lane": lane.astype(np.int64), "length": length, "width": np.full(len(vid), 1.9),
                         "vclass": np.full(len(vid), 2)})


def write_ngsim_txt(table: pd.DataFrame, path: Path, t0_ms: int = 1_118_846_979_700) -> None:
    """Write a synthetic SI table in the 18-column NGSIM .txt layout (feet, FRONT centre, ms clock)."""
    from .harmonise import derive_neighbours

    t = table.assign(location="synthetic", recording="r")
    t = derive_neighbours(t)
    total = t.groupby("vehicle_id")["frame"].transform("size")
    front = t["x"] + t["length"] / 2
    speed = t["v"].to_numpy()
    headway_s = np.where(t["leader_id"] != 0, t["leader_gap"] / np.maximum(speed, 0.1), 0.0)
    out = pd.DataFrame({
        "Vehicle_ID": t["vehicle_id"], "Frame_ID": t["frame"], "Total_Frames": total,
        "Global_Time": t0_ms + 100 * t["frame"], "Local_X": (t["y"] / FEET).round(3),
        "Local_Y": (front / FEET).round(3), "Global_X": 0.0, "Global_Y": 0.0,
        "v_Length": (t["length"] / FEET).round(2), "v_Width": (t["width"] / FEET).round(2),
        "v_Class": t["vclass"], "v_Vel": (t["v"] / FEET).round(2), "v_Acc": (t["a"] / FEET).round(2),
        "Lane_ID": t["lane"], "Preceding": t["leader_id"], "Following": t["follower_id"],
        "Space_Headway": (t["leader_gap"] / FEET).round(2), "Time_Headway": np.round(headway_s, 2),
    })[NGSIM_TXT_COLUMNS]
    out.to_csv(path, sep=" ", header=False, index=False)


def bench_scene_graph(n_vehicles: int = 100, repeats: int = 300, seed: int = 0) -> dict:
    """Median build_scene / build_edges time for one scene of ``n_vehicles`` on a 5-lane, 300 m stretch."""
    import torch

    from .graph import build_edges
    from .scene import SceneWindow, build_scene

    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    lane = rng.integers(1, 6, n_vehicles)
    x0 = rng.uniform(0, 300, n_vehicles)
    v = rng.uniform(15, 30, n_vehicles)
    k = np.arange(T_OBS) - (T_OBS - 1)
    x = x0[:, None] + v[:, None] * k[None] * DT
    y = np.broadcast_to(((lane - 0.5) * LANE_WIDTH_M)[:, None], x.shape)
    hist = np.stack([x, y, np.broadcast_to(v[:, None], x.shape), np.zeros_like(x),
                     np.broadcast_to(lane[:, None], x.shape).astype(float), np.full_like(x, 5.0)], axis=-1)
    ids = np.arange(1, n_vehicles + 1)
    leader = np.where(rng.random(n_vehicles) < 0.8, rng.permutation(ids), 0)
    w = SceneWindow(vehicle_id=ids, hist=hist, length=np.full(n_vehicles, 4.5), width=np.full(n_vehicles, 1.9),
                    is_merge_lane=lane == 5, leader_id=leader, follower_id=np.zeros(n_vehicles, np.int64),
                    leader_gap=np.zeros(n_vehicles), future=np.zeros((n_vehicles, 50, 2)),
                    future_mask=np.ones((n_vehicles, 50), bool))
    r_max = 40.0
    times_scene, times_edges = [], []
    for _ in range(20):
        build_scene(w, r_max)
    for _ in range(repeats):
        t0 = time.perf_counter()
        d = build_scene(w, r_max)
        times_scene.append(time.perf_counter() - t0)
    pos = hist[:, -1, :2]
    lidx = np.full(n_vehicles, -1)
    for _ in range(repeats):
        t0 = time.perf_counter()
        build_edges(pos, v, lane, lane == 5, lidx, lidx, r_max)
        times_edges.append(time.perf_counter() - t0)
    return {"vehicles": n_vehicles, "edges": int(d.edge_index.shape[1]), "repeats": repeats,
            "build_scene_median_ms": 1e3 * float(np.median(times_scene)),
            "build_scene_p90_ms": 1e3 * float(np.percentile(times_scene, 90)),
            "build_edges_median_ms": 1e3 * float(np.median(times_edges))}


def bench_dataset(n_rows: int = 1_000_000, seed: int = 0) -> dict:
    """Throughput of reading + harmonising and of building all scenes, on a synthetic NGSIM .txt file."""
    from .readers import read_trajectories
    from .samples import assign_splits, build_packed, compute_r_max
    from .schema import TRACK_KEY

    n_veh = max(int(n_rows / 300), 10)
    table = synthetic_traffic(n_veh, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trajectories-synthetic.txt"
        t0 = time.perf_counter()
        write_ngsim_txt(table, path)
        t_write = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6
        t0 = time.perf_counter()
        df, report = read_trajectories(path, location="us-101")
        t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    splits = assign_splits(df)
    part = df[TRACK_KEY].merge(splits, on=TRACK_KEY, how="left")["part"].to_numpy(np.int8)
    r_max = compute_r_max(df, part == 0)
    packed = build_packed(df, part, stride=10, r_max=r_max, progress=True)
    t_scenes = time.perf_counter() - t0
    rows = report.rows_read
    return {"rows": rows, "file_mb": round(size_mb, 1), "write_s": round(t_write, 2),
            "read_harmonise_s": round(t_read, 2), "read_harmonise_rows_per_s": round(rows / t_read),
            "scenes": int(len(packed["scene_frame"])), "nodes": int(len(packed["split_code"])),
            "edges": int(packed["edge_index"].shape[1]), "r_max_m": round(r_max, 2),
            "build_scenes_s": round(t_scenes, 2), "total_rows_per_s": round(rows / (t_read + t_scenes))}


def train_parser() -> argparse.ArgumentParser:
    """``python -m lagat.bench train`` (``lagat.train_bench``): here, torch-free, so that ``--help``, a usage error
    and the OpenMP wait policy (``lagat.omp.parse_before_torch``) come before torch loads."""
    p = argparse.ArgumentParser(prog="python -m lagat.bench train",
                                description="Training benchmark (``python -m lagat.bench train``; also "
                                            "``python -m lagat.train_bench``).")
    p.add_argument("--data", nargs="*", default=None)
    p.add_argument("--format", choices=FORMATS, default=None, help="of --data (default: detected from the content)")
    p.add_argument("--stride", type=int, default=10)
    add_cache_dir_argument(p)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--batches", type=int, default=6)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--vehicles", type=int, default=40, help="vehicles per synthetic scene")
    p.add_argument("--model", choices=MODEL_KINDS, default="lagat")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: $LAGAT_THREADS or all cores)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    add_reader_arguments(p)         # for --data, as lagat.train reads it
    return p


def without_separator(argv: list[str]) -> list[str]:
    """``argv`` less a leading ``--``: `python -m lagat.bench train -- --data ...` (argparse REMAINDER quirk)."""
    return argv[1:] if argv[:1] == ["--"] else argv


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it;
    ``train`` carries ``train_parser``'s flags, which ``main`` parses itself before torch loads."""
    parser = argparse.ArgumentParser(prog="python -m lagat.bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("graphs", help="scene-graph build time and dataset build throughput")
    g.add_argument("--vehicles", type=int, default=100)
    g.add_argument("--repeats", type=int, default=300)
    g.add_argument("--rows", type=int, default=1_000_000, help="rows of the synthetic NGSIM file")
    g.add_argument("--json", action="store_true")
    g.set_defaults(subparser=g)     # its usage errors name the subcommand
    sub.add_parser("train", parents=[train_parser()], add_help=False,
                   help="training benchmark: python -m lagat.bench train --help (lagat.train_bench)")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train"]:
        parse_before_torch(train_parser(), without_separator(argv[1:]))     # before torch loads, with train_bench
        from . import train_bench  # lazily: the model part owns it

        return int(train_bench.main(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    refuse_below_one(args.subparser, args, "vehicles", "repeats", "rows")  # was a numpy traceback / unbound name
    printed = False
    try:
        graph = bench_scene_graph(args.vehicles, args.repeats)
        if not args.json:
            print(f"scene graph, {graph['vehicles']} vehicles, {graph['edges']} edges, 1 thread: "
                  f"build_scene median {graph['build_scene_median_ms']:.3f} ms (p90 "
                  f"{graph['build_scene_p90_ms']:.3f} ms; target <= 1 ms), build_edges median "
                  f"{graph['build_edges_median_ms']:.3f} ms", flush=True)
            printed = True
        data = bench_dataset(args.rows)
    except DataError as exc:        # too few rows for one leader gap in the training part
        print(f"error: --rows {args.rows}: too few rows to build a dataset ({exc})", file=sys.stderr)
        return 2
    except KeyboardInterrupt:       # was a traceback; the temporary NGSIM file goes with its folder either way
        return interrupted("the scene-graph line above is complete, the dataset build not measured" if printed
                           else "no figures printed")
    if args.json:
        print(json.dumps({"scene_graph": graph, "dataset": data}, indent=2))
    else:
        print(f"dataset build, {data['rows']} NGSIM rows ({data['file_mb']} MB): read+harmonise "
              f"{data['read_harmonise_s']} s = {data['read_harmonise_rows_per_s']:,} rows/s; scenes "
              f"{data['build_scenes_s']} s ({data['scenes']} scenes, {data['nodes']} nodes, {data['edges']} edges);"
              f" overall {data['total_rows_per_s']:,} rows/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
