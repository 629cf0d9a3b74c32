"""The closed-loop observer: LA-GAT and baselines inside the run loop, scored as the simulation goes.

Per measured step (``on_step``): the frame is first the future of earlier ticks (``FutureScorer.observe``;
completed ticks are scored and, on the conflict cadence, their predicted conflicts collected), then pushed
into the ``HistoryBuffer``; on a prediction tick (every ``predict_every`` steps) ``OnlinePredictor`` runs one
batched forward pass per predictor over all vehicles with a full history. With ``pipeline`` (``--pipeline``,
``sim_bridge.predict_worker``) a worker process (or thread) takes the ticks it has room for while the main
thread lets SUMO compute the next steps (libsumo stays on the main thread) and observes, scores and buffers
them, and predicts the other ticks itself; ticks are registered in tick order, and the numbers are the same
as without it. A tick where any predictor fails (exception or non-finite output) is logged, counted and
skipped for all predictors, so every predictor is scored on the same (tick, vehicle) samples.

At the end (``on_end``, also after Ctrl-C): pending ticks are scored with what their futures hold, the SSM
device conflicts (already parsed by the run loop) are compared with ``lagat.ssm.ssm_events`` on the
simulated trajectories (``ssm_agreement``) and with the predicted conflicts (``conflict_prediction``), and
the plots are written. Sections: ``prediction``, ``ssm_agreement``, ``conflict_prediction``,
``closed_loop`` (cadence, ticks, failures, per-stage timings).
"""
from __future__ import annotations

import logging
import time
import warnings
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import pandas as pd
import torch

from lagat.bootstrap import paired_markdown
from lagat.predictors import prepare_models
from lagat.schema import CANONICAL_COLUMNS, DT, HORIZON_NAMES, HORIZON_STEPS, T_OBS
from sim_bridge import run_folder as rf
from sim_bridge.conflict_prediction import ConflictPredictionScorer, conflict_table_lines, spacing_phrase
from sim_bridge.conflict_prediction import fmt_cell as _f   # one cell format for every summary table
from sim_bridge.observers import RunMeta
from sim_bridge.online import (BASELINES, MODEL_FILES, HistoryBuffer, OnlinePredictor, TickPrediction,
                               set_torch_threads)
from sim_bridge.predict_worker import PIPELINE_MODES, PredictionWorker, TickPipeline
from sim_bridge.scoring import FutureScorer, PendingTick
from sim_bridge.ssm_agreement import AGREEMENT_COLUMNS, agreement_lines, ssm_agreement
from sim_bridge.worker_process import WorkerProcess

log = logging.getLogger(__name__)
TIME_SPACE_DEFAULT = ("lagat", "cv")   # of the built-in predictors, the two one lane's diagram shows legibly


def time_space_predictors(names: Iterable[str]) -> list[str]:
    """Predictors drawn in the time–space diagram: LA-GAT, constant velocity and every checkpoint the user
    labelled (``--predictors LABEL=FILE``); the first predictor if none of these runs."""
    names = list(names)
    builtin = (*MODEL_FILES, *BASELINES)
    return [n for n in names if n in TIME_SPACE_DEFAULT or n not in builtin] or names[:1]


def trajectory_columns(ssm_agreement: bool, plots: bool) -> list[str]:
    """The columns of trajectories.parquet that ``on_end`` reads: those of the SSM agreement and of the
    time–space diagram, where they run (none: the file is not read). All 18 made the end of a long run its
    memory peak."""
    need = set(AGREEMENT_COLUMNS) if ssm_agreement else set()
    if plots:
        from sim_bridge.loop_plots import TIME_SPACE_COLUMNS   # matplotlib: only when plotting
        need |= set(TIME_SPACE_COLUMNS)
    return [c for c in CANONICAL_COLUMNS if c in need]


