"""The paper's protocol on our simulated recordings, in one command: ``python -m lagat.reproduce``.

Settings (paper Table 2, with baselines and ablations on the same samples):
1. pre-train on the us101 + i80 recordings (NGSIM layout, 70/15/15 by vehicle) → their test split;
2. zero-shot on the sqm_w2 recording (UTE layout, every vehicle a target);
3. fine-tune on the sqm_w1 recording (70/30, encoder frozen, init = the pre-trained model) → sqm_w2.
LA-GAT, LA-GAT without lane bias and LSTM-only are trained the same way; constant velocity and constant
acceleration are scored beside them. sqm_w2 is never used for training or model selection.

Missing recordings are generated with ``python -m sim_bridge.record`` into ``--data-dir``. Outputs in
``--out`` (default ``results/reference/``): ``results.json`` / ``results.md`` (tables, sample counts,
training times), figures, and ``lagat_finetuned.pt`` (the checkpoint ``sim_bridge.run`` uses by default).
Training runs live in ``--work-dir``: a finished run is reused and an interrupted one resumed only when its
training config (threads aside) and its data (dataset cache key) match, a fine-tune's ``--init`` by its bytes
(so a work dir copied elsewhere is reused); otherwise it is trained again, and so is the fine-tune of a
pre-training that was redone. ``--quick`` is a
small, fast version of the whole pipeline (short recordings, 1 epoch) for smoke tests. ``--models nolane lstm
--out DIR`` trains the ablations alone (e.g. at the budget of an LA-GAT variant trained before), into DIR only.
"""
from __future__ import annotations

import argparse
import functools
import math
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from lagat.cache import add_cache_dir_argument
from lagat.omp import parse_before_torch
from lagat.schema import MODEL_KINDS, PRETTY


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m lagat.reproduce", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short recordings, 1 epoch: a smoke test of the pipeline")
    ap.add_argument("--data-dir", default=None, help="recordings (default results/reproduce[-quick]/data)")
    ap.add_argument("--work-dir", default=None, help="training runs (default results/reproduce[-quick]/runs)")
    ap.add_argument("--out", default=None, help="table + checkpoint (default results/reference, quick: "
                                                "results/reproduce-quick/reference)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride", type=int, default=None, help="frames between scenes of the sqm recordings")
    ap.add_argument("--pretrain-stride", type=int, default=None, help="same for us101 + i80")
    ap.add_argument("--pretrain-epochs", type=int, default=None)
    ap.add_argument("--finetune-epochs", type=int, default=None)
    ap.add_argument("--pretrain-duration", type=float, default=None,
                    help="simulated seconds of each us101 / i80 recording (default 1800; quick: 60)")
    ap.add_argument("--models", nargs="+", choices=MODEL_KINDS, default=list(MODEL_KINDS),
                    help="trainable predictors to run (default all three)")
    ap.add_argument("--cv-residual", action="store_true", help="train the optional CV-residual variant")
    ap.add_argument("--lambda-ttc", type=float, default=0.0)
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads per training process (default: the cores divided among the jobs)")
    ap.add_argument("--jobs", type=int, default=min(len(MODEL_KINDS), os.cpu_count() or 1),
                    help="training processes: each trains one model kind's pre-train + fine-tune chain "
                         "(default: one per core, at most 3)")
    add_cache_dir_argument(ap)
    return ap


if __name__ == "__main__":      # python -m lagat.reproduce: --help, usage errors and OMP_WAIT_POLICY before torch
    parse_before_torch(build_parser(), sys.argv[1:])    # loads (its training processes inherit the policy)

from lagat.baselines import ConstantAcceleration, ConstantVelocity  # noqa: E402
from lagat.checkpoint import load_checkpoint, read_checkpoint  # noqa: E402
from lagat.cli_checks import (Stopped, interrupted, named_signal, refuse_below_one, signal_of,  # noqa: E402
                              stop_signals_interrupt, write_failed)
