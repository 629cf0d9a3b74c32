"""Sweep parallel efficiency: the same runs with 1 worker and with N workers, in one invocation.

efficiency = T(1 worker) / (N · T(N workers)); 100 % means N workers finish N times faster. Each run is a
real ``sim_bridge.run`` subprocess; the runs of both passes are identical (same scenario, seeds, duration).
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from lagat.cli_checks import interrupted, refuse_below_one
from sim_bridge.run import predictor_spec
from sim_bridge.scenario import ScenarioError, load_scenario
from sim_bridge.sweep import RunSpec, SweepInterrupted, run_local


def timed_pass(specs: list[RunSpec], workers: int) -> float:
    """Wall time of one fresh sweep (new output folder, so nothing is skipped)."""
    with tempfile.TemporaryDirectory(prefix="sweep_bench_") as tmp:
        start = time.perf_counter()
        rows = run_local(specs, Path(tmp), workers)
        wall = time.perf_counter() - start
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        raise SystemExit(f"benchmark run failed: {failed[0].get('error')}")
    return wall


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.sweep_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="sqm_w2")
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run after warm-up")
    parser.add_argument("--predictor", default="none", help="none, cv, lagat, ... (as in a sweep spec)")
    parser.add_argument("--json", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # refused before any run: --runs 0 printed a meaningless speed-up, --workers 0 was a ProcessPool traceback,
    # a bad duration, scenario or predictor surfaced only as the first run's failure (exit 1); the duration by the
    # runs' own check (sim_bridge.run's with_overrides)
    refuse_below_one(parser, args, "runs", "workers")
    try:
        cfg = load_scenario(args.scenario).with_overrides(duration_s=args.duration)
    except ScenarioError as exc:
        parser.error(str(exc))
    if args.predictor != "none":       # the runs' own check (sim_bridge.run), against the scenario's checkpoint
        try:
            predictor_spec(args.predictor, cfg.checkpoint)
        except (ValueError, FileNotFoundError) as exc:
            parser.error(f"--predictor: {exc}")
    specs = [RunSpec(scenario=args.scenario, seed=seed, duration=args.duration, predictor=args.predictor,
                     extra_args=("--no-progress",)) for seed in range(1, args.runs + 1)]
    serial = None
    try:
        serial = timed_pass(specs, 1)
        parallel = timed_pass(specs, args.workers)
    except SweepInterrupted as exc:    # was its traceback; the sweep stopped its runs (Ctrl-C, SIGTERM, SIGHUP)
        return interrupted("nothing measured" if serial is None else
                           f"1 worker {serial:.1f} s, the {args.workers}-worker pass not measured", exc.signum)
    result = {"scenario": args.scenario, "runs": args.runs, "workers": args.workers, "predictor": args.predictor,
              "serial_wall_s": round(serial, 2), "parallel_wall_s": round(parallel, 2),
              "speedup": round(serial / parallel, 3),
              "parallel_efficiency": round(serial / (args.workers * parallel), 3)}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{args.runs} runs of {args.scenario} ({args.duration:g} s, predictor {args.predictor}): "
              f"1 worker {serial:.1f} s, {args.workers} workers {parallel:.1f} s → speed-up "
              f"{result['speedup']:.2f}×, parallel efficiency {100 * result['parallel_efficiency']:.0f} % "
              f"(target ≥ 85 %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
