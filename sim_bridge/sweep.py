"""Batch scenario sweeps: a grid of runs, each its own process, on a local pool or a Ray cluster.

libsumo allows one simulation per process, so every run is a ``python -m sim_bridge.run`` subprocess that
writes its normal run folder; the sweep only plans, launches, collects and tabulates. A failing run is
recorded with its error and the sweep goes on; a re-run skips runs whose folder already holds a complete
(non-partial) metrics.json made by the same command from the same scenario file (an edited scenario or another
duration, argument or checkpoint is run again). The sweep file and its grid of runs: ``sim_bridge.sweep_spec``.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm import tqdm

from lagat.atomic import WriteError
from lagat.cli_checks import (Stopped, refuse_below_one, say, signal_of, stop_signals_interrupt, writable_out,
                              write_failed)
from lagat.provenance import file_digest
from sim_bridge.calibration import all_met, check_targets
from sim_bridge.run import check_room_for
from sim_bridge.run_folder import (METRICS_JSON, PROVENANCE_JSON, SWEEP_LOG, atomic_write_df, atomic_write_text,
                                  changed_inputs)
from sim_bridge.scenario import ScenarioError, load_scenario, scenario_path
from sim_bridge.sweep_spec import RunSpec, SweepSpecError, load_spec
from sim_bridge.sweep_spec import predictor_tag, scenario_tag  # noqa: F401  (importable from here, as before)


def is_finished(run_dir: Path, scenario_file: Path | None = None, command: list[str] | None = None) -> bool:
    """A run is finished when its metrics.json exists and is not marked partial, and (where its
    provenance.json records them) ``scenario_file`` has not been edited since and the run was made by
    ``command`` (the grid point's: another duration, extra argument or checkpoint is another run, though the
    folder name does not say so); an edited scenario or another command is run again."""
    try:
        metrics = json.loads((run_dir / METRICS_JSON).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if metrics.get("partial") is not False:
        return False
    try:
        prov = json.loads((run_dir / PROVENANCE_JSON).read_text())
    except (OSError, json.JSONDecodeError):
        return True                       # a run folder of older code: no record to compare with
    recorded = ((prov.get("inputs") or {}).get("scenario") or {}).get("sha256")
    if scenario_file is not None and recorded is not None and recorded != file_digest(scenario_file)["sha256"]:
        return False
    if changed_inputs(prov.get("inputs") or {}):     # a routes file, user net or checkpoint edited in place
        return False
    made_by = prov.get("command")
    return command is None or not isinstance(made_by, list) or _arguments(made_by) == _arguments(command)


def _arguments(command: list[str]) -> list[str]:
    """A run's command line as compared for resuming: without the interpreter's path and the ``--out`` folder
    (a moved sweep folder is the same run)."""
    args = [str(a) for a in command[1:]]
    if "--out" in args:
        k = args.index("--out")
        del args[k:k + 2]
    return args


def _base_row(spec: RunSpec) -> dict:
    row: dict = {"run_id": spec.run_id, **{k: v for k, v in asdict(spec).items() if k not in ("driver", "extra_args")}}
    row.update({f"driver.{k}": v for k, v in spec.driver})
    return row


#: a ``kill PID``, a batch scheduler, a closed terminal: the runs, in process groups of their own, get none of the
#: sweep's signals unless it passes them on, and had run on to their end, orphaned, without a sweep table
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class LocalRuns:
    """The run processes a local sweep started, each in a process group of its own, so that a signal reaches it
    once, passed on by the sweep (``stop``): a terminal's Ctrl-C reaches the sweep's group only, and a SIGINT,
    SIGTERM or SIGHUP sent to the sweep's process alone (``kill PID``) had left the runs going. Once stopped, no
    further run starts."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._procs: list[subprocess.Popen] = []
        self._stopped = False

    def start(self, command: list[str], **popen: Any) -> subprocess.Popen | None:
        """``subprocess.Popen(command, **popen)`` in its own process group; None once stopped."""
        with self._lock:
            if self._stopped:
                return None
            proc = subprocess.Popen(command, process_group=0, **popen)
            self._procs.append(proc)
            return proc

    def stop(self, signum: int = signal.SIGINT) -> None:
        """``signum`` to the process group of every run under way, as a terminal sends it (SIGINT: the run stops as
        a partial run, a second one at once; SIGTERM and SIGHUP likewise, exit 143 / 129, as they stop a lone run);
        no run starts after it."""
        with self._lock:
            self._stopped = True
            for proc in self._procs:
                if proc.poll() is None:              # a finished run's pid may be another process's by now
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, signum)


