"""``python -m sim_bridge.run``: one scenario run — THE loop every later feature plugs into as observers.

Per measured 0.1 s step: SUMO step → canonical frame (one vectorised pass over subscriptions) → trajectory
writer → each ``StepObserver``. At the end (also after Ctrl-C or a SUMO error, then marked
``"partial": true``; a SUMO that refuses to start is an error, with no metrics): the SSM device XML and
collision output are parsed and the run folder of DESIGN §8 is written (metrics.json, summary.md,
trajectories.parquet, conflicts.parquet/.csv, conflict_steps.parquet, ssm.xml, collisions.xml, vehicle_ids.csv,
config.json, routes.rou.xml, sumo.log).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, NoReturn, Sequence, TextIO

import numpy as np

from lagat.atomic import OutputFolderError, WriteError, writable_folder
from lagat.cli_checks import (interrupted, named_signal, refuse_below_one, say, signal_of, stop_name, stop_signal,
                               write_failed)
from lagat.omp import passive_omp_wait
from lagat.provenance import provenance
from lagat.schema import BASELINES
from sim_bridge import calibration, run_folder as rf
from sim_bridge.network import role_notes
from sim_bridge.observers import RunMeta, StepObserver
from sim_bridge.scenario import ScenarioConfig, ScenarioError, config_dict, load_scenario, user_scenario
from sim_bridge.sumo_backend import BackendError, check_backend
from sim_bridge.worker_process import WorkerProcess, usable_cores, spawn as spawn_worker

if TYPE_CHECKING:     # libsumo (simulation), pandas (ssm_device) and tqdm are imported where a run needs them,
    from sim_bridge.simulation import Simulation     # so --help and a usage error answer without them


#: the signals that stop a run between two steps, as partial_reason names them: Ctrl-C, the SIGTERM of `kill`,
#: `timeout` or a batch scheduler, and the SIGHUP of a closed terminal (their default action ended the process at
#: once, leaving no metrics and the trajectories in an unreadable temp file)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def stop_between_steps() -> Iterator[list[str | bool]]:
    """Ctrl-C, SIGTERM or SIGHUP takes effect between two steps: it sets the yielded flag to its name
    (``stop_name``), which the loop turns into KeyboardInterrupt before the next step, so a partial folder's
    trajectories, counters and observers agree (a second signal interrupts at once). Handlers can only be set in
    the main thread; elsewhere this is inert. An ignored SIGHUP (``nohup``) stays ignored. SIGINT is unblocked
    meanwhile: a process started by one that blocks it (a Ray worker does, so a Ray sweep's runs inherit the mask)
    would otherwise never see the SIGINT that stops it."""
    flag: list[str | bool] = [False]
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum: int, frame: object) -> None:
        if flag[0]:
            raise KeyboardInterrupt
        flag[0] = stop_name(signum)

    taken = [s for s in STOP_SIGNALS if s != signal.SIGHUP or signal.getsignal(s) is signal.SIG_DFL]
    previous = {signum: signal.signal(signum, handler) for signum in taken}
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    try:
        yield flag
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        for signum, before in previous.items():
            default = signal.default_int_handler if signum == signal.SIGINT else signal.SIG_DFL
            signal.signal(signum, before if before is not None else default)


class _Terminal:
    """A text stream whose writes are dropped where the terminal hung up (SIGHUP; writes to it fail with EIO):
    the progress bar's next write, or its closing one after the step, ended the run without its folder."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream

    def write(self, text: str) -> int:
        with contextlib.suppress(OSError):
            return self.stream.write(text)
        return len(text)

    def flush(self) -> None:
        with contextlib.suppress(OSError):
            self.stream.flush()

    def __getattr__(self, name: str) -> object:      # encoding, isatty, ... as the stream's
        return getattr(self.stream, name)


@contextlib.contextmanager
def quiet_console(enabled: bool = True) -> Iterator[object]:
    """Silence SUMO's C-level console output (its messages also go to sumo.log); yields a stream for tqdm.

    SUMO prints every warning to the process's stdout/stderr; at thousands of emergency-braking warnings per
    run that would drown the progress bar. fds 1/2 are pointed at /dev/null while SUMO runs and restored on
    every exit path; progress and the summary are written to a duplicate of the original stderr.
    """
    if not enabled:
        yield _Terminal(sys.stderr)
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved_out, saved_err = os.dup(1), os.dup(2)
    terminal = os.fdopen(os.dup(saved_err), "w", buffering=1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield _Terminal(terminal)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved_out, 1)
        os.dup2(saved_err, 2)
        for fd in (saved_out, saved_err, devnull):
            os.close(fd)
        with contextlib.suppress(OSError):      # the bar's last line, unflushed, to a terminal that hung up
            terminal.close()


class _SpeedStats:
    """Running mean speed overall and by thirds of the measured window, and distinct tracks."""

    def __init__(self, n_steps: int) -> None:
        self.n_steps = max(n_steps, 1)
        self.sum = np.zeros(3)
        self.count = np.zeros(3)
        self.seen = np.zeros(1024, dtype=bool)

    def add(self, frame: dict[str, np.ndarray], step: int) -> None:
        v = frame["v"]
        third = min(3 * step // self.n_steps, 2)
        self.sum[third] += float(v.sum())
        self.count[third] += len(v)
        ids = frame["vehicle_id"]
        if len(ids):
            top = int(ids.max())
            if top >= len(self.seen):
                self.seen = np.concatenate([self.seen, np.zeros(max(top + 1, 2 * len(self.seen)) - len(self.seen), bool)])
            self.seen[ids] = True

    def mean(self) -> float | None:
        c = self.count.sum()
        return float(self.sum.sum() / c) if c else None

    def by_third(self) -> list[float | None]:
        return [float(s / c) if c else None for s, c in zip(self.sum, self.count)]


def run(config: ScenarioConfig, out_dir: Path | str, observers: Sequence[StepObserver] = (),
        progress: bool = True, quiet: bool = True, ssm: bool = True, command: list[str] | None = None,
        backend: str = "libsumo") -> dict:
    """Run one scenario, write the run folder, return metrics (``partial`` True after Ctrl-C / SUMO error).

    A SUMO that refuses to start raises ``SimulationStartError`` (its reason in the message) and writes no metrics.

    ``ssm=False`` runs without the SSM device (recording at SUMO-alone speed); ``sumo_ssm`` values are then
    null. ``quiet`` keeps SUMO's console warnings out of the terminal (they stay in sumo.log). ``command`` is
    recorded in provenance.json (default: this process's command line). ``backend``: libsumo, traci or gui
    (``sim_bridge.sumo_backend``; the same numbers on each). Another run writing into ``out_dir`` at
    the same time is ``RunFolderBusy``, before anything there is touched. A file that cannot be written (a full
    disk; SUMO's outputs cut short) raises ``WriteError`` naming it, once the folder is written as partial where it
    still fits.
    """
    out = Path(out_dir)
    try:
        check_backend(backend)             # an unknown one, or gui without a display: before the folder is made
        out.mkdir(parents=True, exist_ok=True)
        with rf.held_run_folder(out):
            return _run_in(config, out, observers, progress, quiet, ssm, command, backend)
    finally:
        for obs in observers:      # a worker process spawned for this run that the run never took (it failed first)
            getattr(obs, "release", lambda: None)()


def _run_in(config: ScenarioConfig, out: Path, observers: Sequence[StepObserver], progress: bool, quiet: bool,
            ssm: bool, command: list[str] | None, backend: str) -> dict:
    """``run``'s body, in a run folder this process holds."""
    from tqdm import tqdm

    from sim_bridge.simulation import Simulation, SimulationError
    removed = rf.clear_run_outputs(out, keep=(config.source, config.routes_file, config.net))
    if any(p.name == rf.CONFIG_JSON for p in removed):   # an earlier run's folder: say that it is replaced
        print(f"note: {out} held an earlier run; its files are replaced by this run's", file=sys.stderr)
    rf.write_json(out / rf.CONFIG_JSON, config_dict(config))
    sim = Simulation(config, out, ssm=ssm, backend=backend)
    inputs = {"scenario": config.source if Path(config.source).is_file() else None, "network": sim.net_file,
              "routes": config.routes_file}
    for obs in observers:
        inputs.update(getattr(obs, "inputs", dict)())
    rf.write_json(out / rf.PROVENANCE_JSON, provenance(inputs, command, seed=config.seed))
    meta = RunMeta(scenario=config.name, seed=config.seed, out_dir=out, config=config, lane_map=sim.lane_map,
                   dt=config.step_s, warmup_s=config.warmup_s, n_steps=sim.n_steps, location=sim.location)
    stats = _SpeedStats(sim.n_steps)
    partial_reason: str | None = None
    error: BaseException | None = None
    steps_done = 0
    started: list[StepObserver] = []   # only observers that saw on_start get on_end
    t0 = time.perf_counter()
    with quiet_console(quiet) as term, stop_between_steps() as interrupted:
        # SimulationStartError propagates: no step ran, so the folder keeps only config.json, provenance.json,
        # the generated routes and sumo.log (with SUMO's errors), no metrics a sweep could take for a run
        sim.start(config.seed)
        writer = bar = None
        try:
            writer = rf.TrajectoryWriter(out / rf.TRAJECTORIES)
            meta.id_map = sim.stream.ids
            # a bar where stderr is a terminal (None: tqdm asks it), not carriage returns in a batch log
            bar = tqdm(total=sim.n_warmup_steps + sim.n_steps, desc=f"{config.name} seed {config.seed}",
                       unit="step", file=term, disable=None if progress else True, mininterval=0.5)
            for _ in range(sim.n_warmup_steps):
                if interrupted[0]:
                    raise KeyboardInterrupt
                sim.advance()
                bar.update()
            for obs in observers:
                obs.on_start(meta)
                started.append(obs)
            for step in range(sim.n_steps):
                if interrupted[0]:
                    raise KeyboardInterrupt
                frame = sim.step()
                writer.append(frame)
                stats.add(frame, step)
                for obs in observers:
                    obs.on_step(frame, step)
                steps_done = step + 1
                bar.update()
        except KeyboardInterrupt:
            partial_reason = f"interrupted ({interrupted[0] or 'Ctrl-C'}) at measured step {steps_done}"
        except SimulationError as exc:
            partial_reason = f"SUMO error at measured step {steps_done}: {exc}"
        except BaseException as exc:  # an observer bug: still leave a readable partial folder, then re-raise
            partial_reason = f"{type(exc).__name__} at measured step {steps_done}: {exc}"
            error = exc
        finally:
            if bar is not None:
                bar.close()
            sim.close()
            failure = _close_outputs(writer, out)
            if failure is not None:       # a full disk: the run is partial, its line names the files
                partial_reason, error = partial_reason or str(failure), error or failure
    wall = time.perf_counter() - t0
    meta.partial = partial_reason is not None
    metrics = _finish(config, sim, meta, stats, steps_done, wall, partial_reason, started, ssm)
    # from here on a terminal that hung up (SIGHUP) refuses the lines: ``say`` drops them, the folder is written
    for line in role_notes(sim.lane_map):        # a user's net read without any merge / ramp lane (after SUMO's
        say(f"note: {line}", file=sys.stderr)    # console is back; a SUMO that refused to start says only that)
    for line in (metrics.get("closed_loop") or {}).get("notes") or ():   # a run too short to score a horizon
        say(f"note: {line}", file=sys.stderr)
    if progress:
        say((out / rf.SUMMARY_MD).read_text(encoding="utf-8"))
    if error is not None:
        raise error
    return metrics


def _close_outputs(writer: rf.TrajectoryWriter | None, out: Path) -> WriteError | None:
    """Close the trajectory file (SUMO has closed its outputs) and check SUMO's: a ``WriteError`` naming each file
    that could not be written to its end (a full disk), None when all were. A trajectory file that failed is
    removed, which gives the run's last files (metrics.json) the room it took."""
    from sim_bridge.simulation import cut_short_outputs
    failures = []
    try:
        if writer is not None:
            writer.close()
    except WriteError as exc:
        failures.append(str(exc))
    failures += [f"{path}: cut short (SUMO could not write it to its end)" for path in cut_short_outputs(out)]
    return WriteError("; ".join(failures)) if failures else None


#: bytes a run folder takes per simulated hour (README "Long runs"): free-flowing sqm_w2 (--no-predict, the least of
#: the four sites) and congested sqm_w1 (the most: ~540 MB on the fixed net, ssm.xml ~350 MB, trajectories.parquet
#: ~175 MB; ~580 MB before the fix), rounded up
BYTES_PER_HOUR = (50e6, 600e6)


def _size(n: float) -> str:
    """Bytes as a person reads them: ``14 TB``, ``3.2 GB``, ``640 MB``."""
    unit, scale = next((u, s) for u, s in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3), ("B", 1))
                       if n >= s or s == 1)
    return f"{n / scale:.2g} {unit}" if n / scale < 10 else f"{n / scale:,.0f} {unit}"