@dataclass(frozen=True)
class ClosedLoopConfig:
    predict_every: int = 1          # steps between prediction ticks (1 = every 0.1 s)
    conflict_every: int = 10        # score the first tick of every block of this many steps, from the first tick
    threads: int | None = None      # torch intra-op threads during the run (default 1, online.set_torch_threads)
    plots: bool = True
    plot_every: int = 50            # frames between time-space samples
    max_plot_samples: int = 40
    ssm_agreement: bool = True
    pipeline: str | None = None     # "process" / "thread": tick t's forward passes in a worker (None = inline)
    compile: bool = False           # torch.compile the models before the first step (ModelPredictor.compile)
    jit: bool = False               # TorchScript-trace them instead (ModelPredictor.jit; same outputs bit for bit)
    # Consecutive ticks per forward pass (``--tick-group``; predict_worker.TickPipeline): four cost ~0.75 × four
    # passes on sqm_w2 and left every figure of the sqm_w1 and sqm_w2 runs checked equal to a pass per tick's;
    # eight or sixteen saved no more wall (README "--tick-group")
    tick_group: int = 4
    draw_paths: bool = False        # the first predictor's paths as SUMO polygons (gui_paths; --gui sets it)

    def __post_init__(self) -> None:
        if self.predict_every < 1:
            raise ValueError(f"predict_every must be >= 1, got {self.predict_every}")
        if self.conflict_every < 1:
            raise ValueError(f"conflict_every must be >= 1, got {self.conflict_every}")
        if self.tick_group < 1:
            raise ValueError(f"tick_group must be >= 1, got {self.tick_group}")
        if self.pipeline not in (None, *PIPELINE_MODES):
            raise ValueError(f"pipeline must be one of {PIPELINE_MODES} or None, got {self.pipeline!r}")
        if self.compile and self.jit:
            raise ValueError("compile (--compile) and jit (--jit) exclude each other; choose one")