from lagat.evaluate import (eval_scene_indices, evaluate_predictors, markdown_table, scene_groups,  # noqa: E402
                            write_outputs)
from lagat.model import count_trainable  # noqa: E402
from lagat.predictors import ModelPredictor  # noqa: E402
from lagat.provenance import start_record  # noqa: E402
from lagat.atomic import OutputFolderError, WriteError, atomic_write, read_json, writable_folders  # noqa: E402
from lagat.train import TrainConfig, config_changes, init_digest, set_threads, train  # noqa: E402

PRETRAIN_SCENARIOS = ("us101", "i80")


@dataclass(frozen=True)
class Recording:
    scenario: str
    format: str          # ngsim | ute
    duration_s: float
    seed: int

    @property
    def folder(self) -> str:
        return f"{self.scenario}-s{self.seed}-d{self.duration_s:g}"


@dataclass(frozen=True)
class Plan:
    recordings: tuple[Recording, ...]
    stride: int = 5             # sqm_w1 / sqm_w2 scenes (small sites): one scene per 0.5 s
    pretrain_stride: int = 10   # us101 + i80 scenes (~80 vehicles each): one per second; the run stays < 60 min
    pretrain_epochs: int = 10
    finetune_epochs: int = 8
    batch_size: int = 32


# Durations are simulated seconds after the scenario's warm-up. The sqm recordings have the UTE datasets'
# lengths; the pre-training pair is as long as the ~60 min budget on 2 cores allows (two training processes,
# measured: see results/reference/results.md): at the paper's 10 epochs the loss still falls, so more data
# (= more optimiser steps) is what improves the models, and the test split holds tens of thousands of samples.
FULL = Plan(recordings=(Recording("us101", "ngsim", 1800, 1), Recording("i80", "ngsim", 1800, 2),
                        Recording("sqm_w1", "ute", 333, 3), Recording("sqm_w2", "ute", 400, 4)))
QUICK = Plan(recordings=tuple(replace(r, duration_s=60) for r in FULL.recordings), stride=20, pretrain_stride=20,
             pretrain_epochs=1, finetune_epochs=1, batch_size=16)


def recording_files(data_dir: Path, rec: Recording) -> list[Path]:
    """Recording files (.txt / .csv) in ``data_dir/<scenario>/`` or ``data_dir/<scenario>-s<seed>-d<duration>/``
    (what this command records); the readers detect the layout."""
    folder = data_dir / rec.scenario
    if not folder.is_dir():
        folder = data_dir / rec.folder
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in (".txt", ".csv"))


def ensure_recording(data_dir: Path, rec: Recording) -> list[Path]:
    """The user's recording files of the scenario (``data_dir/<scenario>/``, used as they are), or this
    command's own recording, made by sim_bridge.record (subprocess) unless it is current: recorded by a complete
    run of the scenario's present settings (an edited scenario file is recorded again)."""
    if (data_dir / rec.scenario).is_dir():
        return recording_files(data_dir, rec)
    out = data_dir / rec.folder
    cmd = [sys.executable, "-m", "sim_bridge.record", "--scenario", rec.scenario, "--format", rec.format,
           "--out", str(out), "--seed", str(rec.seed), "--duration", str(rec.duration_s), "--skip-if-current",
           "--no-progress"]
    print("recording (unless current):", " ".join(cmd), file=sys.stderr, flush=True)
    code = subprocess.run(cmd).returncode
    if code:        # its own error line is above (a full --data-dir: the room it refused); it was a traceback
        raise SystemExit(f"error: sim_bridge.record failed (exit {code}) to record {rec.scenario} into {out}")
    files = recording_files(data_dir, rec)
    if not files:
        raise SystemExit(f"error: sim_bridge.record wrote no {rec.format} files into {out}")
    return files