def check_room(config: ScenarioConfig, out: Path) -> str | None:
    """Refuse (``ScenarioError``) a ``--duration`` whose run folder, even at the least a run writes, would not fit in
    the free space of ``out``'s disk: ``--duration 1e9`` was taken and ran for ever (with ``--no-progress`` silently)
    until the disk was full. A note to print where the most would not fit; None where it would."""
    return check_room_for(config.duration_s, out, f"--duration {config.duration_s:g} s: the run folder",
                          "give a shorter --duration")


def check_room_for(seconds: float, out: Path, what: str, remedy: str) -> str | None:
    """``check_room`` for ``seconds`` simulated in all (one run's, or a sweep's runs' together) into ``out``, at the
    rates of ``BYTES_PER_HOUR``; ``what`` names the folders in the line, ``remedy`` what to give instead."""
    free = shutil.disk_usage(next(p for p in (out, *out.parents) if p.exists())).free
    low, high = (seconds / 3600.0 * rate for rate in BYTES_PER_HOUR)
    rates = (f"{_size(BYTES_PER_HOUR[0])} per simulated hour, free-flowing sqm_w2; up to "
             f"{_size(BYTES_PER_HOUR[1])}, congested sqm_w1")
    if low > free:
        raise ScenarioError(f"{what} would take at least {_size(low)} ({rates}), more than the {_size(free)} free "
                            f"for {out}: {remedy}, or an --out on a disk with room")
    if high > free:
        return (f"{what} may take up to {_size(high)} ({rates}), more than the {_size(free)} free for {out}; "
                "should the disk fill up, the run stops with an error line naming the file, its folder partial")
    return None


