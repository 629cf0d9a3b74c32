"""``python -m sim_bridge.record``: a run's trajectories as NGSIM .txt or UTE-style CSV (training data).

Layouts come from ``lagat.formats`` so that the readers of real data read these files unchanged:
- NGSIM (``--format ngsim``): the 18-column whitespace .txt of the original recordings, no header, feet,
  10 Hz; Local_X = lateral / Local_Y = longitudinal of the FRONT centre; Frame_ID from 1 (the run's first
  recorded frame, in every direction's file); Global_Time in
  ms = a recording base + 100·Frame_ID (so Global_Time − 100·Frame_ID identifies the recording);
  Total_Frames per vehicle; Space_Headway front-to-front in ft (0 = no leader); Time_Headway s
  = Space_Headway / v_Vel (as in the real data: 0 without leader, 9999.99 with a leader while stopped);
  Lane_ID from the lane metadata (NGSIM ids on us101/i80).
  A two-way site writes one file per direction (``<scenario>_seed<seed>_<carriageway>.txt``).
- UTE (``--format ute``): one CSV, metres, 24 fps by linear interpolation of positions/speeds (discrete
  fields — lane, leader/follower, leader distance, merge flag — from the nearest 10 Hz sample), vehicle
  centre, x along travel, y from the left edge; a Direction column splits a two-way site;
  LeaderDistance(m) is the front-to-front spacing like Space_Headway (0 = no leader).

By default it simulates the scenario (SSM device off: recording runs at SUMO-alone speed; ``--ssm`` keeps
it); ``--from-run DIR`` converts the trajectories of an existing run folder instead.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from lagat.atomic import WriteError, atomic_write, read_json
from lagat.cli_checks import interrupted, signal_of, stop_signals_interrupt, writable_out, write_failed
from lagat.formats import FEET, NGSIM_TIME_HEADWAY_STOPPED, NGSIM_TXT_COLUMNS, UTE_FPS, UTE_WRITE_COLUMNS
from lagat.provenance import file_digest
from sim_bridge import run_folder as rf
from sim_bridge.network import LaneMap
from sim_bridge.scenario import _string_problem, folder_name_problem, seed_problem

NGSIM_BASE_TIME_MS = 1_600_000_000_000   # 2020-09-13T12:26:40Z; recordings are offset from it by seed
_NGSIM_FMT = ["%d", "%d", "%d", "%d", "%.3f", "%.3f", "%.3f", "%.3f", "%.1f", "%.1f", "%d", "%.2f", "%.2f",
              "%d", "%d", "%d", "%.2f", "%.2f"]


# the trajectories.parquet columns each format's writer reads (``recording_files``; not location, lane_count)
RECORD_COLUMNS = {
    "ngsim": ("recording", "vehicle_id", "frame", "x", "y", "v", "a", "lane", "length", "width", "leader_id",
              "follower_id", "leader_gap", "vclass"),
    "ute": ("recording", "vehicle_id", "t", "x", "y", "v", "a", "lane", "length", "width", "leader_id",
            "follower_id", "leader_gap", "vclass", "is_merge_lane"),
}


class RecordError(ValueError):
    """Bad recording input (message names the file / column)."""


def _front_global(df: pd.DataFrame, lane_map: LaneMap | None, cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SUMO network coordinates (m) of the front centre, by inverting the canonical transform."""
    front_x = df["x"].to_numpy() + df["length"].to_numpy() / 2
    y = df["y"].to_numpy()
    if lane_map is None:
        return front_x, y
    p = lane_map.to_sumo(front_x, y, cw)
    return p[:, 0], p[:, 1]


