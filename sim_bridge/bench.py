"""``python -m sim_bridge.bench``: cost of state streaming next to SUMO alone, measured in the same process.

Variants, run back to back and alternated ``--repeats`` times on the same seed (median wall time kept):
- ``sumo``: SUMO with the SSM device on every vehicle, ``simulationStep`` only (no subscriptions);
- ``stream``: the same plus subscriptions and the canonical frame every step (what ``run`` does, without
  writing files);
- ``subscribe``: the same subscriptions and their results fetched every step, no frame built: splits the
  streaming cost into SUMO's part (evaluating the subscriptions, building the result dicts) and the Python
  frame (the rest of ``stream``);
- ``sumo_no_ssm`` (with ``--no-ssm-variant`` off): SUMO alone without the device, for reference.
Prints real-time factors and the ratio stream / sumo (target <= 1.5). Figures, not assertions.
Both CPU time of this process (libsumo runs in-process, so this is SUMO + Python; robust when other jobs share
the cores) and wall time are reported; the ratio is taken on CPU time.

Closed-loop benchmark (issue 5; ``--no-closed-loop`` skips it): ``loop`` = the whole ``sim_bridge.run.run``
with ``ClosedLoopObserver`` — LA-GAT (``--loop-predictors``, default ``lagat``) predicting every vehicle with
a full history every ``--predict-every`` step(s) (default 1 = 0.1 s), scoring, conflict scoring on its cadence,
run folder writing — alternated with the variants above. Prints its real-time factor (target >= 20x), the
ratio to ``sumo`` (target <= 5x), per-tick latency p50/p99 (prediction of one tick: history windows, scene
graphs, every predictor's forward pass), the cost of each stage per step, and peak memory (max RSS of this
process before and after the loop runs). ``loop`` runs inline; ``--pipeline-variant`` (default ``auto``: the
worker process where two cores are free, as ``sim_bridge.run`` does) adds ``loop_pipelined`` with the prediction
worker (and the share of ticks the worker predicted, with how long it took to start; its saving over the inline
wall only where it predicted at least half the ticks of every repeat: a short run can end before the worker is
ready, and then times the inline loop plus its start-up). Its worker process is started, and its imports awaited,
before the run, as ``sim_bridge.run``'s is by the first tick (that CLI spawns it before importing torch:
``closed_loop.ticks_before_worker_ready`` 0); ``--cold-worker-variant`` adds ``loop_pipelined_cold``, whose worker
the observer spawns, its ~3.5 s start-up in the measured steps (a Python caller of ``run`` passing none).
``--compile-variant``, ``--jit-variant`` and ``--threads-variant N`` add the loop with ``torch.compile``'d /
TorchScript-traced models (prepared once before the timed runs) / with N torch threads; ``--compile`` / ``--jit``
prepare the models of every other loop variant so. ``--tick-group-variant N`` adds ``loop_groupN`` and ``loop_pipelined_groupN``: the inline and the pipelined
loop predicting blocks of N consecutive ticks in one forward pass per predictor (``--tick-group N`` of
``sim_bridge.run``; ``--tick-group`` here sets it for every other loop variant). Peak memory is this process's, and
the worker process's own peak is printed beside it. Real-time factors and ratios are over the measured steps:
the warm-up runs SUMO alone in every variant (nothing is streamed or predicted), so including it would dilute
every ratio towards 1 and flatter the real-time factors; the whole runs' walls are printed too. Without a
checkpoint an untrained LA-GAT of the same architecture is used (same compute; said in the output).
"""
from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

from lagat.cli_checks import interrupted, refuse_below_one
from lagat.omp import passive_omp_wait
from sim_bridge.run import quiet_console, was_interrupted
from sim_bridge.scenario import ScenarioConfig, ScenarioError, load_scenario
from sim_bridge.simulation import Simulation