def was_interrupted(metrics: dict) -> bool:
    """Whether ``run`` came back partial because of Ctrl-C, SIGTERM or SIGHUP (it keeps the partial folder and
    returns)."""
    return bool(metrics.get("partial")) and "interrupted" in str(metrics.get("partial_reason"))


def interrupted_exit_code(metrics: dict) -> int:
    """The shell's code for the signal that stopped an interrupted run: 143 for SIGTERM, 129 for SIGHUP, 130 for
    Ctrl-C."""
    return 128 + named_signal(metrics.get("partial_reason"))


def _finish(config: ScenarioConfig, sim: Simulation, meta: RunMeta, stats: _SpeedStats, steps_done: int,
            wall: float, partial_reason: str | None, observers: Sequence[StepObserver], ssm: bool = True) -> dict:
    import pandas as pd

    from sim_bridge.simulation import COLLISIONS_XML, SSM_XML, SUMO_LOG
    from sim_bridge.ssm_device import count_emergency_brakes, parse_collisions, read_ssm, ssm_summary
    out = meta.out_dir
    ids = sim.stream.ids if sim.stream is not None else {}
    conflicts, steps = read_ssm(out / SSM_XML, ids, window_start=config.warmup_s, clock_offset=config.step_s)
    rf.atomic_write_df(out / rf.CONFLICTS, conflicts)
    rf.atomic_write_df(out / rf.CONFLICTS_CSV, conflicts)
    rf.atomic_write_df(out / rf.CONFLICT_STEPS, steps)
    collisions = parse_collisions(out / COLLISIONS_XML, clock_offset=config.step_s)
    rf.atomic_write_df(out / rf.COLLISIONS_CSV, collisions)
    vtypes = sim.stream.vtype_of if sim.stream is not None else {}
    rf.atomic_write_df(out / rf.VEHICLE_IDS, pd.DataFrame(
        {"sumo_id": list(ids), "vehicle_id": list(ids.values()), "vtype": [vtypes.get(k, "") for k in ids]}))
    ttc_thr = dict(zip(config.ssm.measures, config.ssm.thresholds)).get("TTC", 1.5)
    drac_thr = dict(zip(config.ssm.measures, config.ssm.thresholds)).get("DRAC", 3.4)
    simulated = (min(sim.step_index, sim.n_warmup_steps) + steps_done) * config.step_s
    metrics: dict = {
        "scenario": config.name,
        "seed": config.seed,
        "partial": partial_reason is not None,
        "sim": {
            "duration_s": steps_done * config.step_s,
            "steps": steps_done,
            "vehicles_inserted": sim.inserted,
            "vehicles_arrived": sim.arrived,
            "collisions": int(len(collisions)),
            "teleports": sim.teleports,
            "emergency_brakes": count_emergency_brakes(out / SUMO_LOG),
            "mean_speed_mps": stats.mean(),
            "speed_limit_mps": sim.lane_map.speed_limit,
            "wall_s": wall,
            "real_time_factor": simulated / wall if wall > 0 else None,
            "warmup_s": config.warmup_s,
            "vehicles_inserted_measured": sim.inserted_measured,
            "tracks": int(stats.seen.sum()),
            "mean_speed_by_third_mps": stats.by_third(),
        },
        "sumo_ssm": (ssm_summary(conflicts, ttc_thr, drac_thr) if ssm
                     else {"conflicts": None, "ttc_below_threshold": None, "drac_above_threshold": None,
                           "min_ttc_s": None, "device": "off"}),
    }
    if partial_reason is not None:
        metrics["partial_reason"] = partial_reason
    for obs in observers:
        try:
            metrics = rf.merge_sections(metrics, obs.on_end() or {})
        except (Exception, KeyboardInterrupt) as exc:  # a broken or interrupted observer keeps the run folder
            failure = f"{type(obs).__name__}: {str(exc) or type(exc).__name__}"
            metrics.setdefault("observer_errors", []).append(failure)
            metrics["partial"] = True
            metrics.setdefault("partial_reason", f"observer {failure} (its results are missing)")
    extra = calibration.summary_lines(metrics, config.targets)
    for obs in observers:   # observers may add tables to summary.md (closed loop, rollout)
        lines = getattr(obs, "summary_lines", None)
        if lines is not None:
            try:
                extra += lines(metrics)
            except Exception as exc:
                extra += ["", f"(summary of {type(obs).__name__} failed: {exc})"]
    rf.atomic_write_text(out / rf.SUMMARY_MD, rf.summary_markdown(metrics, extra))
    rf.write_json(out / rf.METRICS_JSON, metrics)   # last: a folder with a metrics.json holds the whole run
    return metrics


