"""The run folder (DESIGN §8): atomic writes, metrics.json, summary.md, partial marking, trajectory parquet.

Every file is written to a temp file in the same folder and moved into place with ``os.replace``, so a
reader never sees half a file. Trajectories are appended in row groups while the run goes, so an interrupted
run still leaves a readable parquet of everything up to that point.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
from pathlib import Path
from functools import cache
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator

import numpy as np

from lagat.atomic import WriteError, atomic_write, atomic_write_text, temp_path, writable_folder, write_error
from lagat.provenance import file_digest
from lagat.schema import CANONICAL_COLUMNS, CANONICAL_DTYPES, SchemaError

if TYPE_CHECKING:     # pandas and pyarrow are imported where a table is read or written: not for --help
    import pandas as pd

METRICS_JSON = "metrics.json"
SUMMARY_MD = "summary.md"
TRAJECTORIES = "trajectories.parquet"
CONFLICTS = "conflicts.parquet"
CONFLICTS_CSV = "conflicts.csv"
CONFLICT_STEPS = "conflict_steps.parquet"   # the device's per-step TTC / DRAC of each conflict (its row in conflicts)
VEHICLE_IDS = "vehicle_ids.csv"
CONFLICT_PAIRS = "conflict_pairs.parquet"   # conflict prediction per vehicle pair (sim_bridge.pool reads it)
SSM_PAIRS_OURS = "ssm_pairs_ours.csv"        # our SSM's pairs on the simulated truth (ssm_agreement; pooled)
SSM_PAIRS_DEVICE = "ssm_pairs_device.csv"    # the device's pairs, classed (ssm_agreement; pooled)
CONFLICT_LEADS = "conflict_leads.parquet"   # lead time per detected device conflict (sim_bridge.pool reads it)
PREDICTION_VEHICLES = "prediction_vehicles.parquet"   # ADE / FDE sums per vehicle (sim_bridge.pool reads it)
VEHICLE_COLUMNS = ("predictor", "horizon", "metric", "vehicle", "n", "sum")     # its columns
CONFIG_JSON = "config.json"
# config.json keys that do not change what SUMO simulates (a recording made before they changed is still current;
# two runs differing only in them are the same traffic)
NON_SIMULATION_KEYS = ("source", "checkpoint", "targets", "description")
PROVENANCE_JSON = "provenance.json"   # command, software versions, git commit, input digests
COLLISIONS_CSV = "collisions.csv"
SSM_XML = "ssm.xml"                   # written by SUMO (its SSM device; none when no vehicle carries it)
COLLISIONS_XML = "collisions.xml"     # written by SUMO
SUMO_LOG = "sumo.log"                 # written by SUMO
ROUTES_XML = "routes.rou.xml"         # the routes generated from a scenario's [[flows]]
PLOTS = ("prediction_by_horizon.png", "conflict_pr_by_horizon.png", "conflict_leads.png")
TIME_SPACE_PLOTS = "time_space_lane*.png"
SUMO_DRIVEN_DIR = "sumo_driven"       # the --drive-share reference run (a run folder of its own)
SWEEP_LOG = "sweep_stdout.log"        # a sweep's run's stdout and stderr, in its run folder (also a failed run's)

# every file a run writes into its folder: removed before a run starts (``clear_run_outputs``)
RUN_OUTPUTS = (METRICS_JSON, SUMMARY_MD, TRAJECTORIES, CONFLICTS, CONFLICTS_CSV, CONFLICT_STEPS, VEHICLE_IDS,
               CONFLICT_PAIRS, SSM_PAIRS_OURS, SSM_PAIRS_DEVICE, CONFLICT_LEADS, PREDICTION_VEHICLES, CONFIG_JSON,
               PROVENANCE_JSON, COLLISIONS_CSV, SSM_XML, COLLISIONS_XML, SUMO_LOG, ROUTES_XML, *PLOTS)

# metrics.json keys of DESIGN §8 (added over time, never renamed)
SIM_KEYS = ("duration_s", "steps", "vehicles_inserted", "vehicles_arrived", "collisions", "teleports",
            "emergency_brakes", "mean_speed_mps", "speed_limit_mps", "wall_s", "real_time_factor")
SSM_KEYS = ("conflicts", "ttc_below_threshold", "drac_above_threshold", "min_ttc_s")


def changed_inputs(inputs: dict[str, dict | None], names: Iterable[str] | None = None) -> list[str]:
    """Names of the input files recorded in a run's ``provenance.json`` (``inputs``: name -> ``file_digest``
    record, or None) whose file at the recorded path now has another sha256 (``names``: only these).

    A run's config and command line name its routes file, a user's network and the checkpoints by path only, so
    a routes file edited in place, a net rebuilt into the same file or a model retrained into the same
    ``best.pt`` looked like the same run to a sweep's resume and to ``record --skip-if-current``, and the old
    results were kept as the new ones. A file no longer there is not counted (the run that would replace the
    result fails on it with its own message), nor is one of our sites' built networks: its name under
    ``_build/`` holds the digest of its sources, while the file carries netconvert's date."""
    changed = []
    for name, rec in inputs.items():
        if (names is not None and name not in names) or not isinstance(rec, dict) or "sha256" not in rec:
            continue
        path = Path(str(rec.get("path", "")))
        if path.parent.name == "_build" or not path.is_file():
            continue
        if file_digest(path)["sha256"] != rec["sha256"]:
            changed.append(name)
    return changed


