"""``python -m sim_bridge.forward_bench``: the closed loop's forward pass alone, eager vs ``--jit`` / ``--compile``.

Records ``--ticks`` consecutive prediction ticks' scene batches from a short run of ``--scenario`` (after its
``--warmup``; every vehicle with a full 3 s history, every 0.1 s step, built by the loop's own code:
``HistoryBuffer`` → ``OnlinePredictor.scene_batches``), batches them in blocks of ``--tick-group`` ticks as the loop
does (``predict_worker.merged_scene``; default 4, as ``sim_bridge.run``), then times one model's forward pass over
them, one torch thread, every variant in this process, alternated ``--repeats`` times (median kept; ms per tick):
- ``eager``: ``predict`` under ``torch.inference_mode``, as ``OnlinePredictor.forward`` calls it (the reference);
- ``no_grad``: ``predict`` without ``inference_mode`` (its own ``no_grad`` only);
- ``jit``: ``ModelPredictor.jit`` (``--jit``: a frozen TorchScript trace);
- ``compile``: ``ModelPredictor.compile`` (``--compile``: ``torch.compile``, dynamic shapes; tens of seconds to set up).
Prints per variant the ms per tick (wall and CPU of this process; the CPU time is the steadier on a shared machine),
its speed-up over eager, the one-off cost (setting up, and the slowest block of the first pass over the ticks:
a recompile there shows), and the largest |difference| from eager of the predicted means (metres) and of all five
parameters. ``--profile`` adds where an eager pass spends its time: the BiLSTM, the rest of the encoder, each GAT
layer, the heads and the rest (module hooks; the profile's own pass, after the timed ones). Teleports do not
restart a history here (the timing does not depend on them). Figures, no assertions.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

VARIANTS = ("eager", "no_grad", "jit", "compile")


class TickRecorder:
    """A ``StepObserver`` keeping the scene batch of the first ``limit`` ticks (every step with a full history)."""

    def __init__(self, online, limit: int) -> None:
        self.online, self.limit, self.batches = online, limit, []

    def on_start(self, meta) -> None:
        from sim_bridge.online import HistoryBuffer
        self.buffer = HistoryBuffer()

    def on_step(self, frame: dict, step: int) -> None:
        self.buffer.push(frame)
        windows = self.buffer.windows() if len(self.batches) < self.limit and len(frame["frame"]) else []
        if windows:
            self.batches.append(next(iter(self.online.scene_batches(windows).values())))

    def on_end(self) -> dict:
        return {}


def blocks_of(batches: list, group: int) -> list:
    """The ticks' scenes in blocks of ``group`` consecutive ticks, one scene each, as the loop batches them."""
    from sim_bridge.predict_worker import merged_scene
    return [b[0] if len(b) == 1 else merged_scene(b, plain=False)
            for b in (batches[i:i + group] for i in range(0, len(batches), group))]


def profile_pass(model, blocks: list) -> dict[str, float]:
    """Seconds of one eager pass over ``blocks`` spent in each part of the model (forward hooks; nested parts are
    taken out of the part around them, so the parts sum to the pass)."""
    import torch
    parts = {"BiLSTM": model.encoder.lstm, "encoder projection": model.encoder,
             **{f"GAT layer {k + 1}": layer for k, layer in enumerate(model.gat)}, "heads": model.heads}
    spent = dict.fromkeys(parts, 0.0)
    start: dict[str, float] = {}
    handles = []
    for name, module in parts.items():
        handles.append(module.register_forward_pre_hook(lambda m, i, n=name: start.__setitem__(n, time.perf_counter())))
        handles.append(module.register_forward_hook(
            lambda m, i, o, n=name: spent.__setitem__(n, spent[n] + time.perf_counter() - start[n])))
    try:
        t0 = time.perf_counter()
        with torch.inference_mode():
            for block in blocks:
                model(block)
        total = time.perf_counter() - t0
    finally:
        for h in handles:
            h.remove()
    spent["encoder projection"] -= spent["BiLSTM"]
    spent["the rest (graph edges, normalisation, outputs)"] = total - sum(spent.values())
    return spent