# ------------------------------------------------------------------------------------------------------ CLI
def add_run_arguments(parser: argparse.ArgumentParser, recording: bool = False) -> None:
    """The common flags of DESIGN §8 (shared with sim_bridge.record). ``recording``: ``--out`` is the folder a
    recording is written to (required there), not the run folder with its default under ``results/``."""
    src = parser.add_argument_group("scenario (give --scenario, or --net and --routes)")
    src.add_argument("--scenario", help="scenario name in scenarios/ (or a path to a .toml)")
    src.add_argument("--net", help="a SUMO .net.xml of your own")
    src.add_argument("--routes", help="its .rou.xml (with --net)")
    parser.add_argument("--duration", type=float, help="measured seconds after the warm-up (default: scenario's)")
    parser.add_argument("--warmup", type=float, help="warm-up seconds, not measured (default: scenario's)")
    parser.add_argument("--seed", type=int, help="random seed, passed to SUMO --seed (default: scenario's)")
    if recording:
        parser.add_argument("--out", type=Path, required=True,
                            help="folder of the recording <scenario>_seed<seed>.txt|.csv and (unless --from-run) of "
                                 "the run it is made from, <scenario>_seed<seed>_run/")
    else:
        parser.add_argument("--out", type=Path, help="run folder (default results/<scenario>/<time>-seed<seed>/)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar / printed summary")
    sumo = parser.add_mutually_exclusive_group()
    sumo.add_argument("--traci", dest="backend", action="store_const", const="traci", default="libsumo",
                      help="drive a sumo server over TraCI's socket instead of libsumo in-process (same numbers, "
                           "slower; README \"SUMO backends\")")
    sumo.add_argument("--gui", dest="backend", action="store_const", const="gui",
                      help="watch the run in sumo-gui (TraCI; needs a display)")
    parser.add_argument("--demand-scale", type=float,
                        help="multiply every flow's rate (sweeps over demand; a scenario's [[flows]], not --routes)")
    parser.add_argument("--set", action="append", default=[], metavar="VTYPE.PARAM=VALUE",
                        help="set a driver parameter of a scenario's vehicle type, e.g. car_assertive.tau=0.6 "
                             "(repeatable; not with --routes)")


