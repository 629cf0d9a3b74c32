"""Training benchmark (``python -m lagat.bench train``; also ``python -m lagat.train_bench``).

Prints training throughput (scenes/s, vehicles/s) and the step time with the λ₂ TTC penalty on vs off, as
a ratio (target: ≤ 25 % extra). Steps of the two variants are interleaved over several rounds on the same
batches and the median per-step time is reported, so machine noise affects both alike. Scenes come from
``--data`` recordings through the data layer or, when no data is given, synthetic multi-lane scenes of
``--vehicles`` vehicles.
"""
from __future__ import annotations

import json
import statistics
import sys
import time

from lagat.bench import train_parser as build_parser, without_separator
from lagat.omp import parse_before_torch
from lagat.reader_args import reader_options


if __name__ == "__main__":      # python -m lagat.train_bench: --help, usage errors and OMP_WAIT_POLICY before torch
    parse_before_torch(build_parser(), without_separator(sys.argv[1:]))    # loads

import torch  # noqa: E402
from torch_geometric.data import Batch  # noqa: E402

from lagat.cli_checks import interrupted, refuse_below_one  # noqa: E402
from lagat.losses import LossConfig, lagat_loss  # noqa: E402
from lagat.model import LAGAT, ModelConfig  # noqa: E402
from lagat.normalisation import fit_normaliser  # noqa: E402
from lagat.report import DataError  # noqa: E402
from lagat.synthetic import synthetic_scenes  # noqa: E402
from lagat.train import set_threads  # noqa: E402


def _scenes(a) -> tuple[list, str]:
    if a.data:
        from lagat.samples import load_dataset
        ds = load_dataset(a.data, format=a.format, stride=a.stride, cache_dir=a.cache_dir,
                          reader_options=reader_options(a))
        sc = ds.scenes("train")[: a.batches * a.batch_size]
        return sc, f"{len(sc)} training scenes of {', '.join(a.data)}"
    sc = synthetic_scenes(a.batches * a.batch_size, seed=a.seed, n=a.vehicles, lanes=4, accel_std=0.5,
                          drift=0.3)
    return sc, f"{len(sc)} synthetic scenes of {a.vehicles} vehicles"


def time_steps(model: LAGAT, opt, batches: list, loss_cfg: LossConfig) -> list[float]:
    """Wall time of one full training step (forward, loss, backward, clip, optimizer) per batch."""
    out = []
    params = [p for p in model.parameters() if p.requires_grad]
    for b in batches:
        t0 = time.perf_counter()
        loss = lagat_loss(model(b), b, loss_cfg)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 5.0)
        opt.step()
        out.append(time.perf_counter() - t0)
    return out


def run(a) -> dict:
    threads = set_threads(a.threads)
    torch.manual_seed(a.seed)
    scenes, what = _scenes(a)
    if not scenes:
        raise SystemExit("no scenes to benchmark")
    batches = [Batch.from_data_list(scenes[k:k + a.batch_size]) for k in range(0, len(scenes), a.batch_size)]
    model = LAGAT(ModelConfig(kind=a.model), fit_normaliser(scenes))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    off, on = LossConfig(ttc_weight=0.0), LossConfig(ttc_weight=1.0)
    time_steps(model, opt, batches[:2], off)      # warm-up (allocator, first-call overheads)
    time_steps(model, opt, batches[:2], on)
    t_off, t_on = [], []
    for _ in range(a.rounds):
        t_off += time_steps(model, opt, batches, off)
        t_on += time_steps(model, opt, batches, on)
    med_off, med_on = statistics.median(t_off), statistics.median(t_on)
    n_sc = sum(b.num_graphs for b in batches) / len(batches)
    n_veh = sum(b.num_nodes for b in batches) / len(batches)
    n_edge = sum(b.edge_index.shape[1] for b in batches) / len(batches)
    return {"data": what, "model": a.model, "threads": threads, "batch_scenes": n_sc,
            "batch_vehicles": n_veh, "batch_edges": n_edge, "steps_each": len(t_off),
            "step_s_lambda_off": med_off, "step_s_lambda_on": med_on,
            "lambda_overhead": med_on / med_off - 1.0,
            "scenes_per_s": n_sc / med_off, "vehicles_per_s": n_veh / med_off,
            "scenes_per_s_lambda_on": n_sc / med_on}


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(without_separator(list(sys.argv[1:] if argv is None else argv)))
    # refused here, not as a statistics / normaliser / range() traceback after the scenes are built
    refuse_below_one(p, a, "stride", "batch_size", "batches", "rounds", "vehicles", "threads")
    try:
        r = run(a)
    except DataError as exc:        # a missing / unreadable --data file: named by the data layer
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:       # was a traceback; a dataset cache file is written whole or not at all
        return interrupted("nothing measured (the figures are printed once every round is done)")
    if a.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"training benchmark: {r['data']}, model {r['model']}, {r['threads']} thread(s)")
    print(f"  batch: {r['batch_scenes']:.0f} scenes, {r['batch_vehicles']:.0f} vehicles, {r['batch_edges']:.0f} edges;"
          f" median of {r['steps_each']} steps each")
    print(f"  step time  λ₂ off: {r['step_s_lambda_off'] * 1e3:8.1f} ms   λ₂ on: {r['step_s_lambda_on'] * 1e3:8.1f} ms"
          f"   overhead: {100 * r['lambda_overhead']:+.1f} % (target ≤ +25 %)")
    print(f"  throughput λ₂ off: {r['scenes_per_s']:.1f} scenes/s, {r['vehicles_per_s']:.0f} vehicles/s;"
          f" λ₂ on: {r['scenes_per_s_lambda_on']:.1f} scenes/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