def record_ticks(scenario: str, ticks: int, warmup: float, seed: int, predictor) -> list:
    """The scene batches of ``ticks`` consecutive ticks of a short run (``predictor``'s graph radius)."""
    from lagat.schema import DT, T_OBS
    from sim_bridge.online import OnlinePredictor
    from sim_bridge.run import run
    from sim_bridge.scenario import load_scenario
    recorder = TickRecorder(OnlinePredictor([predictor]), ticks)
    cfg = load_scenario(scenario).with_overrides(duration_s=(T_OBS + ticks) * DT, warmup_s=warmup, seed=seed)
    with tempfile.TemporaryDirectory(prefix="lagat-forward-bench-") as tmp:
        run(cfg, Path(tmp), [recorder], progress=False, ssm=False)
    return recorder.batches


@dataclass
class Variant:
    name: str
    predictor: object            # its own copy of the model (a ModelPredictor)
    forward: Callable            # batch -> {T_H: [N, T_H, 5]}
    setup_s: float               # seconds it took to prepare (trace / compile)


def make_variant(name: str, checkpoint: Path | None) -> Variant:
    """A fresh copy of the model, prepared as ``name`` says; ``setup_s``: what preparing it took."""
    import torch
    from lagat.predictors import load_predictor
    predictor = load_predictor(checkpoint or "lagat")
    setup_s = {"jit": predictor.jit, "compile": predictor.compile}.get(name, lambda: 0.0)()
    if name == "no_grad":
        return Variant(name, predictor, predictor.predict, setup_s)

    def forward(batch):
        with torch.inference_mode():
            return predictor.predict(batch)
    return Variant(name, predictor, forward, setup_s)


def max_differences(variant: Variant, reference: list[dict], batches: list) -> tuple[float, float]:
    """Largest |variant − eager| over the ticks: of the means (μx, μy), of all five parameters."""
    mean = every = 0.0
    for want, batch in zip(reference, batches):
        got = variant.forward(batch)
        for t, w in want.items():
            d = (got[t] - w).abs()
            mean, every = max(mean, float(d[..., :2].max())), max(every, float(d.max()))
    return mean, every


def time_pass(forward: Callable, batches: list) -> tuple[float, float]:
    """(wall, cpu) ms per tick of one pass over the ticks."""
    t0, c0 = time.perf_counter(), time.process_time()
    for batch in batches:
        forward(batch)
    return 1e3 * (time.perf_counter() - t0) / len(batches), 1e3 * (time.process_time() - c0) / len(batches)


def slowest_first_block_ms(forward: Callable, batches: list) -> float:
    """The slowest block of a variant's first pass over the recorded ticks (a recompile shows here)."""
    slowest = 0.0
    for batch in batches:
        t0 = time.perf_counter()
        forward(batch)
        slowest = max(slowest, time.perf_counter() - t0)
    return 1e3 * slowest