def execute(spec: RunSpec, out_root: str, runs: LocalRuns | None = None) -> dict:
    """Run one grid point in its own process (started by ``runs`` in a local sweep) and return its sweep-table
    row (never raises)."""
    run_dir = Path(out_root) / spec.run_id
    row = _base_row(spec)
    if _done_before(spec, out_root):
        return {**row, "status": "skipped", **_metrics_row(run_dir, spec)}
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        launch = subprocess.Popen if runs is None else runs.start
        proc = launch(spec.command(run_dir), stdout=out, stderr=err, text=True,
                      env={**os.environ, "PYTHONUNBUFFERED": "1"})
        if proc is None:                 # the sweep was stopped before this run started
            return {**row, "status": "not run (interrupted)"}
        returncode = _wait(proc)
        out.seek(0), err.seek(0)
        stdout, stderr = out.read(), err.read()
    try:
        atomic_write_text(run_dir / SWEEP_LOG, stdout + stderr)
        log_error = {}
    except WriteError as exc:            # a full disk: the row says so (it was a traceback that ended the sweep)
        log_error = {"error": str(exc)}
    row["wall_s"] = round(time.perf_counter() - start, 3)
    if returncode != 0 or not is_finished(run_dir):
        tail = (stderr or stdout).strip().splitlines()[-1:] or ["no output"]
        return {**row, "status": _ended_status(returncode), "returncode": returncode, "error": tail[0][:500]}
    return {**row, "status": "ok", **_metrics_row(run_dir, spec), **log_error}


def _done_before(spec: RunSpec, out_root: str | Path) -> bool:
    """Whether the grid point's run folder under ``out_root`` holds its finished run (``is_finished``): skipped."""
    run_dir = Path(out_root) / spec.run_id
    return is_finished(run_dir, _scenario_file(spec.scenario), spec.command(run_dir))


def check_sweep_room(specs: list[RunSpec], out_root: Path) -> str | None:
    """``sim_bridge.run.check_room`` for the runs still to run (not ``_done_before``), together, before any starts:
    each run checked only its own ``--duration`` as it started, so a 200-run sweep started and filled the disk at
    run 150. Refused (``ScenarioError``) where even the least they write would not fit; a note where the most
    would not; None where it would."""
    durations: dict[str, float] = {}
    todo = [s for s in specs if not _done_before(s, out_root)]
    for s in todo:
        if s.duration is None and s.scenario not in durations:
            durations[s.scenario] = load_scenario(s.scenario).duration_s
    seconds = sum(durations[s.scenario] if s.duration is None else s.duration for s in todo)
    return check_room_for(seconds, out_root, f"{len(todo)} runs to run, {seconds:,.0f} simulated seconds in all: "
                          "their run folders", "give fewer or shorter runs")


def _ended_status(returncode: int) -> str:
    """A run that did not finish: ``interrupted`` by SIGINT, ``terminated (SIGTERM)`` / ``(SIGHUP)`` (each kept a
    partial folder: exit 130 / 143 / 129; or the signal killed it), else ``failed``."""
    if returncode in (130, -signal.SIGINT):
        return "interrupted"
    signum = -returncode if returncode < 0 else returncode - 128     # killed by it, or exited 128 + it
    if signum in STOP_SIGNALS:
        return f"terminated ({signal.Signals(signum).name})"
    return "failed"


def _wait(proc: subprocess.Popen, grace_s: float = 120.0) -> int:
    """The run's exit code. A KeyboardInterrupt here is Ray cancelling this task (a local sweep's runs get the
    terminal's Ctrl-C themselves; a Ray worker's child is in another process group and does not): it is passed
    on as SIGINT, so the run stops as a partial run, as under a local sweep. Polled with short sleeps: Ray's
    interrupt did not reach a task blocked in ``Popen.wait``. The run is killed if it has not stopped after
    ``grace_s``."""
    try:
        while (code := proc.poll()) is None:
            time.sleep(0.1)
        return code
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()


def _scenario_file(name: str) -> Path | None:
    try:
        return scenario_path(name)
    except ScenarioError:
        return None      # refused on load; a RunSpec made in code or a file gone since fails with the runner's message


def _metrics_row(run_dir: Path, spec: RunSpec) -> dict:
    """Flattened metrics.json plus the run's (first) predictor's ADE/FDE at 5 s under predictor-neutral names."""
    metrics = json.loads((run_dir / METRICS_JSON).read_text())
    flat = _flatten(metrics)
    first = (metrics.get("closed_loop", {}).get("predictors") or [spec.predictor])[0]
    for metric in ("ade", "fde"):
        flat[f"{metric}_5s"] = flat.get(f"prediction.{first}.5s.{metric}")
    return {**flat, **_targets_row(metrics, spec)}