MIN_WORKER_SHARE = 0.5     # of the ticks, in every repeat, for the pipelined wall to be compared with the inline
SPEEDUP_VARIANTS = {"loop_compiled": (True, False), "loop_jit": (False, True)}   # (compile, jit) of their models


def time_variant(scenario: str, duration: float, warmup: float, seed: int, stream: str | None, ssm: bool,
                 out_dir: Path) -> tuple[float, float, float, int]:
    """(cpu s, wall s of the measured steps, wall s with the warm-up, frame rows) of one run; ``stream``: None
    (SUMO alone), ``"results"`` (subscription results fetched, no frame) or ``"frames"`` (canonical frames, as
    ``run`` builds them). The warm-up streams nothing (subscriptions start with the first frame), so the
    variants are compared on the measured steps."""
    cfg = load_scenario(scenario).with_overrides(duration_s=duration, warmup_s=warmup, seed=seed)
    sim = Simulation(cfg, out_dir, stream=stream is not None, ssm=ssm)
    rows = 0
    with quiet_console():
        sim.start(seed)
        t_all = time.perf_counter()
        try:
            for _ in range(sim.n_warmup_steps):
                sim.advance()
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(sim.n_steps):
                if stream == "frames":
                    rows += len(sim.step()["x"])
                else:
                    sim.advance()
                    if stream == "results":
                        sim.stream.results()
        finally:
            end = time.perf_counter()
            wall, cpu, wall_all = end - t0, time.process_time() - c0, end - t_all
            sim.close()
    return cpu, wall, wall_all, rows


def loop_predictors(names: list[str], checkpoint: Path | None, tmp: Path) -> tuple[list, str]:
    """Predictors of the closed-loop variant and where the LA-GAT weights came from. Without ``checkpoint`` and
    no reference checkpoint: an untrained LA-GAT; a given ``checkpoint`` that is not a file is refused (it fell
    back to the untrained model too, so a typo gave figures of the wrong model)."""
    from lagat.checkpoint import save_checkpoint
    from lagat.model import LAGAT, ModelConfig
    from lagat.predictors import REFERENCE_CHECKPOINT
    from sim_bridge.online import load_predictors, resolve_predictors
    ckpt = Path(checkpoint) if checkpoint else REFERENCE_CHECKPOINT
    source = str(ckpt)
    if checkpoint is not None and not ckpt.is_file():   # only the default may fall back to an untrained model
        raise FileNotFoundError(f"{ckpt}: checkpoint file not found")
    if not ckpt.is_file():
        import torch
        torch.manual_seed(0)
        ckpt = tmp / "lagat_finetuned.pt"
        for kind in ("lagat", "nolane", "lstm"):
            save_checkpoint(tmp / f"{kind}_finetuned.pt", LAGAT(ModelConfig(kind=kind)), r_max=30.0)
        source = "untrained LA-GAT (no checkpoint found; same architecture and compute)"
    return load_predictors(resolve_predictors(names, ckpt)), source