def default_run_dir(scenario: str, seed: int, root: Path = Path("results")) -> Path:
    """A new folder ``<root>/<scenario>/<UTC time>-seed<seed>``, made for this run, with ``-2``, ``-3``, … where a run
    started in the same second has the name: two runs of one scenario and seed started together (one per
    predictor, from a script) were given one folder. ``OutputFolderError`` where it cannot be made."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S")
    parent = writable_folder(root / scenario, "--out (default)")
    k = 1
    while True:
        path = parent / (f"{stamp}-seed{seed}" if k == 1 else f"{stamp}-seed{seed}-{k}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            k += 1


class RunFolderBusy(ValueError):
    """Another run is writing into the run folder."""


@contextlib.contextmanager
def held_run_folder(folder: Path) -> Iterator[Path]:
    """Hold ``folder`` for one run: an exclusive ``flock`` on the folder itself, which the system releases when the
    process ends however it ends, so no lock file is left behind. A second run into the same folder at the same
    time is ``RunFolderBusy``: it cleared the first one's files while that one's SUMO was writing them, and both
    exited 0 naming the folder, which held a mix of the two runs."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunFolderBusy(f"{folder}: another run is writing into this folder now; give this one another "
                                "--out, or wait until that one has finished") from None
        yield folder
    finally:
        os.close(fd)


def clear_run_outputs(folder: Path, keep: Iterable[Path | str | None] = ()) -> list[Path]:
    """Remove the files an earlier run left in ``folder`` (``RUN_OUTPUTS``, the time-space plots, temp files
    of interrupted writes, and the same in its ``sumo_driven/`` reference run), so that no old file is read as
    this run's: SUMO writes no ssm.xml when it fails to start or no vehicle carries the device. Other files
    are the user's and stay, and so does any path in ``keep`` (the run's inputs, e.g. a routes file kept
    there). Returns the removed paths."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    kept = {Path(p).resolve() for p in keep if p}
    names = [*RUN_OUTPUTS, TIME_SPACE_PLOTS, *(f".{n}.*.tmp" for n in RUN_OUTPUTS)]
    found = {p for pattern in names for p in folder.glob(pattern)}
    removed = sorted(p for p in found if p.is_file() and p.resolve() not in kept)
    for p in removed:
        p.unlink()
    reference = folder / SUMO_DRIVEN_DIR
    if reference.is_dir():
        removed += clear_run_outputs(reference, kept)
        if not any(reference.iterdir()):
            reference.rmdir()
    return removed


def read_parquet(file: Path, error: type[ValueError] = ValueError, columns: Iterable[str] | None = None) -> pd.DataFrame:
    """A run's parquet table, or only its ``columns``; one that cannot be read (cut short: no footer; not parquet;
    pyarrow's ArrowInvalid was a traceback) or lacks one of ``columns`` is ``error`` naming the file.

    Arrow's memory pool keeps the pages of the decoded file (about as much again as the table) after the
    conversion; they are handed back to the system, where the analysis that follows can use them."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq
    try:
        if columns is not None:
            columns, names = list(columns), pq.read_schema(file).names
            missing = [c for c in columns if c not in names]
            if missing:
                raise error(f"{file}: missing column(s) {missing} (has {names})")
        table = pd.read_parquet(file, columns=columns)
    except pa.ArrowException as exc:
        raise error(f"{file}: not a readable parquet file ({exc})") from exc
    pa.default_memory_pool().release_unused()
    return table