def config_from_args(args: argparse.Namespace) -> ScenarioConfig:
    """The scenario of the common flags; a ``--gui`` without a display is refused here, before anything starts."""
    try:
        check_backend(getattr(args, "backend", "libsumo"))
    except BackendError as exc:
        raise ScenarioError(f"--gui: {exc}") from None
    if args.scenario and (args.net or args.routes):
        raise ScenarioError("give either --scenario or --net/--routes, not both")
    if args.scenario:
        cfg = load_scenario(args.scenario)
    elif args.net and args.routes:
        cfg = user_scenario(args.net, args.routes)
    else:
        raise ScenarioError("give --scenario NAME, or --net FILE --routes FILE")
    cfg = cfg.with_overrides(duration_s=args.duration, warmup_s=args.warmup, seed=args.seed,
                             checkpoint=getattr(args, "checkpoint", None))
    if getattr(args, "demand_scale", None) is not None:
        cfg = cfg.with_demand_scale(args.demand_scale)
    if getattr(args, "set", None):
        cfg = cfg.with_vtype_params(dict(_parse_assignment(a) for a in args.set))
    return cfg


def _parse_assignment(text: str) -> tuple[str, float | str]:
    """``key=value`` of ``--set``; numbers become floats, anything else stays a string (e.g. normc(...))."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ScenarioError(f"--set {text!r}: expected VTYPE.PARAM=VALUE")
    try:
        return key.strip(), float(value)
    except ValueError:
        return key.strip(), value.strip()


def predictor_spec(predictors: str | None, checkpoint: str | Path | None,
                   find_modules: bool = True) -> tuple[list[tuple[str, Path | str | None]], Path]:
    """A ``--predictors`` list as ``(name, checkpoint, "module.path:attribute" or None)`` pairs, resolved against
    ``checkpoint`` (the reference one when None), and that LA-GAT checkpoint. Names and files are checked, and
    (``find_modules``) a predictor of one's own's module is found, but nothing is loaded or run, so a CLI that
    starts runs (this one, sweep, sweep_bench) refuses a bad value before any; raises ``ValueError`` /
    ``FileNotFoundError`` with the message to print."""
    from lagat.predictors import REFERENCE_CHECKPOINT, find_predictor_module
    from sim_bridge.online import resolve_predictors
    ckpt = Path(checkpoint) if checkpoint else REFERENCE_CHECKPOINT
    if checkpoint and not ckpt.is_file():
        raise FileNotFoundError(f"--checkpoint {ckpt}: file not found")
    names = [n for n in predictors.split(",") if n.strip()] if predictors else None
    spec = resolve_predictors(names, ckpt)
    for name, source in spec:
        if find_modules and isinstance(source, str):
            find_predictor_module(source, name)
    return spec, ckpt


def build_observers(args: argparse.Namespace, config: ScenarioConfig,
                    worker_process: WorkerProcess | None = None) -> list[StepObserver]:
    """Observers of a CLI run: the closed loop (sim_bridge.closed_loop) unless ``--no-predict``, and the
    predictor-driven rollout with ``--drive-share``. Checkpoints are loaded and validated here, before
    SUMO starts; a bad one raises ``CheckpointError`` / ``FileNotFoundError`` / ``ValueError``.
    ``worker_process`` (``early_worker``) is the closed loop's if it predicts in a process (the observer stops it
    otherwise)."""
    if getattr(args, "no_predict", False):   # main refused every PREDICTION_FLAGS flag given with it
        return []
    from sim_bridge.closed_loop import ClosedLoopConfig, ClosedLoopObserver
    from sim_bridge.online import load_predictors
    from sim_bridge.predict_worker import resolve_pipeline
    listed = getattr(args, "predictors", None)
    spec, ckpt = predictor_spec(listed, getattr(args, "checkpoint", None) or config.checkpoint)
    if not listed and not any(path is not None for _, path in spec):
        print(f"warning: no checkpoint at {ckpt}; predicting with the baselines only (cv, ca)", file=sys.stderr)
    predictors = load_predictors(spec)
    cl = ClosedLoopConfig(predict_every=getattr(args, "predict_every", 1),
                          conflict_every=getattr(args, "conflict_every", 10),
                          threads=getattr(args, "threads", None), plots=not getattr(args, "no_plots", False),
                          pipeline=resolve_pipeline(getattr(args, "pipeline", "off"), predictors),
                          compile=getattr(args, "compile", False), jit=getattr(args, "jit", False),
                          tick_group=getattr(args, "tick_group", 4),
                          draw_paths=getattr(args, "backend", "libsumo") == "gui")
    observers: list[StepObserver] = [ClosedLoopObserver(predictors, cl, worker_process=worker_process)]
    if getattr(args, "drive_share", 0.0):
        from sim_bridge.rollout import RolloutConfig, RolloutObserver
        drive_name = getattr(args, "drive_predictor", "lagat")
        driver = next((p for p in predictors if p.name == drive_name), None)
        if driver is None:
            raise ValueError(f"--drive-predictor {drive_name!r} is not among the predictors "
                             f"{[p.name for p in predictors]}")
        scale = getattr(args, "demand_scale", None)
        knobs = ([] if scale is None else ["--demand-scale", repr(scale)]) + \
            [f for a in getattr(args, "set", []) for f in ("--set", a)]
        observers.append(RolloutObserver(driver, RolloutConfig(share=args.drive_share, seed=config.seed,
                                                               scenario_args=tuple(knobs))))
    return observers


#: flags (argparse dests) that only act on prediction: ``build_observers`` reads none of them with --no-predict
PREDICTION_FLAGS = ("checkpoint", "predictors", "predict_every", "conflict_every", "threads", "no_plots",
                    "pipeline", "compile", "jit", "tick_group", "drive_share", "drive_predictor")


def early_worker(args: argparse.Namespace) -> WorkerProcess | None:
    """The prediction worker process, spawned before this process imports torch, where the run will likely predict
    in one (``--pipeline auto`` with two or more usable cores, or ``process``): the two start-ups (~3.5 s each:
    torch and PyG) then run side by side, and the worker is ready for the first tick instead of ~3 s into the
    measured steps. Whether ``auto`` means a process is known only once the predictors are loaded (baselines
    alone: inline); a worker not needed then is stopped during its start-up (``build_observers``), and none is
    spawned for a ``--predictors`` list of baselines alone."""
    if getattr(args, "no_predict", False) or getattr(args, "pipeline", "off") not in ("auto", "process"):
        return None
    listed = [n.strip() for n in (getattr(args, "predictors", None) or "").split(",") if n.strip()]
    if args.pipeline == "auto" and (usable_cores() < 2 or (listed and set(listed) <= set(BASELINES))):
        return None
    return spawn_worker(preload=True)


def parse_args_noting_given(parser: argparse.ArgumentParser, argv: Sequence[str] | None,
                            dests: Sequence[str], known: bool = False) -> tuple[argparse.Namespace, list[str]]:
    """``parser.parse_args(argv)`` (``parse_known_args`` with ``known``) and which of ``dests`` the command line
    gave — also one typed out with its default value (``--conflict-every 10``), which comparing with the default
    would miss; argparse leaves an attribute already in the namespace alone, so a placeholder there survives
    exactly when not given."""
    unset = object()
    start = argparse.Namespace(**dict.fromkeys(dests, unset))
    args = parser.parse_known_args(argv, start)[0] if known else parser.parse_args(argv, start)
    given = [d for d in dests if getattr(args, d) is not unset]
    for dest in set(dests) - set(given):
        setattr(args, dest, parser.get_default(dest))
    return args, given


def _refuse(message: str) -> NoReturn:
    raise argparse.ArgumentError(None, message)


def read_partial_command(argv: Sequence[str], dests: Sequence[str] = PREDICTION_FLAGS
                         ) -> tuple[argparse.Namespace, list[str]]:
    """A (partial) command line such as a sweep's ``extra_args``, read by this CLI's own parser (abbreviations
    and ``--flag=value`` as the run would take them), and which of ``dests`` it gives, as ``--flag`` names.
    Raises ``argparse.ArgumentError`` for a value the run would refuse (``--predict-every abc``), and for an
    ambiguous abbreviation (``--se``: seed or set?), which argparse's ``exit_on_error=False`` leaves to its usage
    text and exit 2 (a sweep printed the run's usage, naming neither its file nor the key)."""
    parser = build_parser(exit_on_error=False)
    parser.error = _refuse                      # type: ignore[method-assign]
    args, given = parse_args_noting_given(parser, list(argv), dests, known=True)
    return args, [f"--{d.replace('_', '-')}" for d in given]


def build_parser(exit_on_error: bool = True) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.run", description=__doc__.splitlines()[0],
                                     exit_on_error=exit_on_error)
    add_run_arguments(parser)
    parser.add_argument("--no-predict", action="store_true", help="run SUMO and the SSM device only")
    parser.add_argument("--checkpoint", help="LA-GAT checkpoint (default results/reference/lagat_finetuned.pt; "
                                             "ablation checkpoints are looked up beside it)")
    loop = parser.add_argument_group("closed loop (sim_bridge.closed_loop)")
    loop.add_argument("--predictors", help="comma list of lagat,nolane,lstm,cv,ca; a model may name its checkpoint, "
                                           "e.g. lstm=runs/finetune-lstm/best.pt, LABEL=CHECKPOINT scores any "
                                           "checkpoint under a label, LABEL=module.path:attribute a predictor of "
                                           "one's own; the first is paired with every other one (default: every "
                                           "model with a checkpoint beside --checkpoint, plus cv and ca)")
    loop.add_argument("--predict-every", type=int, default=1, help="steps between prediction ticks (1 = 0.1 s)")
    loop.add_argument("--conflict-every", type=int, default=10,
                      help="score the predicted conflicts of one tick every N steps (default 10 = 1 s)")
    loop.add_argument("--threads", type=int, help="torch threads for the online forward passes (default 1)")
    loop.add_argument("--no-plots", action="store_true", help="no closed-loop figures")
    loop.add_argument("--pipeline", nargs="?", const="process", default="auto",
                      choices=("auto", "process", "thread", "off"),
                      help="run the forward passes in a worker process (or thread) while SUMO computes the next "
                           "step; same numbers. auto (default): a process when 2+ cores are free to this process "
                           "and a model predicts; off: inline; --pipeline alone: process")
    loop.add_argument("--tick-group", type=int, default=4, metavar="N",   # ClosedLoopConfig's (tested)
                      help="predict N consecutive ticks in one forward pass per predictor (default 4; 1: a pass "
                           "per tick); outputs equal to 1's to float rounding, the same N gives the same numbers")
    speed = loop.add_mutually_exclusive_group()
    speed.add_argument("--compile", action="store_true",
                       help="torch.compile the models before the run (~10-15 s once; outputs equal to float "
                            "rounding; measured no faster inside the loop on the 2-core development VM)")
    speed.add_argument("--jit", action="store_true",
                       help="TorchScript-trace the models before the run (~0.5 s once; outputs equal bit for bit; "
                            "the forward pass alone 1.3-1.6x faster, the whole loop's wall 0.82-0.95x; see "
                            "README Benchmarks)")
    loop.add_argument("--drive-share", type=float, default=0.0,
                      help="share of vehicles moved by the predictor instead of SUMO's driver model (0..1)")
    loop.add_argument("--drive-predictor", default="lagat", help="predictor that drives (default lagat)")
    return parser