def _why_not_reused(out: Path, cfg: TrainConfig, provenance: dict) -> str | None:
    """None if the stored run may be reused or resumed: trained with this config (threads and progress aside) on
    this data (the dataset cache key covers source files, settings and data-layer code), from the same --init
    checkpoint (by its sha256 alone: the path stays when the pre-training is redone, and a work dir copied
    elsewhere names another path for the same bytes); else why not, a damaged status.json or last.pt by name (it
    read as "other settings")."""
    try:
        status = read_json(out / "status.json")
        stored = read_checkpoint(out / "last.pt")
    except (OSError, ValueError) as exc:           # CheckpointError is a ValueError
        return str(exc)
    if config_changes(status.get("config", {}), cfg):
        return "other settings"
    if stored.get("provenance", {}).get("cache_key") != provenance.get("cache_key"):
        return "other data"
    return None if status.get("init_sha256") == init_digest(cfg) else "another --init checkpoint"


def _train_or_reuse(cfg: TrainConfig, train_sc, val_sc, r_max, out: Path, provenance,
                    may_reuse: bool = True) -> dict:
    """Reuse a finished run, resume an interrupted one, or train; a stored run of other settings or data
    (or a fine-tune whose pre-training was redone: ``may_reuse=False``) is trained again from scratch."""
    why = _why_not_reused(out, cfg, provenance) if may_reuse else "its pre-training was redone"
    same = why is None
    if (out / "last.pt").is_file() and not same:
        print(f"{out}: stored run not reused ({why}); training it again", file=sys.stderr)
    status = read_json(out / "status.json") if same else {}
    if same and not status.get("partial", True) and (out / "best.pt").is_file():
        print(f"reusing finished run {out}", file=sys.stderr)
        ck = read_checkpoint(out / "last.pt")          # last.pt holds the full per-epoch log
        return {"best": out / "best.pt", "history": ck["training"]["history"],
                "wall_s": status.get("wall_s"), "reused": True}
    res = train(cfg, train_sc, val_sc, r_max, out, provenance, resume=same)
    if res.partial:                 # its status is marked interrupted; passed on with its signal
        raise Stopped(res.stopped_by)
    return {"best": res.best_path, "history": res.history, "wall_s": res.wall_s, "reused": False}


@dataclass(frozen=True)
class DataSpec:
    """How a training process gets a dataset: it loads it itself (from the dataset cache the parent process
    filled, seconds) rather than receiving thousands of scene tensors through a pipe."""
    paths: tuple[str, ...]
    stride: int
    split: str
    split_seed: int
    r_max: float | None
    cache_dir: str | os.PathLike | None

    @functools.lru_cache(maxsize=None)
    def load(self):
        """Each dataset once per process (a process that trains two chains loads it once)."""
        from lagat.samples import load_dataset

        return load_dataset(list(self.paths), stride=self.stride, split=self.split, split_seed=self.split_seed,
                            r_max=self.r_max, cache_dir=self.cache_dir, progress=False)


def train_chain(kind: str, pre: DataSpec, fine: DataSpec, plan: Plan, common: dict, work_dir: Path,
                tag: str, progress: bool = True) -> dict[str, dict]:
    """One predictor kind's pre-training, then its fine-tuning from the best pre-trained checkpoint. Chains of
    different kinds are independent, so ``--jobs`` runs them in parallel processes; a chain's numbers do not
    depend on where it runs (same seed, same thread count)."""
    pre_ds, fine_ds = pre.load(), fine.load()
    common = {**common, "progress": progress}
    cfg = TrainConfig(stage="pretrain", model=kind, epochs=plan.pretrain_epochs, lr=1e-3, **common)
    first = _train_or_reuse(cfg, pre_ds.scenes("train"), pre_ds.scenes("val"), pre_ds.r_max,
                            work_dir / f"pretrain-{kind}{tag}", pre_ds.provenance)
    cfg = TrainConfig(stage="finetune", model=kind, epochs=plan.finetune_epochs, lr=3e-4, init=str(first["best"]),
                      **common)
    second = _train_or_reuse(cfg, fine_ds.scenes("train"), fine_ds.scenes("val"), pre_ds.r_max,
                             work_dir / f"finetune-{kind}{tag}", fine_ds.provenance, may_reuse=first["reused"])
    return {f"pretrain/{kind}": first, f"finetune/{kind}": second}