def ngsim_table(df: pd.DataFrame, lane_map: LaneMap | None = None, base_ms: int = NGSIM_BASE_TIME_MS,
                cw: np.ndarray | None = None, first_frame: int | None = None) -> pd.DataFrame:
    """Canonical rows of ONE recording (10 Hz) → the 18 NGSIM columns in NGSIM units (Frame_ID 1 = canonical
    frame ``first_frame``, default the recording's first; the files of a two-way run share the run's)."""
    df = df.sort_values(["vehicle_id", "frame"], kind="stable").reset_index(drop=True)
    if len(df) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in NGSIM_TXT_COLUMNS})
    frame_id = (df["frame"] - (df["frame"].min() if first_frame is None else first_frame) + 1).to_numpy()
    total = df.groupby("vehicle_id")["frame"].transform("size").to_numpy()
    lead = df["leader_id"].to_numpy()
    gap = df["leader_gap"].to_numpy(dtype=float)
    has_lead = (lead > 0) & np.isfinite(gap)
    space = np.where(has_lead, gap, 0.0)          # canonical leader_gap is already front-to-front
    v = df["v"].to_numpy()
    # as the real files: 0 without a leader, 9999.99 behind one while standing, else spacing / speed
    time_hw = np.where(has_lead, NGSIM_TIME_HEADWAY_STOPPED, 0.0)
    ok = has_lead & (np.round(v / FEET, 2) > 0)        # moving as v_Vel (ft/s, 2 decimals) shows it
    time_hw[ok] = space[ok] / v[ok]
    cw_rows = cw if cw is not None else np.zeros(len(df), dtype=np.int64)
    gx, gy = _front_global(df, lane_map, cw_rows[: len(df)] if cw is not None else cw_rows)
    follower = df["follower_id"].to_numpy()
    return pd.DataFrame({
        "Vehicle_ID": df["vehicle_id"].to_numpy(), "Frame_ID": frame_id, "Total_Frames": total,
        "Global_Time": base_ms + 100 * frame_id,
        "Local_X": df["y"].to_numpy() / FEET,
        "Local_Y": (df["x"].to_numpy() + df["length"].to_numpy() / 2) / FEET,
        "Global_X": gx / FEET, "Global_Y": gy / FEET,
        "v_Length": df["length"].to_numpy() / FEET, "v_Width": df["width"].to_numpy() / FEET,
        "v_Class": df["vclass"].to_numpy(), "v_Vel": v / FEET, "v_Acc": df["a"].to_numpy() / FEET,
        "Lane_ID": df["lane"].to_numpy(), "Preceding": np.where(has_lead, lead, 0), "Following": follower,
        "Space_Headway": space / FEET, "Time_Headway": time_hw,
    }, columns=NGSIM_TXT_COLUMNS)


def write_ngsim_txt(path: Path, table: pd.DataFrame) -> None:
    """Whitespace-separated, no header, like the original NGSIM .txt files (atomic)."""
    atomic_write(path, lambda tmp: np.savetxt(tmp, table.to_numpy(dtype=float), fmt=_NGSIM_FMT, delimiter="  "))