def atomic_write_df(path: Path, df: pd.DataFrame) -> None:
    """Parquet or CSV by suffix, atomically."""
    if Path(path).suffix == ".parquet":
        atomic_write(path, lambda tmp: df.to_parquet(tmp, index=False))
    else:
        atomic_write(path, lambda tmp: df.to_csv(tmp, index=False))


def jsonable(obj: Any) -> Any:
    """A JSON-ready copy as ``write_json`` stores it (numpy scalars → Python, tuples → lists, NaN → null)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if np.isfinite(f) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(jsonable(data), indent=2, sort_keys=False) + "\n")


def merge_sections(base: dict, extra: dict) -> dict:
    """Deep-merge observer metric sections into metrics (observers add keys, never overwrite core ones)."""
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_sections(out[k], v)
        elif k not in out:
            out[k] = v
        else:
            raise ValueError(f"observer metric key {k!r} would overwrite an existing metrics.json entry")
    return out


@cache
def trajectory_schema():
    """The arrow schema of trajectories.parquet: the canonical columns and their dtypes."""
    import pyarrow as pa
    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_()}
    return pa.schema([(c, types[CANONICAL_DTYPES[c]]) for c in CANONICAL_COLUMNS])


def read_trajectories(path: Path, columns: Iterable[str], error: type[ValueError] = SchemaError) -> pd.DataFrame:
    """Only ``columns`` of a run's trajectories parquet, in file order (``read_parquet``): the readers at the end
    of a run (SSM agreement, plots, contacts; ``record``) need 7 to 15 of the 18 canonical columns, and the whole
    table read back was the memory peak of a long run."""
    return read_parquet(path, error, columns)


class TrajectoryWriter:
    """Buffers canonical frames and appends them to the parquet file in row groups (readable if interrupted).

    The file is written under a temp name and moved into place on ``close()``; ``close()`` runs on every
    exit path of the run loop, so a Ctrl-C leaves a complete parquet of the steps done so far. A write that
    fails (a full disk) is a ``WriteError`` naming the file, and the temp file is then removed, not moved into
    place: a parquet whose row group was cut short has no readable footer (it was moved there all the same).
    """

    def __init__(self, path: Path, flush_rows: int = 200_000) -> None:
        import pyarrow.parquet as pq
        self.path = Path(path)
        self.flush_rows = flush_rows
        self._failed = False
        self._tmp = self._guarded(lambda: temp_path(self.path))
        try:
            self._writer = self._guarded(lambda: pq.ParquetWriter(self._tmp, trajectory_schema()))
        except WriteError:
            self._tmp.unlink(missing_ok=True)
            raise
        self._buf: list[dict[str, np.ndarray]] = []
        self._buf_rows = 0
        self.rows = 0

    def _guarded(self, write: Callable[[], Any]) -> Any:
        """``write()``; a failure of the file is a ``WriteError`` naming ``path``, and the writer failed for good."""
        try:
            return write()
        except OSError as exc:
            self._failed = True
            raise write_error(self.path, exc) from exc

    def append(self, frame: dict[str, np.ndarray]) -> None:
        n = len(frame["vehicle_id"])
        if n == 0:
            return
        self._buf.append(frame)
        self._buf_rows += n
        if self._buf_rows >= self.flush_rows:
            self.flush()

    def flush(self) -> None:
        if not self._buf or self._failed:
            return
        import pyarrow as pa
        cols = {c: np.concatenate([f[c] for f in self._buf]) for c in CANONICAL_COLUMNS}
        schema = trajectory_schema()
        table = pa.table({c: pa.array(cols[c], type=schema.field(c).type) for c in CANONICAL_COLUMNS},
                         schema=schema)
        self._guarded(lambda: self._writer.write_table(table))
        self.rows += table.num_rows
        self._buf, self._buf_rows = [], 0

    def close(self) -> None:
        """Write the rest and move the file into place; after a failed write (raised already, or here) only the
        temp file is removed, which gives the run's last files the room it took."""
        if self._writer is None:
            return
        try:
            if not self._failed:
                self.flush()
                self._guarded(self._writer.close)
        finally:
            if self._failed:
                with contextlib.suppress(Exception):   # its file handle; the footer it writes cannot be read
                    self._writer.close()
                self._tmp.unlink(missing_ok=True)
            self._writer = None
        if not self._failed:
            os.replace(self._tmp, self.path)