def time_closed_loop(scenario: str, duration: float, warmup: float, seed: int, predictors: list,
                     predict_every: int, conflict_every: int, out_dir: Path,
                     pipeline: str | None = None, threads: int | None = None,
                     compile: bool = False, jit: bool = False, tick_group: int = 4,
                     cold_worker: bool = False) -> tuple[float, float, dict]:
    """(cpu s, wall s of the measured steps, wall s of the whole ``run``, metrics) of one closed-loop run (run
    folder written into ``out_dir``); the measured span is ``closed_loop.measured_*_s``: the steps after the
    warm-up with their predictions and scoring, not the warm-up (no prediction) or the end-of-run analysis.
    The cpu is this process's (a worker process's is not in it). A worker process is started and its imports
    awaited before the run, as ``sim_bridge.run``'s (spawned before its own imports) is by the first tick;
    ``cold_worker``: spawned by the observer instead, as for a caller of ``run`` who passes none."""
    from sim_bridge.closed_loop import ClosedLoopConfig, ClosedLoopObserver
    from sim_bridge.run import run
    from sim_bridge.worker_process import spawn
    cfg = load_scenario(scenario).with_overrides(duration_s=duration, warmup_s=warmup, seed=seed)
    early = None
    if pipeline == "process" and not cold_worker:
        early = spawn(preload=True)
        early.wait_booted()
    obs = ClosedLoopObserver(predictors, ClosedLoopConfig(predict_every=predict_every, conflict_every=conflict_every,
                                                          plots=False, pipeline=pipeline,
                                                          threads=threads, compile=compile, jit=jit,
                                                          tick_group=tick_group), worker_process=early)
    t0 = time.perf_counter()
    metrics = run(cfg, out_dir, [obs], progress=False)
    if was_interrupted(metrics):    # run() keeps a Ctrl-C as a partial run: its figures would pass for a measurement
        raise KeyboardInterrupt
    cl = metrics["closed_loop"]
    return cl["measured_cpu_s"], cl["measured_wall_s"], time.perf_counter() - t0, metrics


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> ScenarioConfig:
    """The runs' scenario with ``--duration`` / ``--warmup`` / ``--seed``, checked by ``with_overrides`` as
    ``sim_bridge.run`` checks them, or a usage error (exit 2) naming the flag: refused before SUMO starts.

    A zero / negative / NaN duration was SUMO's start error as a traceback (``--duration 0`` silently meant the
    scenario's), a negative warm-up was taken as none, a seed out of range was the first timed run's traceback,
    ``--repeats 0`` ended in a statistics traceback."""
    try:
        cfg = load_scenario(args.scenario).with_overrides(duration_s=args.duration, warmup_s=args.warmup,
                                                          seed=args.seed)
    except ScenarioError as exc:
        parser.error(str(exc))
    refuse_below_one(parser, args, "repeats", "predict_every", "conflict_every", "threads", "threads_variant",
                     "tick_group", "tick_group_variant")
    return cfg