_WORKER_INTERRUPTED = False     # in a training process, after its first interrupt: it starts no further chain


def _chain_in_worker(*args) -> dict[str, dict] | None:
    """``train_chain`` in a worker process, without progress bars (parallel bars garble a terminal; every
    epoch still prints a line); None when it was interrupted (its runs are saved for resuming), then at once for
    every chain still queued, so that the parent's wait for them ends."""
    global _WORKER_INTERRUPTED
    if _WORKER_INTERRUPTED:
        return None
    try:
        return train_chain(*args, progress=False)
    except KeyboardInterrupt:
        _WORKER_INTERRUPTED = True
        return None


def _own_process_group() -> None:
    """A training process's first step: a process group of its own, so that a terminal's Ctrl-C reaches it once,
    passed on by ``train_chains``. Reaching the whole group at once, it stopped the parent, whose ``terminate()``
    then killed the training processes before they marked their runs interrupted."""
    os.setpgid(0, 0)


def train_chains(kinds: tuple[str, ...], jobs: int, *args) -> dict[str, dict]:
    """Every kind's chain: in this process (``jobs`` 1) or in ``jobs`` spawned processes, longest chain first
    (``kinds`` order). Any failure or Ctrl-C stops all workers; finished epochs stay saved for resuming."""
    if jobs <= 1 or len(kinds) == 1:
        return {k: v for kind in kinds for k, v in train_chain(kind, *args).items()}
    pool = multiprocessing.get_context("spawn").Pool(min(jobs, len(kinds)), initializer=_own_process_group)
    pending: list = []
    try:
        pending = [pool.apply_async(_chain_in_worker, (kind, *args)) for kind in kinds]
        runs: dict[str, dict] = {}
        for res in pending:
            got = res.get()
            if got is None:
                raise KeyboardInterrupt
            runs.update(got)
        return runs
    except KeyboardInterrupt:    # Ctrl-C or a SIGTERM (Stopped): the workers, in groups of their own, get SIGINT
        for worker in multiprocessing.active_children():     # from here and stop as at Ctrl-C (saved, marked
            os.kill(worker.pid, signal.SIGINT)               # interrupted); terminate()'s SIGTERM kills mid-epoch
        for res in pending:
            res.wait(timeout=60)
        raise
    finally:
        # every chain answered: the workers exit on their own, running their clean-up (killed by terminate(), they
        # left tqdm's lock, a semaphore the resource tracker then warned of as leaked); else they are killed
        if all(res.ready() for res in pending):
            pool.close()
        else:
            pool.terminate()
        pool.join()