def summary_markdown(metrics: dict, extra_lines: list[str] | None = None) -> str:
    """Human summary of a run (printed at the end and saved as summary.md)."""
    sim, ssm = metrics.get("sim", {}), metrics.get("sumo_ssm", {})

    def f(v: Any, fmt: str = "{:.2f}") -> str:
        return "n/a" if v is None else (fmt.format(v) if isinstance(v, float) else str(v))

    lines = [f"# Run {metrics.get('scenario')} (seed {metrics.get('seed')})", ""]
    if metrics.get("partial"):
        lines += [f"**PARTIAL RUN** — {metrics.get('partial_reason', 'reason unknown')}. "
                  "Everything up to that point is in this folder.", ""]
    lim = sim.get("speed_limit_mps")
    ms = sim.get("mean_speed_mps")
    share = f" ({100 * ms / lim:.0f} % of the limit)" if ms is not None and lim else ""
    lines += [
        "| quantity | value |", "|---|---|",
        f"| simulated (measured) | {f(sim.get('duration_s'), '{:.1f}')} s, {sim.get('steps')} steps after warm-up |",
        f"| vehicles inserted / arrived | {sim.get('vehicles_inserted')} / {sim.get('vehicles_arrived')} |",
        f"| tracks in the study area | {sim.get('tracks', 'n/a')} |",
        f"| collisions / teleports / emergency brakes | {sim.get('collisions')} / {sim.get('teleports')} / "
        f"{sim.get('emergency_brakes')} |",
        f"| mean speed | {f(ms)} m/s{share}, limit {f(lim)} m/s |",
        f"| mean speed by thirds | {', '.join(f(v) for v in sim.get('mean_speed_by_third_mps', [])) or 'n/a'} m/s |",
        f"| SSM device conflicts: logged rows (TTC < thr / DRAC > thr) | {ssm.get('conflicts')} "
        f"({ssm.get('ttc_below_threshold')} / {ssm.get('drac_above_threshold')}) |",
        f"| SSM device conflict pairs (of them TTC < thr) | {ssm.get('pairs', 'n/a')} "
        f"({ssm.get('pairs_ttc_below_threshold', 'n/a')}) |",
        f"| min TTC | {f(ssm.get('min_ttc_s'))} s |",
        f"| wall time | {f(sim.get('wall_s'), '{:.1f}')} s, real-time factor {f(sim.get('real_time_factor'), '{:.1f}')} |",
        "",
        "Counts of collisions, teleports, emergency brakes and insertions cover the whole simulation "
        "(warm-up included); speeds, tracks and SSM conflicts cover the measured window after the warm-up. The device "
        "logs each encounter from both vehicles' sides, so one encounter is two rows of one vehicle pair.",
    ]
    return "\n".join(lines + (extra_lines or [])) + "\n"