def _targets_row(metrics: dict, spec: RunSpec) -> dict:
    """Whether the run meets its scenario file's calibration targets, and which it misses."""
    checks = check_targets(metrics, load_scenario(spec.scenario).targets)
    if not checks:
        return {}
    return {"targets_met": all_met(checks), "targets_missed": "; ".join(c.text() for c in checks if not c.met)}


def _flatten(metrics: dict, prefix: str = "") -> dict:
    """Nested metrics.json → flat ``a.b.c`` columns for the sweep table."""
    flat: dict = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, name + "."))
        elif not isinstance(value, list):
            flat[name] = value
    return flat


class SweepInterrupted(Exception):
    """Ctrl-C (or SIGTERM / SIGHUP, ``signum``) during a sweep: ``rows`` holds the finished runs' rows and one per
    run not run."""

    def __init__(self, rows: list[dict], signum: int = signal.SIGINT) -> None:
        super().__init__(f"sweep interrupted ({signal.Signals(signum).name})")
        self.rows = rows
        self.signum = signum


def _interrupted(rows: list[dict], specs: list[RunSpec], signum: int = signal.SIGINT) -> SweepInterrupted:
    done = {r["run_id"] for r in rows}
    return SweepInterrupted(rows + [{**_base_row(s), "status": "not run (interrupted)"} for s in specs
                                    if s.run_id not in done], signum)


def run_local(specs: list[RunSpec], out_root: Path, workers: int) -> list[dict]:
    """Each run is a subprocess; threads only wait on them, so the pool never shares libsumo. On Ctrl-C (or any
    SIGINT to the sweep) the runs under way get it from the sweep (``LocalRuns``: they stop and keep partial
    folders; a second Ctrl-C is passed on too); a SIGTERM or SIGHUP to the sweep (``stop_signals_interrupt``) is
    passed on likewise. No further run starts, and ``SweepInterrupted`` carries the rows so far and the signal."""
    rows: list[dict] = []
    runs = LocalRuns()
    pool = ThreadPoolExecutor(max_workers=workers)
    with stop_signals_interrupt(STOP_SIGNALS):
        futures = [pool.submit(execute, s, str(out_root), runs) for s in specs]
        try:
            # a bar on a terminal only (disable=None), not carriage returns in a batch log
            for fut in tqdm(as_completed(futures), total=len(futures), desc="sweep", unit="run", disable=None):
                rows.append(fut.result())
        except KeyboardInterrupt as exc:
            signum = signal_of(exc)
            runs.stop(signum)
            while True:
                try:
                    pool.shutdown(wait=True, cancel_futures=True)  # the runs under way end, each with its row
                    break
                except KeyboardInterrupt as again:                 # a second signal is passed on too
                    signum = signal_of(again)
                    runs.stop(signum)
            raise _interrupted([f.result() for f in futures if f.done() and not f.cancelled()], specs,
                               signum) from None
    pool.shutdown()
    return rows


def run_ray(specs: list[RunSpec], out_root: Path, address: str | None, workers: int) -> list[dict]:
    """Same runs as Ray tasks (one CPU each); needs the optional ``ray`` extra. Ctrl-C, and a SIGTERM or SIGHUP to
    the sweep (``stop_signals_interrupt``), cancels the tasks: a queued run never starts, a running one gets SIGINT
    from its task (``_wait``; Ray's cancel carries no signal) and ends partial, and ``SweepInterrupted`` carries
    the rows and the signal."""
    try:
        import ray
    except ImportError as exc:
        raise SystemExit("the Ray backend needs the ray extra: pip install -e '.[ray]'") from exc
    if not ray.is_initialized():
        _init_ray(ray, address, workers)
    remote = ray.remote(num_cpus=1)(execute)
    started = time.time()
    spec_of = {remote.remote(s, str(out_root)): s for s in specs}
    pending = list(spec_of)
    rows = []
    with stop_signals_interrupt(STOP_SIGNALS) as received:
        try:
            with tqdm(total=len(pending), desc="sweep (ray)", unit="run", disable=None) as bar:   # terminal only
                while pending:
                    done, pending = ray.wait(pending, num_returns=1)
                    rows.extend(ray.get(done))
                    bar.update(len(done))
        except KeyboardInterrupt as exc:      # ray.wait raises its own for the signal handler's Stopped
            signum = received[0] if received and not isinstance(exc, Stopped) else signal_of(exc)
            for ref in pending:
                ray.cancel(ref)
            cancelled = _cancelled_rows(ray, pending, [spec_of[r] for r in pending], out_root, started)
            raise _interrupted(rows + cancelled, specs, signum) from None
    return rows