def run(plan: Plan, data_dir: Path, work_dir: Path, out_dir: Path, seed: int, cv_residual: bool,
        lambda_ttc: float, threads: int | None, cache_dir: str | os.PathLike, argv: list[str] | None = None,
        kinds: tuple[str, ...] = MODEL_KINDS, jobs: int = 1) -> dict:
    t_start = time.perf_counter()
    start = start_record()
    jobs = max(1, min(jobs, len(kinds)))
    given = threads
    threads = set_threads(threads)        # this process: data, chains run in-process, evaluation
    # each training process: --threads, else one job takes this process's threads and N jobs share the cores
    job_threads = given or (threads if jobs == 1 else max(1, (os.cpu_count() or 1) // jobs))
    files = {r.scenario: ensure_recording(data_dir, r) for r in plan.recordings}
    t_data = time.perf_counter()

    def spec(scenarios: tuple[str, ...], split: str, stride: int, r_max: float | None = None) -> DataSpec:
        return DataSpec(tuple(str(p) for s in scenarios for p in files[s]), stride, split, seed, r_max, cache_dir)

    pre_spec = spec(PRETRAIN_SCENARIOS, "70/15/15", plan.pretrain_stride)
    pre = pre_spec.load()
    r_max = pre.r_max
    w1_spec = spec(("sqm_w1",), "70/30", plan.stride, r_max)
    w1 = w1_spec.load()
    w2 = spec(("sqm_w2",), "70/15/15", plan.stride, r_max).load()
    w2_idx, pre_idx = eval_scene_indices(w2, "all"), eval_scene_indices(pre, "test")
    w2_all, w2_groups = [w2.scene(int(s)) for s in w2_idx], scene_groups(w2, w2_idx)
    data_s = time.perf_counter() - t_data
    common = dict(seed=seed, batch_size=plan.batch_size, cv_residual=cv_residual, lambda_ttc=lambda_ttc,
                  threads=job_threads)
    tag = ("-cvres" if cv_residual else "") + (f"-ttc{lambda_ttc:g}" if lambda_ttc else "")
    runs = train_chains(kinds, jobs, pre_spec, w1_spec, plan, common, work_dir, tag)

    def predictors(stage: str):
        out = []
        for kind in kinds:
            model, ck = load_checkpoint(runs[f"{stage}/{kind}"]["best"])
            out.append(ModelPredictor(model, name=kind, r_max=ck["r_max"], checkpoint=ck))
        return out + [ConstantVelocity(), ConstantAcceleration()]

    t_eval = time.perf_counter()
    cases = {"1 NGSIM-layout us101+i80 (pre-train test split)":
             ("pretrain", [pre.scene(int(s), "test") for s in pre_idx], scene_groups(pre, pre_idx)),
             "2 sqm_w2 zero-shot": ("pretrain", w2_all, w2_groups),
             "3 sqm_w2 fine-tuned on sqm_w1": ("finetune", w2_all, w2_groups)}
    settings = {}
    for k, (name, (stage, scenes, groups)) in enumerate(cases.items(), 1):
        settings[name] = evaluate_predictors(predictors(stage), scenes, plan.batch_size, desc=f"setting {k}",
                                             groups=groups)
        if settings[name]["partial"]:     # Ctrl-C / SIGTERM: no table and no checkpoint copied over the reference's
            raise Stopped(named_signal(settings[name]["partial_reason"]))
    eval_s = time.perf_counter() - t_eval
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").unlink(missing_ok=True)    # the table of other checkpoints: write_outputs' last file
    # The fine-tuned checkpoints sim_bridge.run picks up by default (ablations beside the LA-GAT one).
    for kind in kinds:
        copy = functools.partial(shutil.copyfile, runs[f"finetune/{kind}"]["best"])
        atomic_write(out_dir / f"{kind}_finetuned.pt", copy)     # a full disk: a WriteError, no temp file left
    first = kinds[0]       # LA-GAT when trained; otherwise the first ablation stands in for the header's figures
    first_model = load_checkpoint(out_dir / f"{first}_finetuned.pt")[0]
    summary = {
        "argv": list(argv or []),
        "plan": {"stride": plan.stride, "pretrain_stride": plan.pretrain_stride, "pretrain_epochs": plan.pretrain_epochs,
                 "finetune_epochs": plan.finetune_epochs, "batch_size": plan.batch_size,
                 "recordings": [r.__dict__ for r in plan.recordings]},
        "seed": seed, "cv_residual": cv_residual, "lambda_ttc": lambda_ttc, "threads": job_threads,
        "jobs": jobs,
        "r_max_m": r_max, "trainable_parameters": count_trainable(first_model), "parameters_of": first,
        "datasets": {"pretrain us101+i80": pre.summary(), "sqm_w1": w1.summary(), "sqm_w2": w2.summary()},
        "training": {k: {"wall_s": v["wall_s"], "reused": v["reused"], "epochs": len(v["history"]),
                         "best_val": min(r["val_total"] for r in v["history"]),
                         "scenes_per_s": sum(r["scenes_per_s"] for r in v["history"]) / len(v["history"]),
                         "threads": trained_threads(v["history"])}
                     for k, v in runs.items()},
        "timing_s": {"data": data_s, "evaluation": eval_s, "total": time.perf_counter() - t_start},
    }
    histories = {f"pre-train ({PRETTY[first]})": runs[f"pretrain/{first}"]["history"],
                 f"fine-tune ({PRETTY[first]})": runs[f"finetune/{first}"]["history"]}
    inputs = {**{f"checkpoint.{k}": out_dir / f"{k}_finetuned.pt" for k in kinds},
              **{f"recording.{p.name}": p for paths in files.values() for p in paths}}
    write_outputs(settings, out_dir, histories, extra={"summary": summary}, inputs=inputs, start=start,
                  markdown=header(summary) + markdown_table(settings))
    return {"settings": settings, "summary": summary}


def header(s: dict) -> str:
    lines = ["# LA-GAT reproduction on simulated recordings (paper Table 2 protocol)", "",
             f"Generated by `python -m lagat.reproduce {' '.join(s.get('argv', []))}`".rstrip() +
             " — every number below was measured by that run.", "",
             f"- seed {s['seed']}, stride {s['plan']['pretrain_stride']} frames (us101+i80) / {s['plan']['stride']} "
             f"(sqm), epochs {s['plan']['pretrain_epochs']} "
             f"pre-train / {s['plan']['finetune_epochs']} fine-tune, batch {s['plan']['batch_size']} scenes, "
             f"{s.get('jobs', 1)} training process(es) × {s['threads']} thread(s){_threads_note(s)}; "
             f"cv_residual = {s['cv_residual']}, λ₂ = {s['lambda_ttc']}",
             f"- R_max = {s['r_max_m']:.1f} m; {PRETTY[s.get('parameters_of', 'lagat')]} trainable parameters: "
             f"{s['trainable_parameters']:,}",
             f"- wall time: total {s['timing_s']['total'] / 60:.1f} min (data {s['timing_s']['data']:.0f} s, "
             f"evaluation {s['timing_s']['evaluation']:.0f} s)" + _reuse_note(s["training"]), "",
             "| Training run | epochs | threads | wall (s) | "
             "scenes/s | best val loss |", "|---|---|---|---|---|---|"]
    for k, v in s["training"].items():
        w = "—" if v["wall_s"] is None else f"{v['wall_s']:.0f}"
        lines.append(f"| {k} | {v['epochs']} | {_threads_text(v.get('threads'))} | "
                     f"{w}{' (reused)' if v['reused'] else ''} | {v['scenes_per_s']:.1f} | {v['best_val']:.3f} |")
    lines += ["", "| Dataset | part | vehicles | scenes | target nodes |", "|---|---|---|---|---|"]
    for name, d in s["datasets"].items():
        for part, v in d.items():
            if isinstance(v, dict):
                lines.append(f"| {name} | {part} | {v['vehicles']} | {v['scenes']} | {v['target_nodes']} |")
    lines += ["", "(sqm_w2 is evaluated with every vehicle as a target; its split table above is unused.)", ""]
    return "\n".join(lines) + "\n"


def trained_threads(history: list[dict]) -> list[int] | None:
    """The torch thread counts a run's epochs trained with (several when it was resumed with another
    ``--threads``); None when its rows predate the per-epoch ``threads`` field."""
    counts = {r.get("threads") for r in history}
    return None if None in counts else sorted(counts)


def _threads_text(threads: list[int] | None) -> str:
    return "?" if threads is None else ", ".join(map(str, threads))


def _threads_note(s: dict) -> str:
    """A reused or resumed run trained with its own thread count, not this call's: say so where they differ."""
    per_run = [v.get("threads") for v in s["training"].values()]
    if all(t == [s["threads"]] for t in per_run):
        return ""
    counts = [str(n) for n in sorted({n for t in per_run if t for n in t})] + ["?"] * (None in per_run)
    return (f" in this call; its training runs' epochs trained with {', '.join(counts)} "
            "(per run: the threads column, ? = not recorded)")


def _reuse_note(training: dict) -> str:
    reused = sum(1 for v in training.values() if v["reused"])
    if not reused:
        return ""
    return (f"; {reused} of {len(training)} training runs re-used from the work directory (this call only checked "
            f"and evaluated them; the table gives the wall time of their original training)")


def plan_from_args(a: argparse.Namespace) -> Plan:
    """The quick or full plan with the command line's overrides."""
    plan = QUICK if a.quick else FULL
    recs = plan.recordings
    if a.pretrain_duration is not None:
        recs = tuple(replace(r, duration_s=a.pretrain_duration) if r.scenario in PRETRAIN_SCENARIOS else r
                     for r in recs)
    given = lambda value, default: default if value is None else value  # noqa: E731  (0 is an error, not "default")
    return replace(plan, recordings=recs, stride=given(a.stride, plan.stride),
                   pretrain_stride=given(a.pretrain_stride, plan.pretrain_stride),
                   pretrain_epochs=given(a.pretrain_epochs, plan.pretrain_epochs),
                   finetune_epochs=given(a.finetune_epochs, plan.finetune_epochs))


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    a = ap.parse_args(argv)
    if "lagat" not in a.models and a.out is None and not a.quick:
        ap.error("--models without lagat needs --out: results/reference must keep its LA-GAT checkpoint")
    # `not x > 0` rather than `x <= 0`: NaN compares false both ways and went on to record (and train on) it
    if a.pretrain_duration is not None and not (math.isfinite(a.pretrain_duration) and a.pretrain_duration > 0):
        ap.error(f"--pretrain-duration must be a finite number > 0 s, got {a.pretrain_duration:g}")
    if not (math.isfinite(a.lambda_ttc) and a.lambda_ttc >= 0):
        ap.error(f"--lambda-ttc must be a finite number >= 0, got {a.lambda_ttc:g}")
    refuse_below_one(ap, a, "stride", "pretrain_stride", "pretrain_epochs", "finetune_epochs", "threads", "jobs")
    plan = plan_from_args(a)
    kinds = tuple(k for k in MODEL_KINDS if k in a.models)
    base = Path("results") / ("reproduce-quick" if a.quick else "reproduce")
    try:
        out, data_dir, work_dir = writable_folders(     # all or none: a refused one leaves no other made
            (a.out or (base / "reference" if a.quick else Path("results/reference")), "--out"),
            (a.data_dir or base / "data", "--data-dir"), (a.work_dir or base / "runs", "--work-dir"))
    except OutputFolderError as exc:
        ap.exit(2, f"error: {exc}\n")
    try:
        with stop_signals_interrupt():      # a SIGTERM takes Ctrl-C's path: runs saved and marked, exit 143
            res = run(plan, data_dir, work_dir, out, a.seed,
                      a.cv_residual, a.lambda_ttc, a.threads, a.cache_dir, argv=argv,
                      kinds=kinds, jobs=a.jobs)
    except KeyboardInterrupt as exc:
        return interrupted("finished training runs are kept and reused on the next call", signal_of(exc))
    except WriteError as exc:       # a full disk: finished training runs are kept and reused on the next call
        return write_failed(exc)
    print(f"wrote {out}/results.md, results.json, {', '.join(f'{k}_finetuned.pt' for k in kinds)} "
          f"({res['summary']['timing_s']['total'] / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