def _before_run(parser: argparse.ArgumentParser, args: argparse.Namespace, cfg: ScenarioConfig,
                stop: list[str | bool]) -> tuple[list[StepObserver], Path | None]:
    """The observers (predictors loaded and checked, the worker spawned first) and the run folder, or a usage
    error (exit 2) before SUMO starts; no folder (None) once ``stop`` (``stop_between_steps``'s flag) is set."""
    spare = early_worker(args)
    try:
        observers = build_observers(args, cfg, spare)
    except (ValueError, FileNotFoundError) as exc:   # CheckpointError is a ValueError: refused before SUMO starts
        parser.exit(2, f"error: {exc}\n")
    finally:     # one no worker took (a refusal, a second Ctrl-C): reaped here, not left to the exit handlers
        if spare is not None and not spare.adopted:
            spare.stop()
    if stop[0]:
        return observers, None
    try:
        note = check_room(cfg, args.out or Path("results"))    # before the folder is made: a refusal leaves none
        out = writable_folder(args.out) if args.out else rf.default_run_dir(cfg.name, cfg.seed)
    except (ScenarioError, OutputFolderError) as exc:
        parser.exit(2, f"error: {exc}\n")
    if note:
        print(f"note: {note}", file=sys.stderr)
    return observers, out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, given = parse_args_noting_given(parser, argv, PREDICTION_FLAGS)
    if args.no_predict and given:    # were silently ignored: the run has no prediction for them to set
        flags = ", ".join(f"--{d.replace('_', '-')}" for d in given)
        parser.error(f"{flags} {'acts' if len(given) == 1 else 'act'} only with prediction on; not with --no-predict")
    try:
        cfg = config_from_args(args)
    except ScenarioError as exc:
        parser.exit(2, f"error: {exc}\n")
    # --threads 0 was 1, silently
    refuse_below_one(parser, args, "predict_every", "conflict_every", "threads", "tick_group")
    if not 0.0 <= args.drive_share <= 1.0:
        parser.exit(2, f"error: --drive-share {args.drive_share}: must be within [0, 1]\n")
    passive_omp_wait(args.threads)      # before the worker is spawned: it inherits the environment
    # Seconds of imports and checkpoint loading come before the run's own signal handling: a Ctrl-C there was a
    # KeyboardInterrupt traceback, a SIGTERM a silent end. Taken between the steps of the start-up instead (raised
    # inside torch's import, an exception from a handler can abort the process in its C++ code); a second one stops
    # at once.
    try:
        with stop_between_steps() as stop:
            observers, out = _before_run(parser, args, cfg, stop)
            from sim_bridge.simulation import SimulationError
    except KeyboardInterrupt as exc:
        stop, observers = [stop_name(signal_of(exc))], []
    if stop[0]:
        for observer in observers:    # the worker process, stopped now rather than by the exit handlers
            getattr(observer, "release", lambda: None)()
        return interrupted("before the simulation started; nothing was run", stop_signal(stop[0]))
    try:
        command = None if argv is None else [sys.executable, "-m", "sim_bridge.run", *argv]
        metrics = run(cfg, out, observers, progress=not args.no_progress, command=command, backend=args.backend)
    except SimulationError as exc:   # SUMO did not even start (a bad network, routes or vType)
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except rf.RunFolderBusy as exc:
        parser.exit(2, f"error: {exc}\n")
    except WriteError as exc:        # a full disk: the folder is marked partial where metrics.json could be written
        return write_failed(exc)
    say(f"run folder: {out}")
    if metrics["partial"]:
        say(f"PARTIAL: {metrics.get('partial_reason')}", file=sys.stderr)
        return interrupted_exit_code(metrics) if was_interrupted(metrics) else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