def _max_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it."""
    p = argparse.ArgumentParser(prog="python -m sim_bridge.bench", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="sqm_w2")
    p.add_argument("--duration", type=float, default=None, help="measured seconds (default: scenario's)")
    p.add_argument("--warmup", type=float, default=None)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-ssm-variant", action="store_true", help="skip the reference run without the device")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop variant")
    p.add_argument("--checkpoint", type=Path, help="LA-GAT checkpoint (default results/reference/lagat_finetuned.pt)")
    p.add_argument("--loop-predictors", default="lagat", help="comma list for the closed-loop variant (default lagat)")
    p.add_argument("--predict-every", type=int, default=1)
    p.add_argument("--conflict-every", type=int, default=10)
    p.add_argument("--pipeline-variant", nargs="?", const="process", default="auto",
                   choices=("auto", "process", "thread", "off"),
                   help="also time the closed loop with the prediction worker process or thread (loop_pipelined); "
                        "auto (default): the process where two cores are free, as sim_bridge.run does; off: not")
    p.add_argument("--threads", type=int, default=None, help="torch threads of the closed-loop variant (default 1)")
    speed = p.add_mutually_exclusive_group()
    speed.add_argument("--compile", action="store_true",
                       help="torch.compile the models of every other closed-loop variant")
    speed.add_argument("--jit", action="store_true",
                       help="TorchScript-trace the models of every other closed-loop variant")
    p.add_argument("--compile-variant", action="store_true",
                   help="also time the closed loop with torch.compile'd models (loop_compiled; compiled once, "
                        "before the first repeat, the compile time printed apart)")
    p.add_argument("--jit-variant", action="store_true",
                   help="also time the closed loop with TorchScript-traced models (loop_jit; traced once, before "
                        "the first repeat, the trace time printed apart)")
    p.add_argument("--threads-variant", type=int, default=None, metavar="N",
                   help="also time the closed loop with N torch threads (loop_threadsN)")
    p.add_argument("--tick-group", type=int, default=4, metavar="N",      # ClosedLoopConfig's (tested)
                   help="ticks per forward pass of every other closed-loop variant (default 4, as sim_bridge.run)")
    p.add_argument("--tick-group-variant", type=int, default=None, metavar="N",
                   help="also time the inline and the pipelined loop with blocks of N ticks per forward pass "
                        "(loop_groupN, loop_pipelined_groupN)")
    p.add_argument("--cold-worker-variant", action="store_true",
                   help="also time the pipelined loop with its worker process spawned by the observer, its start-up "
                        "in the measured steps (loop_pipelined_cold; a Python caller of run() who passes no "
                        "worker_process), not started before the run as sim_bridge.run's is")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    cfg = check_args(p, args)
    duration, warmup = cfg.duration_s, cfg.warmup_s
    passive_omp_wait(max(args.threads or 1, args.threads_variant or 1))   # before torch loads (loop_predictors)
    variants = [("sumo", None, True), ("stream", "frames", True), ("subscribe", "results", True)]
    if not args.no_ssm_variant:
        variants.append(("sumo_no_ssm", None, False))
    walls: dict[str, list[float]] = {name: [] for name, _, _ in variants}      # the measured steps
    cpus: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    whole: dict[str, list[float]] = {}                                         # wall with the warm-up
    rows = 0
    loop = not args.no_closed_loop
    if loop:
        variants.append(("loop", None, True))
        walls["loop"], cpus["loop"] = [], []
        extra = (["loop_pipelined"] if args.pipeline_variant != "off" else []) + \
            (["loop_pipelined_cold"] if args.cold_worker_variant and args.pipeline_variant != "off" else []) + \
            (["loop_compiled"] if args.compile_variant else []) + (["loop_jit"] if args.jit_variant else []) + \
            ([f"loop_threads{args.threads_variant}"] if args.threads_variant else []) + \
            ([f"loop_group{args.tick_group_variant}"] + ([f"loop_pipelined_group{args.tick_group_variant}"]
                                                        if args.pipeline_variant != "off" else [])
             if args.tick_group_variant else [])
        for name in extra:
            variants.append((name, None, True))
            walls[name], cpus[name] = [], []
    loop_metrics: list[dict] = []
    shared: dict[str, list[dict]] = {}       # per variant: its closed_loop metrics in each repeat
    rss_before = None
    timed = 0          # variant runs whose line is printed, for the line of a Ctrl-C
    try:
        with tempfile.TemporaryDirectory(prefix="lagat-bench-") as tmp:
            if loop:
                names = [n for n in args.loop_predictors.split(",") if n]
                try:        # the usage error is printed after quiet_console, whose /dev/null would swallow it
                    with quiet_console():
                        preds, source = loop_predictors(names, args.checkpoint, Path(tmp))
                except (ValueError, FileNotFoundError) as exc:   # CheckpointError is a ValueError
                    p.error(f"--loop-predictors / --checkpoint: {exc}")
                with quiet_console():
                    # the variants' compiled / traced copies are separate objects, prepared here so no timed run
                    # pays for it (after the thread count is set: inductor's CPU kernels take it when generated)
                    from lagat.predictors import prepare_models
                    from sim_bridge.online import set_torch_threads
                    from sim_bridge.predict_worker import resolve_pipeline
                    set_torch_threads(args.threads)
                    own = {name: loop_predictors(names, args.checkpoint, Path(tmp))[0]
                           for name in SPEEDUP_VARIANTS if name in walls}
                    prepared = {name: prepare_models(own.get(name, preds), *speedup_of(name, args))
                                for name in walls if name.startswith("loop")}
                # what sim_bridge.run would use for these predictors ("auto": a process where two cores are free)
                pipeline = resolve_pipeline(args.pipeline_variant, preds)
                for name in [n for n in walls if n.startswith("loop_pipelined") and pipeline is None]:
                    variants.remove((name, None, True))
                    del walls[name], cpus[name]
            for r in range(args.repeats):
                for name, stream, ssm in (variants if r % 2 == 0 else variants[::-1]):
                    if name.startswith("loop"):
                        rss_before = rss_before or _max_rss_mib()
                        cpu, wall, wall_all, m = time_closed_loop(
                            args.scenario, duration, warmup, args.seed, own.get(name, preds),
                            args.predict_every, args.conflict_every, Path(tmp) / f"{name}{r}",
                            pipeline=pipeline if name.startswith("loop_pipelined") else None,
                            threads=args.threads_variant if name.startswith("loop_threads") else args.threads,
                            compile=speedup_of(name, args)[0], jit=speedup_of(name, args)[1],
                            tick_group=args.tick_group_variant if "_group" in name else args.tick_group,
                            cold_worker=name == "loop_pipelined_cold")
                        if name == "loop":
                            loop_metrics.append(m)
                        shared.setdefault(name, []).append(m["closed_loop"])
                    else:
                        cpu, wall, wall_all, n = time_variant(args.scenario, duration, warmup, args.seed, stream, ssm,
                                                              Path(tmp) / f"{name}{r}")
                        rows = max(rows, n)
                    walls[name].append(wall)
                    cpus[name].append(cpu)
                    whole.setdefault(name, []).append(wall_all)
                    print(f"  repeat {r + 1}/{args.repeats} {name:12s} cpu {cpu:6.2f} s  wall {wall:6.2f} s "
                          f"(with warm-up{' and end of run' if name.startswith('loop') else ''} {wall_all:6.2f} s)",
                          flush=True)
                    timed += 1
    except KeyboardInterrupt:   # was a traceback; in a loop variant, a partial run reported as measured (exit 0)
        return interrupted(f"the {timed} timed run(s) above are complete; no medians or ratios computed" if timed
                           else "nothing measured")
    simulated = duration
    med = {k: statistics.median(v) for k, v in cpus.items()}
    medw = {k: statistics.median(v) for k, v in walls.items()}
    print(f"\n{args.scenario}: {duration:g} s measured after a {warmup:g} s warm-up, seed {args.seed}, median of "
          f"{args.repeats}; {rows} frame rows streamed. Real-time factors and ratios are over the measured steps "
          f"(the warm-up streams and predicts nothing); the whole run's wall, warm-up included, in brackets")
    for name, _, _ in variants:
        cpu = ("n/a (the worker's cpu is not this process's)" if name.startswith("loop_pipelined") else
               f"{med[name]:6.2f} s (real-time factor {simulated / med[name]:7.1f})")
        print(f"  {name:12s} cpu {cpu}   wall {medw[name]:6.2f} s (real-time factor {simulated / medw[name]:7.1f})"
              f"   [whole run {statistics.median(whole[name]):6.2f} s]")
    print(f"  streaming / SUMO alone (both with SSM device): {med['stream'] / med['sumo']:.2f}x cpu, "
          f"{medw['stream'] / medw['sumo']:.2f}x wall  (target <= 1.5x)")
    print(f"    of which the subscriptions (SUMO evaluating them, libsumo handing the results to Python as dicts): "
          f"{med['subscribe'] / med['sumo']:.2f}x cpu; the Python frame: {(med['stream'] - med['subscribe']) / med['sumo']:.2f}x")
    if "sumo_no_ssm" in med:
        print(f"  SSM device cost: {med['sumo'] / med['sumo_no_ssm']:.2f}x cpu of SUMO without the device")
    if loop:
        print_closed_loop(loop_metrics, med, medw, simulated, source, rss_before, _max_rss_mib(),
                          pipeline, shared, whole)
        for what, seconds in prepared_times(prepared, args).items():
            print(f"  {what} time (once per process, before the timed runs): "
                  + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()))
    return 0


def speedup_of(variant: str, args: argparse.Namespace) -> tuple[bool, bool]:
    """``(compile, jit)`` of a closed-loop variant: ``loop_compiled`` / ``loop_jit`` their own, every other one
    ``--compile`` / ``--jit``."""
    return SPEEDUP_VARIANTS.get(variant, (args.compile, args.jit))


def prepared_times(prepared: dict[str, dict[str, float]], args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """The seconds of compiling / tracing, by what was done (``torch.compile`` / ``TorchScript trace``)."""
    out: dict[str, dict[str, float]] = {}
    for variant, seconds in prepared.items():
        compile, jit = speedup_of(variant, args)
        if seconds:
            out.setdefault("torch.compile" if compile else "TorchScript trace", {}).update(seconds)
    return out


def worker_share(cl: dict) -> float:
    """The share of a pipelined run's ticks (``closed_loop`` metrics) whose forward passes the worker ran."""
    return cl["ticks_in_worker"] / max(cl["ticks"] + cl["ticks_failed"], 1)