def _init_ray(ray, address: str | None, workers: int) -> None:
    """``ray.init``, leaving this process's SIGTERM handler as it was: Ray sets its own (a ``sys.exit`` in Python,
    then its core worker's C handler, which aborts), so a SIGTERM to a Ray sweep ended it with exit -6, no table,
    and the run under way killed, its trajectories left in a temp file."""
    before = signal.getsignal(signal.SIGTERM)
    ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
             log_to_driver=False, configure_logging=False)
    if before is not None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, before)     # also puts Python's C handler back in place of Ray's


def _cancelled_rows(ray, refs: list, specs: list[RunSpec], out_root: Path, since: float,
                    timeout_s: float = 150.0) -> list[dict]:
    """Rows of the cancelled runs that had started, once they have stopped: the task's own row (``interrupted``
    for a run stopped partway), or, where Ray gives none, the row read from the folder it wrote (after
    ``since``). A second Ctrl-C stops waiting."""
    try:
        ray.wait(refs, num_returns=len(refs), timeout=timeout_s)
    except KeyboardInterrupt:
        pass
    rows = []
    for ref, spec in zip(refs, specs):
        try:
            rows.append(ray.get(ref, timeout=0))
            continue
        except Exception:           # cancelled before it started, or its row lost with the cancel
            pass
        run_dir = out_root / spec.run_id
        metrics = run_dir / METRICS_JSON
        if metrics.is_file() and metrics.stat().st_mtime >= since:
            status = "ok" if is_finished(run_dir) else "interrupted"
            rows.append({**_base_row(spec), "status": status,
                         **(_metrics_row(run_dir, spec) if status == "ok" else {})})
    return rows


def write_table(rows: list[dict], out_root: Path) -> pd.DataFrame:
    """Sweep table as CSV and parquet, sorted by run id for a stable layout."""
    table = pd.DataFrame(rows).sort_values("run_id").reset_index(drop=True)
    atomic_write_text(out_root / "sweep.csv", table.to_csv(index=False))
    atomic_write_df(out_root / "sweep.parquet", table)
    return table


SWEEP_METRICS = {"sumo_ssm.ttc_below_threshold": "device conflicts with TTC below threshold",
                 "sim.mean_speed_mps": "mean speed (m/s)", "sim.collisions": "collisions",
                 "ade_5s": "ADE at 5 s, the run's first predictor (m)"}


LINESTYLES = ("-", "--", ":", "-.")
MARKERS = ("o", "s", "^", "D", "v")


def _line_colours(predictors: list[str]) -> dict[str, tuple[str, str]]:
    """(colour, marker face) per ``predictor`` value: one predictor its palette colour, markers filled; a
    ``"none"`` point or a list of several (no one predictor's line) a colour the palette never gives, markers
    hollow. They had taken the labelled checkpoints' colours, so a list read as a checkpoint of another figure."""
    from lagat.plots import GROUP_COLOURS, palette

    values = list(dict.fromkeys(predictors))
    groups = [p for p in values if p == "none" or "," in p]
    colours = palette(p for p in values if p not in groups)
    return {**{p: (c, c) for p, c in colours.items()},
            **{p: (GROUP_COLOURS[i % len(GROUP_COLOURS)], "white") for i, p in enumerate(groups)}}


