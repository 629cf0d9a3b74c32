"""``python -m sim_bridge.bench``: cost of state streaming next to SUMO alone, measured in the same process.

Variants, run back to back and alternated ``--repeats`` times on the same seed (median wall time kept):
- ``sumo``: SUMO with the SSM device on every vehicle, ``simulationStep`` only (no subscriptions);
- ``stream``: the same plus subscriptions and the canonical frame every step (what ``run`` does, without
  writing files);
- ``sumo_no_ssm`` (with ``--no-ssm-variant`` off): SUMO alone without the device, for reference.
Prints real-time factors and the ratio stream / sumo (target <= 1.5). Figures, not assertions.
Both CPU time of this process (libsumo runs in-process, so this is SUMO + Python; robust when other jobs share
the cores) and wall time are reported; the ratio is taken on CPU time.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from sim_bridge.run import quiet_console
from sim_bridge.scenario import load_scenario
from sim_bridge.simulation import Simulation


def time_variant(scenario: str, duration: float, warmup: float, seed: int, stream: bool, ssm: bool,
                 out_dir: Path) -> tuple[float, float, float, int]:
    """(cpu s, wall s, simulated s, frame rows) of one run; frames built only when ``stream``."""
    cfg = load_scenario(scenario).with_overrides(duration_s=duration, warmup_s=warmup, seed=seed)
    sim = Simulation(cfg, out_dir, stream=stream, ssm=ssm)
    rows = 0
    with quiet_console():
        sim.start(seed)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            for _ in range(sim.n_warmup_steps):
                sim.advance()
            for _ in range(sim.n_steps):
                if stream:
                    rows += len(sim.step()["x"])
                else:
                    sim.advance()
        finally:
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            sim.close()
    return cpu, wall, cfg.end_s, rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_bridge.bench", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="sqm_w2")
    p.add_argument("--duration", type=float, default=None, help="measured seconds (default: scenario's)")
    p.add_argument("--warmup", type=float, default=None)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-ssm-variant", action="store_true", help="skip the reference run without the device")
    args = p.parse_args(argv)
    cfg = load_scenario(args.scenario)
    duration = args.duration or cfg.duration_s
    warmup = cfg.warmup_s if args.warmup is None else args.warmup
    variants = [("sumo", False, True), ("stream", True, True)]
    if not args.no_ssm_variant:
        variants.append(("sumo_no_ssm", False, False))
    walls: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    cpus: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    rows = 0
    with tempfile.TemporaryDirectory(prefix="lagat-bench-") as tmp:
        for r in range(args.repeats):
            for name, stream, ssm in (variants if r % 2 == 0 else variants[::-1]):
                cpu, wall, simulated, n = time_variant(args.scenario, duration, warmup, args.seed, stream, ssm,
                                                       Path(tmp) / f"{name}{r}")
                walls[name].append(wall)
                cpus[name].append(cpu)
                rows = max(rows, n)
                print(f"  repeat {r + 1}/{args.repeats} {name:12s} cpu {cpu:6.2f} s  wall {wall:6.2f} s", flush=True)
    simulated = warmup + duration
    med = {k: statistics.median(v) for k, v in cpus.items()}
    medw = {k: statistics.median(v) for k, v in walls.items()}
    print(f"\n{args.scenario}: {simulated:g} s simulated ({warmup:g} s warm-up), seed {args.seed}, "
          f"median of {args.repeats}; {rows} frame rows streamed")
    for name, _, _ in variants:
        print(f"  {name:12s} cpu {med[name]:6.2f} s (real-time factor {simulated / med[name]:7.1f})   "
              f"wall {medw[name]:6.2f} s (real-time factor {simulated / medw[name]:7.1f})")
    print(f"  streaming / SUMO alone (both with SSM device): {med['stream'] / med['sumo']:.2f}x cpu, "
          f"{medw['stream'] / medw['sumo']:.2f}x wall  (target <= 1.5x)")
    if "sumo_no_ssm" in med:
        print(f"  SSM device cost: {med['sumo'] / med['sumo_no_ssm']:.2f}x cpu of SUMO without the device")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