def pipelining_saving(medw: dict, worker_runs: list[dict]) -> str:
    """``pipelining saves X % wall``, or why there is no such figure: in a repeat whose worker predicted under
    ``MIN_WORKER_SHARE`` of the ticks (none when a short run ended before it was ready), the main process did
    most of the predicting, so the walls compare the inline loop with itself plus the worker's start-up (``--duration
    20`` printed negative savings)."""
    shares = [worker_share(cl) for cl in worker_runs]
    few = [x for x in shares if x < MIN_WORKER_SHARE]
    if few:
        took = "no tick" if max(few) == 0 else f"under {100 * MIN_WORKER_SHARE:.0f} % of the ticks"
        return (f"pipelining not compared: the worker took {took} in {len(few)} of {len(shares)} repeat(s) (a "
                f"longer --duration gives it time to start)")
    return f"pipelining saves {100 * (1 - medw['loop_pipelined'] / medw['loop']):.0f} % wall"


def median_run(runs: list[dict]) -> dict:
    """The ``closed_loop`` metrics of the median-wall repeat."""
    walls = [cl["measured_wall_s"] for cl in runs]
    return runs[sorted(range(len(walls)), key=walls.__getitem__)[len(walls) // 2]]


def print_worker_shares(worker_runs: list[dict]) -> None:
    for cl_w in worker_runs:
        share = worker_share(cl_w)
        start, rss = cl_w["worker_start_s"], cl_w.get("worker_peak_rss_mib")
        print(f"    the worker predicted {100 * share:.0f} % of the ticks, the main process the rest (worker "
              f"ready {start:.1f} s after its spawn, {cl_w.get('ticks_before_worker_ready')} ticks predicted here "
              f"before; its peak RSS {rss if rss is None else round(rss)} MiB)"
              if start is not None else "    the worker never started")


def print_closed_loop(metrics: list[dict], med: dict, medw: dict, simulated: float, source: str,
                      rss_before: float | None, rss_after: float, pipeline: str | None = None,
                      shared: dict[str, list[dict]] | None = None, whole: dict | None = None) -> None:
    """The closed-loop figures (medians over repeats, over the measured steps; latencies and stage costs of
    the inline loop's median-wall repeat)."""
    cl = median_run([m["closed_loop"] for m in metrics])
    print(f"\nclosed loop: predictors {','.join(cl['predictors'])} ({source}), every {cl['predict_every_steps']} "
          f"step(s) in blocks of {cl['tick_group']} per forward pass, conflicts every {cl['conflict_every_steps']}, "
          f"{cl['torch_threads']} torch thread(s); "
          f"{cl['ticks']} ticks" + (f", {cl['mean_nodes_per_tick']:.1f} vehicles per tick" if cl["ticks"] else ""))
    if not cl["ticks"]:      # no latency, no stage cost: the figures below would compare SUMO with itself
        print("  no prediction tick in the measured steps, so no closed-loop figure: "
              + "; ".join(cl.get("notes") or ["the run is shorter than a vehicle's 3 s history"]))
        return
    print(f"  loop         cpu {med['loop']:6.2f} s (real-time factor {simulated / med['loop']:7.1f})   "
          f"wall {medw['loop']:6.2f} s (real-time factor {simulated / medw['loop']:7.1f})  (target >= 20x)")
    print(f"  closed loop / SUMO alone (both with SSM device): {med['loop'] / med['sumo']:.2f}x cpu, "
          f"{medw['loop'] / medw['sumo']:.2f}x wall  (target <= 5x)")
    def wall(name: str) -> str:
        return (f"wall {medw[name]:6.2f} s (real-time factor {simulated / medw[name]:7.1f}), "
                f"{medw[name] / medw['sumo']:.2f}x SUMO alone")
    for name in [k for k in med if k.startswith("loop_threads")]:
        print(f"  with {name[len('loop_threads'):]} torch threads (--threads): {wall(name)}; "
              f"{medw[name] / medw['loop']:.2f}x the 1-thread loop's wall")
    for name, what in (("loop_compiled", "torch.compile'd models (--compile)"),
                       ("loop_jit", "TorchScript-traced models (--jit)")):
        if name in med:
            print(f"  with {what}: {wall(name)}; {medw[name] / medw['loop']:.2f}x the loop variant's wall")
    shared = shared or {}
    if "loop_pipelined" in med:
        print(f"  with the prediction worker {pipeline} (--pipeline {pipeline}): {wall('loop_pipelined')}; "
              f"{pipelining_saving(medw, shared.get('loop_pipelined', []))}")
        print_worker_shares(shared.get("loop_pipelined", []))
    if "loop_pipelined_cold" in med:
        print(f"  with the worker spawned by the observer, its start-up in the measured steps: "
              f"{wall('loop_pipelined_cold')}; loop_pipelined "
              f"{medw['loop_pipelined'] / medw['loop_pipelined_cold']:.2f}x its wall")
        print_worker_shares(shared.get("loop_pipelined_cold", []))
    for name in [k for k in med if k.startswith("loop_group")]:
        n = name[len("loop_group"):]
        piped = f"loop_pipelined_group{n}"
        lat_n = median_run(shared.get(name, []))["tick_latency_ms"]
        print(f"  with blocks of {n} ticks per forward pass (--tick-group {n}), inline: {wall(name)}; "
              f"{medw[name] / medw['loop']:.2f}x the loop variant's wall; per-tick latency p50 {lat_n['p50']:.2f} ms, "
              f"p99 {lat_n['p99']:.2f} ms")
        if piped in med:
            print(f"    and with the prediction worker {pipeline}: {wall(piped)}"
                  + (f"; {medw[piped] / medw['loop_pipelined']:.2f}x loop_pipelined's wall" if "loop_pipelined" in med
                     else ""))
            print_worker_shares(shared.get(piped, []))
    if whole:
        print("  whole runs, warm-up (no prediction) and end-of-run analysis included: " + ", ".join(
            f"{k} {statistics.median(v):.2f} s" for k, v in whole.items() if k.startswith("loop")))
    lat = cl["tick_latency_ms"]
    share = f" (a tick's share of its block's pass, blocks of {cl['tick_group']})" if cl["tick_group"] > 1 else ""
    print(f"  inline loop, per-tick prediction latency{share}: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, max "
          f"{lat['max']:.2f} ms; "
          f"observer per step p50 {cl['observer_step_ms']['p50']:.2f} ms, p99 {cl['observer_step_ms']['p99']:.2f} ms")
    print("  stage cost (ms per measured step): " + ", ".join(f"{k} {v:.3f}" for k, v in cl["stage_ms_per_step"].items()))
    print(f"  peak memory (max RSS of this process): {rss_after:.0f} MiB (before the first closed-loop run "
          f"{rss_before:.0f} MiB); a worker process adds its own (above)")


if __name__ == "__main__":
    raise SystemExit(main())
