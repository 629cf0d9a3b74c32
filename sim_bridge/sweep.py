"""Batch scenario sweeps: a grid of runs, each its own process, on a local pool or a Ray cluster.

libsumo allows one simulation per process, so every run is a ``python -m sim_bridge.run`` subprocess that
writes its normal run folder; the sweep only plans, launches, collects and tabulates. A failing run is
recorded with its error and the sweep goes on; a re-run skips runs whose folder already holds a complete
(non-partial) metrics.json made by the same command from the same scenario file (an edited scenario or another
duration, argument or checkpoint is run again).
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import pandas as pd
from tqdm import tqdm

from lagat.atomic import WriteError
from lagat.cli_checks import (Stopped, refuse_below_one, say, signal_of, stop_signals_interrupt, writable_out,
                              write_failed)
from lagat.provenance import file_digest
from sim_bridge.calibration import all_met, check_targets
from sim_bridge.run_folder import METRICS_JSON, PROVENANCE_JSON, atomic_write_df, atomic_write_text, changed_inputs
from sim_bridge.scenario import ScenarioConfig, ScenarioError, load_scenario, read_toml, scenario_path

SPEC_KEYS = {"sweep", "grid"}
SWEEP_KEYS = {"name", "duration", "base_seed", "extra_args"}
GRID_KEYS = {"scenario", "demand_scale", "seed", "predictor", "driver"}


class SweepSpecError(ValueError):
    """The sweep spec is malformed; the message names the file and key."""


@dataclass(frozen=True)
class RunSpec:
    """One point of the grid: everything needed to launch and name one run."""

    scenario: str
    seed: int
    demand_scale: float = 1.0
    predictor: str = "none"
    driver: tuple[tuple[str, float], ...] = ()
    duration: float | None = None
    extra_args: tuple[str, ...] = ()

    @property
    def run_id(self) -> str:
        """Readable and stable: the same grid point always maps to the same folder (enables resume)."""
        parts = [scenario_tag(self.scenario), f"ds{self.demand_scale:g}", f"seed{self.seed}",
                 f"p-{predictor_tag(self.predictor)}"]
        if self.driver:
            digest = hashlib.sha1(repr(self.driver).encode()).hexdigest()[:6]
            parts.append("drv-" + "-".join(f"{k.split('.')[-1]}{v:g}" for k, v in self.driver) + f"-{digest}")
        return "__".join(parts)

    def command(self, out_dir: Path) -> list[str]:
        """The ``sim_bridge.run`` command line of this run."""
        cmd = [sys.executable, "-m", "sim_bridge.run", "--scenario", self.scenario, "--seed", str(self.seed),
               "--out", str(out_dir), "--demand-scale", _exact(self.demand_scale)]
        if self.duration is not None:
            cmd += ["--duration", _exact(self.duration)]
        if self.predictor == "none":
            cmd += ["--no-predict"]
        else:   # runs already fill the cores in parallel: a prediction worker per run would only compete
            cmd += ["--predictors", self.predictor, "--pipeline", "off"]
        for key, value in self.driver:
            cmd += ["--set", f"{key}={_exact(value)}"]
        return cmd + list(self.extra_args)


def _exact(value: float) -> str:
    """A number for a command line: short where that is exact (``1``, ``0.5``), else every digit."""
    short = f"{value:g}"
    return short if float(short) == value else repr(float(value))


def scenario_tag(scenario: str) -> str:
    """The ``--scenario`` value as a folder name: a scenario name as it is; a path to a .toml as its stem and a
    digest of the path, since the path itself would put the run folder outside the sweep folder (an absolute
    one) or nest folders, and two files of one stem stay apart."""
    if "/" not in scenario and "\\" not in scenario and not scenario.endswith(".toml"):
        return scenario
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(scenario).stem)
    return f"{stem}-{hashlib.sha1(scenario.encode()).hexdigest()[:6]}"


def predictor_tag(predictor: str) -> str:
    """The ``--predictors`` value as a folder name: labels joined by ``+`` (SUMO splits its file options at
    commas, so ``p-lagat,cv/routes.rou.xml`` would name two files), and a digest where a checkpoint path is
    named (its slashes would nest folders; two checkpoints under one label stay apart)."""
    items = predictor.split(",")
    tag = "+".join(re.sub(r"[^A-Za-z0-9_.-]", "_", item.split("=", 1)[0]) for item in items)
    if any("=" in item or "/" in item for item in items):
        tag += "-" + hashlib.sha1(predictor.encode()).hexdigest()[:6]
    return tag


@dataclass
class SweepSpec:
    """A parsed sweep file."""

    name: str
    runs: list[RunSpec] = field(default_factory=list)


def _as_list(value: object, path: Path, key: str, kind: type) -> list:
    values = value if isinstance(value, list) else [value]
    for v in values:
        ok = isinstance(v, kind) or (kind is float and isinstance(v, int) and not isinstance(v, bool))
        if not ok or isinstance(v, bool):
            raise SweepSpecError(f"{path}: key {key!r}: value {v!r} is not a {kind.__name__}")
    return [kind(v) for v in values]


def _check_extra_args(extra: tuple[str, ...], predictors: list[str], path: Path) -> argparse.Namespace:
    """``extra_args`` as the runs read them; refused where a run would refuse them: a value the run refuses, or
    beside a ``predictor = "none"`` point (run with ``--no-predict``) a flag that acts only on prediction; found at
    load, not as failed rows after the other points ran."""
    from sim_bridge.run import read_partial_command
    try:
        args, flags = read_partial_command(extra)
    except argparse.ArgumentError as exc:
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': {exc}") from None
    if flags and "none" in predictors:
        verb = "act" if len(flags) > 1 else "acts"
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': {', '.join(flags)} {verb} only with prediction on, "
                             "and grid.predictor holds \"none\" (run with --no-predict); drop it or the \"none\" point")
    return args


def _check_scenarios(scenarios: list[str], path: Path) -> dict[str, ScenarioConfig]:
    """Each ``grid.scenario`` value loaded as its runs load it (an unknown name lists the valid ones, as
    ``--scenario`` does; a malformed file names its key): found at load, not as failed rows after the other
    points ran."""
    configs = {}
    for scenario in scenarios:
        try:
            configs[scenario] = load_scenario(scenario)
        except ScenarioError as exc:
            raise SweepSpecError(f"{path}: key 'grid.scenario': {exc}") from None
    return configs


def _check_settings(configs: dict[str, ScenarioConfig], duration: float | None, warmup: float | None,
                    seeds: list[int], seed_key: str, scales: list[float], drivers: list[tuple[str, float]],
                    path: Path) -> None:
    """Refuse a duration, warm-up (``extra_args``), seed, demand scale or driver value that a run would refuse, by
    the runs' own checks (``ScenarioConfig.with_overrides``, ``with_demand_scale``, ``with_vtype_params``) on each
    scenario, naming the key: ``duration = -5`` or ``seed = [-1]`` loaded, and every run failed on its own."""
    for config in configs.values():
        _refuse_as(path, "sweep.duration", lambda: config.with_overrides(duration_s=duration))
        _refuse_as(path, "sweep.extra_args", lambda: config.with_overrides(warmup_s=warmup))
        for seed in seeds:
            _refuse_as(path, seed_key, lambda: config.with_overrides(seed=seed))
        for scale in scales:
            _refuse_as(path, "grid.demand_scale", lambda: config.with_demand_scale(scale))
        for key, value in drivers:
            _refuse_as(path, f"grid.driver.{key}", lambda: config.with_vtype_params({key: value}))


def _refuse_as(path: Path, key: str, check: Callable[[], object]) -> None:
    """``check()``; its ScenarioError as the SweepSpecError of ``key``."""
    try:
        check()
    except ScenarioError as exc:
        raise SweepSpecError(f"{path}: key {key!r}: {exc}") from None


def _check_predictors(predictors: list[str], scenarios: dict[str, ScenarioConfig], given: str | None, path: Path,
                      find_modules: bool) -> None:
    """Refuse a ``grid.predictor`` value that its runs would refuse (an unknown name, a missing checkpoint, a
    predictor of one's own whose module is not found) by the runs' own check (``sim_bridge.run.predictor_spec``,
    against ``given``, the ``--checkpoint`` of ``extra_args``, or else each scenario's checkpoint): found at load,
    not as failed rows after the other points ran. Nothing is loaded; ``find_modules`` False skips finding the
    modules (a Ray cluster's workers may have modules this machine lacks)."""
    from sim_bridge.run import predictor_spec
    if given and not Path(given).is_file():
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': --checkpoint {given}: file not found")
    for scenario, config in scenarios.items():
        checkpoint = given or config.checkpoint
        for predictor in predictors:
            if predictor == "none":
                continue
            try:
                predictor_spec(predictor, checkpoint, find_modules)
            except (ValueError, FileNotFoundError) as exc:
                where = f" (scenario {scenario!r})" if len(scenarios) > 1 else ""
                raise SweepSpecError(f"{path}: key 'grid.predictor': value {predictor!r}{where}: {exc}") from None


def load_spec(path: Path, find_modules: bool = True) -> SweepSpec:
    """Parse and validate a sweep TOML file into the list of runs of its grid (``find_modules``: see
    ``_check_predictors``)."""
    try:
        raw = read_toml(path, SweepSpecError)
    except OSError as exc:
        raise SweepSpecError(f"{path}: cannot read sweep spec: {exc}") from exc
    for section, allowed in (("", SPEC_KEYS), ("sweep", SWEEP_KEYS), ("grid", GRID_KEYS)):
        table = raw if not section else raw.get(section, {})
        if not isinstance(table, dict):        # set() of a string would list its letters as unknown keys
            raise SweepSpecError(f"{path}: key {section!r} must be a table ([{section}]), not {table!r}")
        unknown = sorted(set(table) - allowed)
        if unknown:
            where = f"[{section}] " if section else ""
            raise SweepSpecError(f"{path}: unknown key {where}{unknown[0]!r} (allowed: {sorted(allowed)})")
    sweep, grid = raw.get("sweep", {}), raw.get("grid", {})
    if "scenario" not in grid:
        raise SweepSpecError(f"{path}: key 'grid.scenario' is required")
    scenarios = _as_list(grid["scenario"], path, "grid.scenario", str)
    seeds = _as_list(grid.get("seed", [sweep.get("base_seed", 0)]), path, "grid.seed", int)
    scales = _as_list(grid.get("demand_scale", [1.0]), path, "grid.demand_scale", float)
    predictors = _as_list(grid.get("predictor", ["none"]), path, "grid.predictor", str)
    drivers = grid.get("driver", {})
    if not isinstance(drivers, dict):
        raise SweepSpecError(f"{path}: key 'grid.driver' must be a table ([grid.driver]), not {drivers!r}")
    driver_axes = [[(k, v) for v in _as_list(vals, path, f"grid.driver.{k}", float)]
                   for k, vals in sorted(drivers.items())]
    for key, values in [("grid.scenario", scenarios), ("grid.seed", seeds), ("grid.demand_scale", scales),
                        ("grid.predictor", predictors),
                        *((f"grid.driver.{k}", axis) for k, axis in zip(sorted(drivers), driver_axes))]:
        if not values:                         # the grid would have no run (and the table no run_id column)
            raise SweepSpecError(f"{path}: key {key!r} is an empty list")
    duration = sweep.get("duration")
    if duration is not None:
        if isinstance(duration, bool) or not isinstance(duration, (int, float)):      # a list too
            raise SweepSpecError(f"{path}: key 'sweep.duration' must be one number of seconds, not {duration!r} "
                                 "(every run of a sweep has the same duration)")
        duration = float(duration)
    extra = tuple(_as_list(sweep.get("extra_args", []), path, "sweep.extra_args", str))
    extra_parsed = _check_extra_args(extra, predictors, path)
    configs = _check_scenarios(scenarios, path)
    _check_settings(configs, duration, extra_parsed.warmup, seeds, "grid.seed" if "seed" in grid else "sweep.base_seed",
                    scales, [value for axis in driver_axes for value in axis], path)
    _check_predictors(predictors, configs, extra_parsed.checkpoint, path, find_modules)
    runs = [RunSpec(scenario=s, seed=seed, demand_scale=ds, predictor=p, driver=tuple(drv),
                    duration=duration, extra_args=extra)
            for s, ds, seed, p, *drv in itertools.product(scenarios, scales, seeds, predictors, *driver_axes)]
    first: dict[str, RunSpec] = {}
    for r in runs:       # a repeated value, or two that the folder name rounds alike, would share one folder
        if r.run_id in first:
            raise SweepSpecError(f"{path}: two grid points share the run folder {r.run_id!r} ({first[r.run_id]} and "
                                 f"{r}): repeated values, or values that differ beyond 6 significant digits")
        first[r.run_id] = r
    return SweepSpec(name=str(sweep.get("name", path.stem)), runs=runs)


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
    if is_finished(run_dir, _scenario_file(spec.scenario), spec.command(run_dir)):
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
        atomic_write_text(run_dir / "sweep_stdout.log", stdout + stderr)
        log_error = {}
    except WriteError as exc:            # a full disk: the row says so (it was a traceback that ended the sweep)
        log_error = {"error": str(exc)}
    row["wall_s"] = round(time.perf_counter() - start, 3)
    if returncode != 0 or not is_finished(run_dir):
        tail = (stderr or stdout).strip().splitlines()[-1:] or ["no output"]
        return {**row, "status": _ended_status(returncode), "returncode": returncode, "error": tail[0][:500]}
    return {**row, "status": "ok", **_metrics_row(run_dir, spec), **log_error}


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


def _main(argv: list[str] | None) -> int:
    """``main``'s body: load the spec, run the grid, write the table."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.sweep", description=__doc__)
    parser.add_argument("spec", type=Path, help="sweep TOML (see scenarios/sweeps/demo.toml)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=None, help="default results/sweeps/<name>")
    parser.add_argument("--backend", choices=["local", "ray"], default="local")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    args = parser.parse_args(argv)
    refuse_below_one(parser, args, "workers")     # Ray would start with no CPU and never schedule a run
    try:
        spec = load_spec(args.spec, find_modules=not (args.backend == "ray" and args.address))
    except SweepSpecError as exc:
        parser.error(str(exc))
    out_root = writable_out(parser, args.out or Path("results") / "sweeps" / spec.name)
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