def ute_table(df: pd.DataFrame, direction_of: dict[str, int], fps: float = UTE_FPS) -> pd.DataFrame:
    """Canonical rows (10 Hz, several recordings) → UTE columns at ``fps`` by per-track interpolation."""
    if len(df) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in UTE_WRITE_COLUMNS})
    df = df.sort_values(["recording", "vehicle_id", "t"], kind="stable").reset_index(drop=True)
    t0 = float(df["t"].min())
    rel_t = df["t"].to_numpy() - t0
    key = df["recording"].astype(str).to_numpy() + "#" + df["vehicle_id"].astype(str).to_numpy()
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], len(df)]
    cont = ["x", "y", "v", "a"]
    disc = ["lane", "length", "width", "vclass", "leader_id", "follower_id", "leader_gap", "is_merge_lane"]
    cvals = {c: df[c].to_numpy(dtype=float) for c in cont}
    dvals = {c: df[c].to_numpy() for c in disc}
    rec = df["recording"].astype(str).to_numpy()
    vid = df["vehicle_id"].to_numpy()
    parts: list[dict[str, np.ndarray]] = []
    for s, e in zip(starts, ends):
        tt = rel_t[s:e]
        k0, k1 = int(np.ceil(tt[0] * fps - 1e-6)), int(np.floor(tt[-1] * fps + 1e-6))
        if k1 < k0:
            continue
        frames = np.arange(k0, k1 + 1)
        grid = frames / fps
        near = s + np.clip(np.searchsorted(tt, grid - 0.05 + 1e-9), 0, e - s - 1)  # nearest 10 Hz sample
        part = {"vehicle_id": np.full(len(grid), vid[s]), "frame": frames, "time": grid,
                "direction": np.full(len(grid), direction_of.get(rec[s], 1))}
        for c in cont:
            part[c] = np.interp(grid, tt, cvals[c][s:e])
        for c in disc:
            part[c] = dvals[c][near]
        parts.append(part)
    cols = {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
    gap = np.asarray(cols["leader_gap"], dtype=float)
    out = pd.DataFrame({
        "VehicleID": cols["vehicle_id"], "Frame": cols["frame"], "Time(s)": np.round(cols["time"], 9),
        "x-axis position(m)": cols["x"], "y-axis position(m)": cols["y"], "Speed(m/s)": cols["v"],
        "Acceleration(m/s2)": cols["a"], "LaneID": cols["lane"], "VehicleLength(meter)": cols["length"],
        "VehicleWidth(meter)": cols["width"], "VehicleType": cols["vclass"], "LeaderID": cols["leader_id"],
        "FollowerID": cols["follower_id"], "LeaderDistance(m)": np.where(np.isfinite(gap), gap, 0.0),  # front-to-front
        "Direction": cols["direction"], "IsMergeLane": cols["is_merge_lane"].astype(int),
    })
    assert list(out.columns) == UTE_WRITE_COLUMNS, "UTE column order drifted from lagat.formats"
    # 0.1 mm / 0.1 mm/s is far below the simulation's own resolution and halves the file size
    metric = ["x-axis position(m)", "y-axis position(m)", "Speed(m/s)", "Acceleration(m/s2)",
              "VehicleLength(meter)", "VehicleWidth(meter)", "LeaderDistance(m)"]
    out[metric] = out[metric].round(4)
    return out.sort_values(["Frame", "VehicleID"], kind="stable").reset_index(drop=True)


def recording_files(traj: pd.DataFrame, lane_map: LaneMap | None, scenario: str, seed: int, fmt: str,
                    out_dir: Path) -> list[Path]:
    """Write the recording(s) of one run's canonical trajectories; return the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{scenario}_seed{seed}"
    cws = lane_map.carriageways if lane_map is not None else []
    suffix_of = {f"seed{seed}{lane_map.recording_suffix(c.index)}": c for c in cws} if lane_map else {}
    written: list[Path] = []
    if fmt == "ngsim":
        for k, (rec, part) in enumerate(sorted(traj.groupby("recording", sort=True), key=lambda t: t[0])):
            c = suffix_of.get(str(rec))
            cw = np.full(len(part), c.index if c is not None else 0, dtype=np.int64)
            base = NGSIM_BASE_TIME_MS + seed * 10_000_000 + (c.direction if c is not None else 1) * 1_000_000
            name = f"{stem}_{c.name}.txt" if (lane_map is not None and lane_map.two_way and c is not None) else f"{stem}.txt"
            path = out_dir / name
            # one clock for both directions: Frame_ID 1 is the run's first recorded frame, not this direction's
            write_ngsim_txt(path, ngsim_table(part, lane_map, base, cw, first_frame=int(traj["frame"].min())))
            written.append(path)
    elif fmt == "ute":
        direction_of = {rec: c.direction for rec, c in suffix_of.items()}
        path = out_dir / f"{stem}.csv"
        rf.atomic_write_df(path, ute_table(traj, direction_of))
        written.append(path)
    else:
        raise RecordError(f"unknown format {fmt!r} (valid: ngsim, ute)")
    return written


def _simulation_settings(config: dict) -> dict:
    return {k: v for k, v in config.items() if k not in rf.NON_SIMULATION_KEYS}


def network_match(recorded: dict, net_file: Path) -> str:
    """How the network a run recorded (its provenance ``inputs["network"]``) stands to ``net_file``: "same" (the
    same file unchanged, or a copy of it), "edited" (the same file, or the same site of ours, changed since) or
    "other" (another network, e.g. a ``merge.net.xml`` from another folder: the same stem gives the same name).
    Our sites' built nets go by their name, which holds the digest of their sources (the file carries
    netconvert's date); a user's net by its path and content."""
    path = Path(str(recorded.get("path", "")))
    if path.parent.name == "_build" and net_file.parent.name == "_build":
        if path.name == net_file.name:
            return "same"
        return "edited" if path.name.rsplit("-", 1)[0] == net_file.name.rsplit("-", 1)[0] else "other"
    if recorded.get("sha256") == file_digest(net_file)["sha256"]:
        return "same"
    return "edited" if path.resolve() == net_file.resolve() else "other"


def recorded_network(run_dir: Path) -> dict | None:
    """The network record of the run in ``run_dir`` (its provenance.json), None where there is no readable one."""
    try:
        net = json.loads((run_dir / rf.PROVENANCE_JSON).read_text())["inputs"]["network"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return net if isinstance(net, dict) and "path" in net else None


def current_recording(run_dir: Path, config: dict, fmt: str, out_dir: Path, net_file: Path) -> list[Path]:
    """The recording files already in ``out_dir`` if a complete run of this very configuration made them
    (its config.json equals ``config`` up to ``run_folder.NON_SIMULATION_KEYS``) on this very network
    (``network_match``) and with this very routes file (a ``--routes`` / ``routes_file`` is compared by content);
    [] when they must be recorded."""
    net = recorded_network(run_dir)
    try:
        stored = json.loads((run_dir / rf.CONFIG_JSON).read_text())
        partial = json.loads((run_dir / rf.METRICS_JSON).read_text()).get("partial", True)
        inputs = json.loads((run_dir / rf.PROVENANCE_JSON).read_text())["inputs"]
        same_net = net is not None and network_match(net, net_file) == "same"
        same_routes = not rf.changed_inputs(inputs, ["routes"])      # a --routes / routes_file edited in place
    except (OSError, ValueError, KeyError, TypeError):
        return []
    if partial or _simulation_settings(stored) != _simulation_settings(config) or not same_net or not same_routes:
        return []
    stem, ext = f"{config['name']}_seed{config['seed']}", ".txt" if fmt == "ngsim" else ".csv"
    files = sorted([*out_dir.glob(f"{stem}{ext}"), *out_dir.glob(f"{stem}_*{ext}")])
    if not files or any(p.with_suffix(p.suffix + ".PARTIAL").exists() for p in files):
        return []
    return files


def other_network_error(out_dir: Path, name: str, seed: int, net_file: Path, by_net: bool) -> str | None:
    """Why recording into ``out_dir`` is refused: it holds ``<name>_seed<seed>`` recorded (its run folder beside
    it) from another network, which this recording would replace; None when it does not. A recording is named
    after the net file's stem or the scenario's name, so two ``merge.net.xml`` of different folders meet there."""
    net = recorded_network(out_dir / f"{name}_seed{seed}_run")
    if net is None or network_match(net, net_file) != "other":
        return None
    named, rename = (("the --net file's stem", "rename one of the net files") if by_net else
                     ("the scenario's name", "give one scenario another name"))
    return (f"--out {out_dir} already holds {name}_seed{seed} recorded from {net['path']}, another network than "
            f"{net_file} (the name {name!r} is {named}); record into another --out, or {rename}")


def run_identity(cfg_d: object, cfg_path: Path) -> tuple[str, int, str, str]:
    """``(name, seed, net, source)`` of a run folder's ``config.json``, checked as a scenario file's keys: the name
    and seed name the recording's files under ``--out`` (a copied run folder's ``"name": "../x"`` wrote outside it)."""
    if not isinstance(cfg_d, dict):
        raise RecordError(f"{cfg_path}: expected a JSON object, got {type(cfg_d).__name__}")
    for key, problem in (("name", folder_name_problem), ("seed", seed_problem), ("net", _string_problem)):
        why = problem(cfg_d.get(key)) if key in cfg_d else "missing"
        if why:
            raise RecordError(f"{cfg_path}: key {key!r}: {why}")
    return cfg_d["name"], int(cfg_d["seed"]), cfg_d["net"], str(cfg_d.get("source", ""))


def main(argv: list[str] | None = None) -> int:
    with stop_signals_interrupt():      # a SIGTERM takes Ctrl-C's path (the run keeps its partial folder; exit 143)
        try:
            return _main(argv)
        except KeyboardInterrupt as exc:    # before the run, or converting it (the run folder is complete then)
            return interrupted("the recording is not written to the end", signal_of(exc))
        except WriteError as exc:           # a full disk: an earlier recording at that path stays as it was
            return write_failed(exc)


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it."""
    from sim_bridge.run import add_run_arguments

    parser = argparse.ArgumentParser(prog="python -m sim_bridge.record", description=__doc__.splitlines()[0])
    add_run_arguments(parser, recording=True)
    parser.add_argument("--format", choices=["ngsim", "ute"], required=True)
    parser.add_argument("--ssm", action="store_true", help="keep the SSM device on (slower)")
    parser.add_argument("--from-run", type=Path, help="convert an existing run folder instead of simulating")
    parser.add_argument("--skip-if-current", action="store_true",
                        help="do nothing if --out already holds this recording, made by a complete run of the same "
                             "scenario settings, network and routes file (an edited scenario, --net or --routes "
                             "file is recorded again)")
    return parser