def parse_variants(parser: argparse.ArgumentParser, text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown or not names:
        parser.error(f"--variants {text!r}: choose from {', '.join(VARIANTS)}")
    return ["eager", *[n for n in dict.fromkeys(names) if n != "eager"]]   # eager is the reference, always first


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it."""
    p = argparse.ArgumentParser(prog="python -m sim_bridge.forward_bench", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="sqm_w2")
    p.add_argument("--ticks", type=int, default=200, help="consecutive ticks recorded (0.1 s apart)")
    p.add_argument("--warmup", type=float, default=None, help="seconds before the recording (default: scenario's)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--checkpoint", type=Path, help="model checkpoint (default results/reference/lagat_finetuned.pt)")
    p.add_argument("--variants", default="eager,no_grad,jit", help=f"comma list of {', '.join(VARIANTS)}")
    p.add_argument("--tick-group", type=int, default=4, metavar="N",
                   help="ticks per forward pass, as sim_bridge.run's --tick-group (default 4; 1: a pass per tick)")
    p.add_argument("--profile", action="store_true", help="also print where an eager pass spends its time")
    return p


def main(argv: list[str] | None = None) -> int:
    from lagat.cli_checks import interrupted, refuse_below_one
    from sim_bridge.scenario import ScenarioError, load_scenario

    p = build_parser()
    args = p.parse_args(argv)
    refuse_below_one(p, args, "ticks", "repeats", "tick_group")
    names = parse_variants(p, args.variants)
    try:
        cfg = load_scenario(args.scenario).with_overrides(warmup_s=args.warmup, seed=args.seed)
    except ScenarioError as exc:
        p.error(str(exc))
    if args.checkpoint is not None and not args.checkpoint.is_file():
        p.error(f"--checkpoint {args.checkpoint}: checkpoint file not found")
    import torch
    from sim_bridge.online import set_torch_threads
    set_torch_threads(1)
    try:
        variants = [make_variant("eager", args.checkpoint)]
        batches = record_ticks(args.scenario, args.ticks, cfg.warmup_s, cfg.seed, variants[0].predictor)
        if not batches:
            p.error(f"--scenario {args.scenario}: no vehicle had a full history in the recorded steps")
        nodes = [int(b.num_nodes) for b in batches]
        edges = [int(b.edge_index.shape[1]) for b in batches]
        print(f"{args.scenario} seed {cfg.seed}: {len(batches)} ticks after a {cfg.warmup_s:g} s warm-up; vehicles per "
              f"tick {min(nodes)}–{max(nodes)} (mean {statistics.mean(nodes):.1f}), edges {min(edges)}–{max(edges)}; "
              f"blocks of {args.tick_group} tick(s) per pass; torch {torch.__version__}, {torch.get_num_threads()} thread")
        ticks, batches = len(batches), blocks_of(batches, args.tick_group)
        variants += [make_variant(name, args.checkpoint) for name in names[1:]]
        first = {v.name: slowest_first_block_ms(v.forward, batches) for v in variants}
        reference = [variants[0].forward(b) for b in batches]
        diffs = {v.name: max_differences(v, reference, batches) for v in variants}
        wall: dict[str, list[float]] = {v.name: [] for v in variants}
        cpu: dict[str, list[float]] = {v.name: [] for v in variants}
        for r in range(args.repeats):
            for v in (variants if r % 2 == 0 else variants[::-1]):
                w, c = time_pass(v.forward, batches)
                wall[v.name].append(w * len(batches) / ticks)      # per tick, not per block
                cpu[v.name].append(c * len(batches) / ticks)
        profile = profile_pass(variants[0].predictor.model, batches) if args.profile else None
    except KeyboardInterrupt:
        return interrupted("no figures (the timing is over all repeats)")
    w0, c0 = statistics.median(wall["eager"]), statistics.median(cpu["eager"])
    print(f"median of {args.repeats} passes over the ticks (ms per tick; speed-up over eager):")
    for v in variants:
        w, c = statistics.median(wall[v.name]), statistics.median(cpu[v.name])
        mean, every = diffs[v.name]
        print(f"  {v.name:8s} wall {w:6.2f} ({w0 / w:4.2f}x)  cpu {c:6.2f} ({c0 / c:4.2f}x)   one-off: setup "
              f"{v.setup_s:5.1f} s, slowest first-pass block {first[v.name]:7.1f} ms   max |diff| means {mean:.1e} m, "
              f"all parameters {every:.1e}")
    if profile:
        total = sum(profile.values())
        print(f"where an eager pass spends its time ({1e3 * total / ticks:.2f} ms per tick in this pass):")
        for part, seconds in profile.items():
            print(f"  {part:48s} {100 * seconds / total:5.1f} %  {1e3 * seconds / ticks:6.3f} ms per tick")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