def plot_table(table: pd.DataFrame, out_root: Path, note: str | None = None) -> Path | None:
    """Main metrics against the first swept parameter (the one with more than one value): one line per
    scenario, predictor and value of every other swept parameter but the seed, each point the mean over the
    seeds (said in the title, with ``note``: an interrupted sweep's); none to plot removes an earlier call's
    figure, which would show other runs. A line has its predictor's colour of every figure (``lagat.plots.palette``;
    a ``predictor`` value that lists several, or ``"none"``, a colour no predictor has and hollow markers:
    ``_line_colours``) and a line style and marker per scenario and value of the other parameters."""
    from lagat.plots import plt, save_figure   # lagat.plots selects the Agg backend first

    ok = table[table["status"].isin(["ok", "skipped"])]
    axes_cols = [c for c in ["demand_scale", "seed", *[c for c in table if c.startswith("driver.")]]
                 if c in ok and ok[c].nunique() > 1]
    metrics = [m for m in SWEEP_METRICS if m in ok and ok[m].notna().any()]
    if ok.empty or not axes_cols or not metrics:
        (out_root / "sweep.png").unlink(missing_ok=True)
        return None
    x = axes_cols[0]
    by = ["scenario", "predictor", *[c for c in axes_cols[1:] if c != "seed"]]
    groups = list(ok.groupby(by))
    colours = _line_colours([key[1] for key, _ in groups])
    others = list(dict.fromkeys((key[0], *key[2:]) for key, _ in groups))   # scenario and other parameters
    fig, axs = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.2), squeeze=False)
    for ax, metric in zip(axs[0], metrics):
        for key, grp in groups:
            means = grp.groupby(x)[metric].mean()
            label = f"{key[0]} / {key[1]}" + "".join(f", {c.removeprefix('driver.')} = {v}"
                                                      for c, v in zip(by[2:], key[2:]))
            k = others.index((key[0], *key[2:]))
            colour, face = colours[key[1]]
            ax.plot(means.index, means.values, label=label, color=colour, markerfacecolor=face,
                    linestyle=LINESTYLES[k % len(LINESTYLES)], marker=MARKERS[k % len(MARKERS)])
        ax.set_xlabel(x)
        ax.set_ylabel(SWEEP_METRICS[metric], fontsize=8)
        ax.set_title(metric, fontsize=9)
    axs[0][0].legend(fontsize=7)
    seeds = sorted(ok["seed"].unique()) if x != "seed" and "seed" in ok else []
    title = [note] if note else []
    if len(seeds) > 1:
        title.append(f"each point: the mean over seeds {', '.join(map(str, seeds))}")
    if title:
        fig.suptitle("; ".join(title), fontsize=9, color="darkred" if note else "black")
    fig.tight_layout()
    return save_figure(fig, out_root / "sweep.png", dpi=120)


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except WriteError as exc:       # a full disk under --out: the sweep table (or its figure) not written
        return write_failed(exc)


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.sweep", description=__doc__)
    parser.add_argument("spec", type=Path, help="sweep TOML (see scenarios/sweeps/demo.toml)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=None, help="default results/sweeps/<name>")
    parser.add_argument("--backend", choices=["local", "ray"], default="local")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    return parser


def _main(argv: list[str] | None) -> int:
    """``main``'s body: load the spec, run the grid, write the table."""
    parser = build_parser()
    args = parser.parse_args(argv)
    refuse_below_one(parser, args, "workers")     # Ray would start with no CPU and never schedule a run
    try:
        spec = load_spec(args.spec, find_modules=not (args.backend == "ray" and args.address))
    except SweepSpecError as exc:
        parser.error(str(exc))
    out_root = args.out or Path("results") / "sweeps" / spec.name
    try:
        note = check_sweep_room(spec.runs, out_root)     # before --out is made: a refusal leaves none
    except ScenarioError as exc:
        parser.exit(2, f"error: {exc}\n")
    if note:
        say(f"note: {note}", file=sys.stderr)
    out_root = writable_out(parser, out_root)
    start = time.perf_counter()
    try:
        if args.backend == "ray":
            rows = run_ray(spec.runs, out_root, args.address, args.workers)
        else:
            rows = run_local(spec.runs, out_root, args.workers)
    except SweepInterrupted as exc:       # a readable table of what ran; the next call resumes the rest
        table = write_table(exc.rows, out_root)
        finished = int(table["status"].isin(["ok", "skipped"]).sum())
        plot_table(table, out_root, note=f"INTERRUPTED: {finished} of {len(table)} runs finished")
        say(f"sweep {spec.name} INTERRUPTED ({signal.Signals(exc.signum).name}): "       # a closed terminal: dropped
            f"{table['status'].value_counts().to_dict()} → {out_root}/sweep.csv (run the same command again to "
            "resume)", file=sys.stderr)
        return 128 + exc.signum       # the shell's code for a process a signal ended (130: Ctrl-C)
    table = write_table(rows, out_root)
    plot_table(table, out_root)
    counts = table["status"].value_counts().to_dict()
    print(f"sweep {spec.name}: {len(table)} runs {counts} in {time.perf_counter() - start:.1f} s → {out_root}")
    cols = [c for c in ["run_id", "status", "sim.vehicles_inserted", "sim.mean_speed_mps",
                        "sumo_ssm.ttc_below_threshold", "sim.collisions", "ade_5s", "targets_met", "error"]
            if c in table]
    print(table[cols].to_string(index=False))
    return 0 if set(counts) <= {"ok", "skipped"} else 1


if __name__ == "__main__":
    raise SystemExit(main())