def _main(argv: list[str] | None) -> int:
    """``main``'s body: check, simulate (or read ``--from-run``), convert."""
    from sim_bridge.run import check_room, config_from_args, interrupted_exit_code, run, was_interrupted
    from sim_bridge.scenario import ScenarioError, config_dict
    from sim_bridge.simulation import SimulationError, resolve_net
    from sim_bridge.network import load_lane_map

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.from_run:
        cfg_path = args.from_run / rf.CONFIG_JSON
        if not (args.from_run / rf.TRAJECTORIES).is_file() or not cfg_path.is_file():
            parser.exit(2, f"error: {args.from_run}: not a run folder (needs {rf.TRAJECTORIES} and {rf.CONFIG_JSON})\n")
        try:        # a damaged config.json / metrics.json was a JSONDecodeError traceback
            cfg_d = read_json(cfg_path, RecordError)
            metrics = read_json(args.from_run / rf.METRICS_JSON, RecordError)
        except RecordError as exc:
            parser.exit(2, f"error: {exc}\n")
        try:
            scenario, seed, net, source = run_identity(cfg_d, cfg_path)
        except RecordError as exc:
            parser.exit(2, f"error: {exc}\n")
    else:
        try:
            cfg = config_from_args(args)
        except ScenarioError as exc:
            parser.exit(2, f"error: {exc}\n")
        scenario, seed, net, source = cfg.name, cfg.seed, cfg.net, cfg.source
    try:
        net_file = resolve_net(net)
    except SimulationError as exc:       # no network to build (or the run's net file is gone): nothing recorded
        print(f"error: {exc}", file=sys.stderr)
        return 1
    out_dir: Path = args.out
    refused = other_network_error(out_dir, scenario, seed, net_file, by_net=source.startswith("--net "))
    if refused:
        parser.exit(2, f"error: {refused}\n")
    if args.from_run:
        run_dir = args.from_run
    else:
        run_dir = out_dir / f"{scenario}_seed{seed}_run"
        if args.skip_if_current:
            current = current_recording(run_dir, rf.jsonable(config_dict(cfg)), args.format, out_dir, net_file)
            for p in current:
                print(f"up to date: {p}")
            if current:
                return 0
        try:
            note = check_room(cfg, out_dir)   # before --out is made: a refusal leaves no folder
        except ScenarioError as exc:
            parser.exit(2, f"error: {exc}\n")
        if note:
            print(f"note: {note}", file=sys.stderr)
        writable_out(parser, out_dir)     # before the run whose recording it is to hold
        try:
            metrics = run(cfg, run_dir, progress=not args.no_progress, ssm=args.ssm, backend=args.backend)
        except SimulationError as exc:   # SUMO refused to start: nothing recorded
            print(f"error: {exc}", file=sys.stderr)
            return 1
        except rf.RunFolderBusy as exc:  # another record into the same --out at the same time
            parser.exit(2, f"error: {exc}\n")
    try:
        traj = rf.read_trajectories(run_dir / rf.TRAJECTORIES, RECORD_COLUMNS[args.format], RecordError)
    except RecordError as exc:
        parser.exit(2, f"error: {exc}\n")
    if args.from_run:                     # a damaged run folder is refused first, leaving no empty --out
        writable_out(parser, out_dir)
    lane_map = load_lane_map(net_file)
    paths = recording_files(traj, lane_map, scenario, seed, args.format, out_dir)
    for p in paths:
        print(f"wrote {p}")
    if metrics.get("partial"):
        print(f"PARTIAL recording ({metrics.get('partial_reason')}): files hold the steps done", file=sys.stderr)
        for p in paths:
            rf.atomic_write_text(p.with_suffix(p.suffix + ".PARTIAL"), f"{metrics.get('partial_reason')}\n")
        return interrupted_exit_code(metrics) if was_interrupted(metrics) else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