def coverage_notes(n_steps: int, predict_every: int) -> list[str]:
    """Why a run can have no prediction tick, or no sample at a horizon, whatever the traffic: a tick is a
    measured step ``s`` with ``s % predict_every == 0`` whose vehicles have all ``T_OBS`` (3 s) frames — step
    ``T_OBS - 1`` at the earliest, the history being filled from the first measured step —, and a sample at
    horizon H needs the H steps after it within the run. A run shorter than that (or a ``--predict-every``
    larger than it) otherwise reports ``n`` 0 and ADE null with no reason given."""
    first = -(-(T_OBS - 1) // predict_every) * predict_every     # first step a tick can have a full history
    if first >= n_steps:
        return [f"no prediction tick: a tick needs a full {T_OBS * DT:g} s history (measured step {first} at the "
                f"earliest with --predict-every {predict_every}), and the run measured {n_steps} steps "
                f"({n_steps * DT:g} s)"]
    missing = [HORIZON_NAMES[h] for h in HORIZON_STEPS if first + h > n_steps - 1]
    if missing:
        return [f"no sample at {', '.join(missing)}: the future does not fit in the run's {n_steps} measured steps "
                f"after the first tick with a full {T_OBS * DT:g} s history (step {first}); a run needs "
                f"{T_OBS * DT:g} s + the horizon"]
    return []


def _pct(a: list[float], q: float) -> float | None:
    return float(np.percentile(a, q)) if a else None


class ClosedLoopObserver:
    """A ``StepObserver`` running predictors online and scoring them against the simulation."""

    def __init__(self, predictors: Sequence, config: ClosedLoopConfig = ClosedLoopConfig(),
                 teleports: Callable[[], set[int]] | None = None, worker_process: WorkerProcess | None = None) -> None:
        """``worker_process``: one spawned ahead (``sim_bridge.worker_process.spawn``), used with ``pipeline``
        ``"process"`` and stopped otherwise."""
        self.config = config
        self.online = OnlinePredictor(predictors)
        self.probabilistic = {p.name: bool(getattr(p, "probabilistic", False)) for p in predictors}
        self._teleports = teleports
        self.meta: RunMeta | None = None
        # A worker process is taken (or spawned) now so that its start-up (importing torch and PyG, ~3.5 s) overlaps
        # SUMO's start and warm-up; it is shut down at the end of the run, or when this observer is collected.
        self._spawned = None
        if config.pipeline == "process":
            self._spawned = PredictionWorker(self.online, "process", config.threads, config.compile, config.jit,
                                             process=worker_process)
        elif worker_process is not None:
            worker_process.stop()
        if self._spawned is not None:
            weakref.finalize(self, self._spawned.shutdown)

    def release(self) -> None:
        """Stop the worker process spawned for a run that did not start this observer (``run`` calls it at its end):
        a run that failed before its measured steps (SUMO refused to start, an unknown network) left the worker
        (~490 MiB) alive as long as the observer lived — in a notebook, as long as the error's traceback is kept. A
        later run with this observer spawns a fresh one."""
        worker, self._spawned = self._spawned, None
        if worker is not None:
            worker.shutdown()

    def inputs(self) -> dict[str, Path | None]:
        """Input files of this observer for provenance.json: each predictor's checkpoint (None: a baseline)."""
        return {f"checkpoint.{p.name}": getattr(p, "path", None) for p in self.online.predictors}

    # ------------------------------------------------------------------------------------ StepObserver
    def on_start(self, meta: RunMeta) -> None:
        self.meta = meta
        # the process's torch thread count, put back by on_end: a run started from Python (a notebook, a
        # script that trains afterwards) must not leave torch on the loop's one thread for the rest of the process
        self._threads_before = torch.get_num_threads()
        self.threads = set_torch_threads(self.config.threads)
        # compiled / traced before the simulation's first step (and after the thread count is set: inductor reads
        # it); any tick may be predicted here, so every model is; a worker process prepares its own copies
        self.compiled = prepare_models(self.online.predictors, self.config.compile, self.config.jit)
        worker, self._spawned = self._spawned, None
        if worker is None and self.config.pipeline is not None:
            worker = PredictionWorker(self.online, self.config.pipeline, self.threads, self.config.compile,
                                      self.config.jit)
        self.pipeline = TickPipeline(self.online, worker, self.config.tick_group)
        self._span = [time.perf_counter(), time.process_time(), 0.0, 0.0]   # start; its last step's end (wall, cpu)
        thr = dict(zip(meta.config.ssm.measures, meta.config.ssm.thresholds))
        self.ttc_thr, self.drac_thr = float(thr.get("TTC", 1.5)), float(thr.get("DRAC", 3.4))
        self.buffer = HistoryBuffer()
        self.paths = None
        if self.config.draw_paths:
            from sim_bridge.gui_paths import PathDrawer
            from sim_bridge.simulation import sumo_api
            self.paths = PathDrawer(sumo_api(), meta.lane_map, meta.id_map, self.online.names[0])
        self.scorer = FutureScorer(self.online.names, self.probabilistic)
        self.conflicts = ConflictPredictionScorer(self.online.names, self.ttc_thr, self.drac_thr, meta.dt,
                                                  self.config.conflict_every)
        if self._teleports is None:
            from sim_bridge.simulation import starting_teleports
            self._teleports = lambda: starting_teleports(meta.id_map)
        self.ticks = 0
        self.failed_ticks = 0
        self.failures: dict[str, int] = {}
        # seconds; "score" / "wait" inside the steps, the "*_at_end" ones after the last step (its last
        # ticks' collection, the scoring of the futures it cut short), so no per-step stage carries them
        self.timing = {"predict": [], "observe": [], "step": [], "conflicts": 0.0, "score": 0.0, "buffer": 0.0,
                       "wait": 0.0, "wait_at_end": 0.0, "score_at_end": 0.0}
        self.nodes = 0
        self.teleport_frames: dict[int, list[int]] = {}
        self.plot_samples: list[dict] = []
        self._last_plot = -1

    def on_step(self, frame: dict[str, np.ndarray], step: int) -> None:
        t0 = time.perf_counter()
        # the frame is the future of earlier ticks
        teleported = self._teleports()
        if teleported and len(frame["frame"]):      # where our SSM must not fit a speed across the jump
            for v in teleported:
                self.teleport_frames.setdefault(int(v), []).append(int(frame["frame"][0]))
        done = self.scorer.observe(frame, teleported)
        for p in done:
            self._complete(p)
        t1 = time.perf_counter()
        self.buffer.push(frame, restart=teleported)
        tick = step % self.config.predict_every == 0 and len(frame["frame"])
        windows = self.buffer.windows() if tick else None
        t2 = time.perf_counter()
        self.timing["buffer"] += t2 - t1
        if tick:
            job = (int(frame["frame"][0]), float(frame["t"][0]), self.scorer.ring.count, t2 - t1)
            self.pipeline.put(job, windows, job[0])
        self._collect_timed()
        self.timing["observe"].append(t1 - t0)
        end = time.perf_counter()
        self.timing["step"].append(end - t0)
        self._span[2:] = end, time.process_time()

    def _collect_timed(self, final: bool = False) -> None:
        """Register the ticks that are done, in tick order. A tick in the worker is registered a few steps
        later with the ring index of its first future frame, so scoring it late is exact (its 5 s future
        completes 50 frames later); the loop observes, scores and buffers while the worker predicts."""
        t = time.perf_counter()
        for job, tick, seconds, lost in self.pipeline.collect(final):
            if lost is not None:
                self._fail(job[0], {"worker": lost})
            else:
                self._register(job, tick, seconds)
        self.timing["wait_at_end" if final else "wait"] += time.perf_counter() - t

    def _register(self, job: tuple, tick: TickPrediction | None, t_pred: float) -> None:
        fidx, t, first, t_windows = job
        self.timing["predict"].append(t_windows + t_pred)
        if tick is None:
            return
        if tick.failed:
            self._fail(fidx, tick.failed)
            return
        self.scorer.add(tick, t, first=first)
        if self.paths is not None:
            self.paths.draw(tick)
        self.ticks += 1
        self.nodes += tick.n

    def _fail(self, fidx: int, failed: dict[str, str]) -> None:
        self.failed_ticks += 1
        for name in failed:
            self.failures[name] = self.failures.get(name, 0) + 1
        msg = f"prediction tick at frame {fidx} skipped: " + "; ".join(f"{k}: {v}" for k, v in failed.items())
        log.warning(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=4)

    def _complete(self, p: PendingTick, at_end: bool = False) -> None:
        t = time.perf_counter()
        self.scorer.score(p, at_end=at_end)
        self.timing["score_at_end" if at_end else "score"] += time.perf_counter() - t
        if at_end:
            return
        if self.conflicts.wants(p.pred.frame):
            t = time.perf_counter()
            self.conflicts.add(p)
            self.timing["conflicts"] += time.perf_counter() - t
        if (self.config.plots and len(self.plot_samples) < self.config.max_plot_samples
                and p.pred.frame // self.config.plot_every != self._last_plot):
            self._last_plot = p.pred.frame // self.config.plot_every
            rec_names = np.array(p.pred.recordings, dtype=object)[p.scene]
            means = {n: p.pred.means(n)[50][..., 0].astype(np.float64) + p.last_pos[:, :1]
                     for n in time_space_predictors(p.pred.raw)}
            self.plot_samples.append({"t": p.t, "ids": p.ids, "lane": p.lane, "recording": rec_names,
                                      "x0": p.last_pos[:, 0], "true_x": p.future[..., 0].copy(),
                                      "present": p.present.copy(), "pred_x": means})

    def on_end(self) -> dict:
        try:
            return self._end()
        finally:      # after every figure is computed, so none of them depends on the caller's thread count
            torch.set_num_threads(self._threads_before)

    def _end(self) -> dict:
        meta = self.meta
        w0, c0 = time.perf_counter(), time.process_time()
        # this process's forward seconds inside the steps: the last block, not full yet, is predicted after them
        self._forward_in_steps = dict(self.online.timing)
        # the simulation has ended (a GUI's connection is closed): the ticks registered now are scored, not drawn
        self.paths = None
        try:
            self._collect_timed(final=True)
        finally:
            self.pipeline.shutdown()
        # the measured steps (SUMO, streaming, predicting, scoring) and the last ticks' collection: what the
        # issue's real-time factor is about; not the warm-up, start-up, or the end-of-run analysis below
        last_wall, last_cpu = (self._span[2], self._span[3]) if self._span[2] else (w0, c0)
        measured = {"measured_wall_s": last_wall - self._span[0] + time.perf_counter() - w0,
                    "measured_cpu_s": last_cpu - self._span[1] + time.process_time() - c0}
        for p in self.scorer.flush():
            self._complete(p, at_end=True)
        out = meta.out_dir
        conflicts_path = out / rf.CONFLICTS
        conflicts = pd.read_parquet(conflicts_path) if conflicts_path.is_file() else None
        steps_path = out / rf.CONFLICT_STEPS
        steps = pd.read_parquet(steps_path) if steps_path.is_file() else None
        device_on = conflicts is not None and (out / rf.SSM_XML).is_file()   # this run's: cleared at its start
        traj_path = out / rf.TRAJECTORIES
        columns = trajectory_columns(device_on and self.config.ssm_agreement, self.config.plots)
        traj = rf.read_trajectories(traj_path, columns) if columns and traj_path.is_file() else pd.DataFrame()
        metrics: dict = {"prediction": self.scorer.result(), "prediction_paired": self.scorer.paired()}
        rf.atomic_write_df(out / rf.PREDICTION_VEHICLES, self.scorer.vehicle_table())
        if device_on:
            cp = self.conflicts.result(conflicts, steps, partial=meta.partial)
            metrics["conflict_prediction"] = cp
            rf.atomic_write_df(out / rf.CONFLICT_PAIRS, self.conflicts.pair_table)
            rf.atomic_write_df(out / rf.CONFLICT_LEADS, self.conflicts.lead_table)
            if self.config.ssm_agreement and len(traj):
                t = time.perf_counter()
                sec, ours, dev = ssm_agreement(traj, conflicts, meta.dt, self.ttc_thr, self.drac_thr,
                                               breaks=self.teleport_frames)
                sec["wall_s"] = time.perf_counter() - t
                sec["partial"] = meta.partial
                metrics["ssm_agreement"] = sec
                rf.atomic_write_df(out / rf.SSM_PAIRS_OURS, ours)
                rf.atomic_write_df(out / rf.SSM_PAIRS_DEVICE, dev)
        steps = self.timing["step"]
        pred = self.timing["predict"]
        metrics["closed_loop"] = {
            "predictors": self.online.names, "predict_every_steps": self.config.predict_every,
            "tick_group": self.config.tick_group,
            "pipeline": self.config.pipeline, **self._prepared("", self.compiled), **self._worker_metrics(),
            "conflict_every_steps": self.config.conflict_every, "torch_threads": self.threads,
            "ticks": self.ticks, "ticks_failed": self.failed_ticks, "failures": self.failures,
            "ticks_scored": self.scorer.ticks_scored, "nodes_predicted": self.nodes,
            "mean_nodes_per_tick": self.nodes / self.ticks if self.ticks else None,
            "tick_latency_ms": {"p50": _ms(_pct(pred, 50)), "p99": _ms(_pct(pred, 99)), "max": _ms(max(pred, default=None))},
            "observer_step_ms": {"p50": _ms(_pct(steps, 50)), "p99": _ms(_pct(steps, 99))},
            "observer_wall_s": float(sum(steps)), "conflict_scoring_wall_s": self.timing["conflicts"],
            "stage_ms_per_step": self._stage_ms(len(steps)), **measured,
            "after_last_step_s": {"wait_for_prediction": self.timing["wait_at_end"],
                                  "scoring": self.timing["score_at_end"]},
            "partial": meta.partial,
        }
        metrics["closed_loop"]["notes"] = coverage_notes(len(steps), self.config.predict_every)
        if self.config.plots:
            metrics["closed_loop"]["plots"] = self._plots(metrics, traj)
        return metrics

    def _worker_metrics(self) -> dict:
        w, pl = self.pipeline.worker, self.pipeline
        return {"worker_start_s": w.start_s if w is not None else None, "worker_failed": pl.worker_failed,
                **self._prepared("worker_", w.compile_s if w is not None else {}), "ticks_in_worker": pl.in_worker,
                "ticks_before_worker_ready": pl.before_ready if w is not None else None,
                "worker_peak_rss_mib": w.peak_rss_mib if w is not None else None}

    def _prepared(self, prefix: str, seconds: dict[str, float]) -> dict[str, dict[str, float]]:
        """``{prefix}compile_s`` / ``{prefix}jit_s``: the seconds each model took to be compiled / traced (the one
        not asked for is empty)."""
        return {f"{prefix}compile_s": seconds if self.config.compile else {},
                f"{prefix}jit_s": seconds if self.config.jit else {}}

    def _stage_ms(self, n_steps: int) -> dict[str, float]:
        """Wall time of each stage of the observer's steps, in ms per measured step (all ticks, all predictors).

        Every stage is a span inside the steps, and the spans do not overlap: ``future_ring_and_resolve`` is the
        observe span less the scoring and conflict spans nested in it, ``hand_over_and_other`` the steps less
        every other stage of this process (handing ticks to a worker, bookkeeping). So none is negative and
        those of this process sum to ``observer_wall_s``; the work after the last step is ``after_last_step_s``
        (it was counted here, so scoring exceeded the observe span it was subtracted from; so is the last block
        of ``--tick-group`` ticks, not full when the steps ended). ``forward_*`` are wherever they ran: a worker's
        beside the steps, not in them."""
        n = max(n_steps, 1)
        inside = {"wait_for_prediction": self.timing["wait"],
                  "future_ring_and_resolve": sum(self.timing["observe"]) - self.timing["score"]
                  - self.timing["conflicts"],
                  "scoring": self.timing["score"], "conflict_ssm": self.timing["conflicts"],
                  "history_buffer": self.timing["buffer"], "scene_graphs": self.online.timing["scenes"]}
        here = sum(inside.values()) + sum(v for k, v in self._forward_in_steps.items() if k != "scenes")
        inside["hand_over_and_other"] = sum(self.timing["step"]) - here
        out = {k: 1e3 * v / n for k, v in inside.items()}
        after = {k: v - self._forward_in_steps[k] for k, v in self.online.timing.items()}   # in after_last_step_s
        out.update({f"forward_{k}": 1e3 * (v - after[k]) / n for k, v in self.pipeline.forward_timing().items()
                    if k != "scenes"})
        return out

    def _plots(self, metrics: dict, traj: pd.DataFrame) -> list[str]:
        from sim_bridge import loop_plots
        out = self.meta.out_dir
        run = f"{self.meta.scenario} seed {self.meta.seed}" + (" (partial)" if self.meta.partial else "")
        written = []
        try:
            if self.scorer.ticks_scored:
                written.append(loop_plots.prediction_by_horizon(metrics["prediction"],
                                                                out / "prediction_by_horizon.png", run))
            if "conflict_prediction" in metrics:
                written.append(loop_plots.conflict_pr_by_horizon(metrics["conflict_prediction"],
                                                                 out / "conflict_pr_by_horizon.png", run))
                written.append(loop_plots.conflict_leads(self.conflicts.lead_table, self.conflicts.names,
                                                         out / "conflict_leads.png", run))
            ts = loop_plots.time_space(traj, self.plot_samples, out / "time_space", run=run,
                                       lane_map=self.meta.lane_map)
            if ts is not None:
                written.append(ts)
        except Exception as exc:   # a plot must never cost the metrics
            log.warning("closed-loop plots failed: %s", exc)
        return [Path(p).name for p in written]

    # ---------------------------------------------------------------------------------- summary.md
    def summary_lines(self, metrics: dict) -> list[str]:
        return summary_lines(metrics)


def _ms(v: float | None) -> float | None:
    return None if v is None else 1e3 * v


def summary_lines(metrics: dict) -> list[str]:
    """Markdown tables of the closed-loop sections (appended to summary.md)."""
    lines: list[str] = []
    pred = metrics.get("prediction")
    cl = metrics.get("closed_loop", {})
    if pred:
        lines += ["", "## Prediction vs simulated futures", "",
                  f"Ticks every {cl.get('predict_every_steps')} step(s): {cl.get('ticks')} predicted, "
                  f"{cl.get('ticks_failed')} skipped (failed prediction), "
                  f"{_f(cl.get('mean_nodes_per_tick'), '{:.1f}')} vehicles per tick. Same (tick, vehicle) samples "
                  "for every predictor; a sample counts for H only when its simulated future covers all of H."
                  + (f" Forward passes of {cl.get('ticks_in_worker')} ticks in a worker {cl['pipeline']} "
                     "(`--pipeline`), the others in the main process." if cl.get("pipeline") else "")
                  + (f" The prediction worker failed ({cl['worker_failed']}); the run went on predicting inline."
                     if cl.get("worker_failed") else "")
                  + "".join(f" Note: {n}." for n in cl.get("notes") or ()), "",
                  "| predictor | ADE 1s (m) | FDE 1s (m) | ADE 3s (m) | FDE 3s (m) | ADE 5s (m) | FDE 5s (m) | "
                  "RMSE 1/2/3/4/5 s (m) | NLL 5s | "
                  "in 50 / 95 % ellipse 5s | jitter 1s / 5s (m) | n 1s / 3s / 5s |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, s in pred.items():
            rm = "/".join(_f(s["rmse_by_second"].get(f"{k}s")) for k in range(1, 6))
            lines.append(f"| {name} | {_f(s['1s']['ade'])} | {_f(s['1s']['fde'])} | {_f(s['3s']['ade'])} | "
                         f"{_f(s['3s']['fde'])} | {_f(s['5s']['ade'])} | {_f(s['5s']['fde'])} | {rm} | "
                         f"{_f(s['5s'].get('nll'))} | {_f(s['5s'].get('coverage50'), '{:.0%}')} / "
                         f"{_f(s['5s'].get('coverage95'), '{:.0%}')} | "
                         f"{_f(s['1s'].get('jitter_m'), '{:.3f}')} / "
                         f"{_f(s['5s'].get('jitter_m'), '{:.3f}')} | {s['1s']['n']} / {s['3s']['n']} / {s['5s']['n']} |")
        any_p = next(iter(pred.values()))
        lines += ["", "jitter: mean ‖pₖ₊₁ − 2pₖ + pₖ₋₁‖ per 0.1 s step of the predicted means (the step-to-step "
                  "noise that speeds taken from positions inherit); the simulated futures of the same samples: "
                  f"{_f(any_p['1s'].get('truth_jitter_m'), '{:.3f}')} / {_f(any_p['5s'].get('truth_jitter_m'), '{:.3f}')} m."]
        lines += ["", "Masked (not scored) samples per horizon — departed (arrived / left the study area), "
                  "teleported, still open at the end of the run:", "",
                  "| horizon | departed | teleported | open at end |", "|---|---|---|---|"]
        for h in ("1s", "3s", "5s"):
            s = any_p[h]
            lines.append(f"| {h} | {s['masked_departed']} | {s['masked_teleported']} | {s['unresolved_at_end']} |")
        lines += paired_markdown(metrics.get("prediction_paired") or {})
    lines += agreement_lines(metrics.get("ssm_agreement"))
    cp = metrics.get("conflict_prediction")
    if cp:
        lines += ["", "## Predicted conflicts vs the SSM device", "",
                  f"Ticks scored: {cp['ticks']} ({spacing_phrase(cp)}); device conflicts: "
                  f"{cp['device_conflicts']} (in {cp['device_encounters']} encounters){_in_scope_phrase(cp)}; a "
                  f"device conflict is {cp['time_of_device_conflict']}.", ""]
        lines += conflict_table_lines(cp)
    ro = metrics.get("rollout")
    if ro:
        from sim_bridge.rollout import summary_lines as rollout_lines
        lines += rollout_lines(ro, metrics)
    return lines


def _in_scope_phrase(cp: dict) -> str:
    """How many device conflicts recall is over at each horizon: those a scored tick covers with both vehicles
    nodes of one scene (the rest — in the warm-up's shadow, the run's last seconds, or with a vehicle we cannot
    predict — no predictor can flag)."""
    from sim_bridge.conflict_prediction import scored_predictors
    names = scored_predictors(cp)
    if not names:
        return ""
    n = [cp[names[0]][h]["device_conflicts_in_scope"] for h in ("1s", "3s", "5s")]
    return f", of which in scope (covered by a scored tick, both vehicles in its scene) at 1 / 3 / 5 s: " \
           f"{n[0]} / {n[1]} / {n[2]}"


__all__ = ["ClosedLoopConfig", "ClosedLoopObserver", "summary_lines"]
