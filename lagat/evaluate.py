"""Evaluation CLI: every predictor scored on the same samples, its errors and SSM rates per horizon.

``python -m lagat.evaluate --checkpoint CKPT [CKPT ...] --data PATH... [--split test|all] [--out DIR]``.

Every predictor — each given checkpoint (LA-GAT, no-lane-bias, LSTM-only; named by its kind or NAME=PATH), each
predictor of one's own (NAME=module.path:attribute, lagat.predictors.import_predictor) plus constant velocity and
constant acceleration — is scored on the SAME samples: ADE/FDE/NLL/miss rate per
horizon, RMSE at 1..5 s, and SSM rates on its predictions, with the ground-truth SSM rates beside them
(lagat.metrics). Writes ``results.json``, ``results.md`` and plots (loss curves from the checkpoints' logs,
ADE/FDE by horizon, SSM rates). ``--split test`` uses the checkpoint's own split seed on the 70/15/15 split
(the test part of its training recordings); ``all`` makes every vehicle a target (a held-out recording).
Checkpoints trained with different R_max each predict on the scene graphs of their own R_max (as in the
closed loop), on the same samples. An interrupted evaluation writes what it has, marked ``"partial": true``.
results.json keeps the loss histories the loss-curve figure draws, so ``--redraw RESULTS.json --out DIR`` draws
every figure again from it alone.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lagat.cache import add_cache_dir_argument
from lagat.omp import parse_before_torch
from lagat.reader_args import add_reader_arguments, reader_options


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m lagat.evaluate", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", nargs="+",
                    help="checkpoint(s), optionally NAME=PATH, and predictors of one's own, NAME=module.path:attribute")
    ap.add_argument("--data", nargs="+")
    ap.add_argument("--redraw", metavar="RESULTS.json", default=None,
                    help="only draw the figures of this results.json again, into --out (no --checkpoint / --data)")
    ap.add_argument("--format", default=None)
    ap.add_argument("--split", choices=["test", "all"], default="test")
    ap.add_argument("--split-seed", type=int, default=None, help="default: the checkpoint's own")
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--setting", default=None, help="name of this evaluation in the table")
    ap.add_argument("--out", default="results/evaluate")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--no-ssm", action="store_true")
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--threads", type=int, default=None)
    add_cache_dir_argument(ap)
    add_reader_arguments(ap)
    return ap


if __name__ == "__main__":      # python -m lagat.evaluate: --help, usage errors and OMP_WAIT_POLICY before torch loads
    parse_before_torch(build_parser(), sys.argv[1:])

import torch  # noqa: E402
from torch_geometric.data import Batch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from lagat import plots  # noqa: E402
from lagat.baselines import ConstantAcceleration, ConstantVelocity  # noqa: E402
from lagat.bootstrap import cluster_keys, paired_markdown  # noqa: E402
from lagat.checkpoint import CheckpointError  # noqa: E402
from lagat.cli_checks import (interrupted, named_signal, refuse_below_one, signal_of, stop_name,  # noqa: E402
                              stop_signals_interrupt, writable_out, write_failed)
from lagat.metrics import MetricAccumulator, SSMRateAccumulator, paired_horizons  # noqa: E402
from lagat.predictors import ModelPredictor, Predictor, PredictorError, load_predictor, predictor_r_max  # noqa: E402
from lagat.provenance import provenance, start_record  # noqa: E402
from lagat.report import DataError  # noqa: E402
from lagat.schema import HORIZON_NAMES, HORIZON_STEPS, PRETTY  # noqa: E402
from lagat.ssm import SSM_KINDS  # noqa: E402
from lagat.atomic import (OutputFolderError, WriteError, atomic_write_text, marked_outputs, read_json,  # noqa: E402
                          writable_folder)
from lagat.train import set_threads  # noqa: E402

BASELINE_NAMES = (ConstantVelocity.name, ConstantAcceleration.name)   # every table has them: not a label


def graph_radius(predictor: Predictor) -> float | None:
    """``predictor_r_max`` rounded: the key of a model's scene graphs; None for the baselines."""
    r = predictor_r_max(predictor)
    return None if r is None else round(r, 6)


def same_samples(own: Batch, base: Batch, r_max: float) -> Batch:
    """``own`` (the scenes' graphs at ``r_max``) if it holds the same vehicles and targets as ``base``."""
    if not (torch.equal(own.vehicle_id, base.vehicle_id) and torch.equal(own.target_mask, base.target_mask)
            and torch.equal(own.last_pos, base.last_pos)):
        raise DataError(f"the scenes built with R_max {r_max} m hold other samples than the first checkpoint's")
    return own


class NonFiniteOutput(ValueError):
    """A predictor gave NaN / inf: its table would be meaningless (a NaN error counts as no miss)."""


def check_finite(out: dict, name: str, first: int, end: int) -> None:
    """Refuse a batch's outputs (scenes ``first`` … ``end - 1``) that hold NaN or inf."""
    bad = sum(int((~torch.isfinite(v)).flatten(1).any(1).sum()) for v in out.values())
    if bad:
        raise NonFiniteOutput(f"predictor {name!r} gave non-finite outputs (NaN / inf) for {bad} vehicle-horizons "
                              f"in scenes {first}–{end - 1}; refusing to score it")


def evaluate_predictors(predictors: list[Predictor], scenes: list, batch_size: int = 32, ssm: bool = True,
                        progress: bool = True, desc: str = "evaluate", groups: Sequence[int] | None = None,
                        graphs: dict[float, list] | None = None) -> dict:
    """Score predictors on the same scenes; returns the per-setting result dict (see module docstring).

    ``groups``: the recording of each scene (vehicle ids repeat across recordings; default one recording),
    so that the paired bootstrap (``paired``: the first predictor against each other one) resamples vehicles.
    ``graphs``: the same scenes with the graphs of another R_max, by ``graph_radius``: a model trained with
    that R_max predicts on them (a graph is part of a model's input), every predictor is scored on ``scenes``.
    ``progress``: a bar on stderr where it is a terminal (off one, e.g. in a log, none); False: never.
    """
    acc = {p.name: MetricAccumulator(probabilistic=p.probabilistic) for p in predictors}
    group = np.zeros(len(scenes), dtype=np.int64) if groups is None else np.asarray(groups, dtype=np.int64)
    if len(group) != len(scenes):
        raise ValueError(f"{len(group)} scene groups for {len(scenes)} scenes")
    rates = {p.name: SSMRateAccumulator() for p in predictors} if ssm else {}
    truth = SSMRateAccumulator(truth=True) if ssm else None
    partial = False
    stopped = ""
    t0 = time.perf_counter()
    done = 0
    try:
        # a bar on a terminal only (None: tqdm asks stderr), as load_dataset's, the command's other long step
        for k in tqdm(range(0, len(scenes), batch_size), disable=None if progress else True, desc=desc,
                      file=sys.stderr):
            b = Batch.from_data_list(scenes[k:k + batch_size])
            own = {r: same_samples(Batch.from_data_list(sc[k:k + batch_size]), b, r)
                   for r, sc in (graphs or {}).items()}
            keys = cluster_keys(group[k + b.batch.numpy()], b.vehicle_id.numpy())
            outs = {}
            for p in predictors:           # every prediction of the batch first: an interrupt drops it whole
                with torch.no_grad():
                    outs[p.name] = p.predict(own.get(graph_radius(p), b))
                check_finite(outs[p.name], p.name, k, k + b.num_graphs)
            for name, out in outs.items():
                acc[name].update(out, b, keys)
                if ssm:
                    rates[name].update(out, b)
            if ssm:
                truth.update(None, b)
            done += b.num_graphs
    except KeyboardInterrupt as exc:    # Ctrl-C, or a SIGTERM the CLI takes as one (stop_signals_interrupt)
        partial = True
        stopped = f"interrupted ({stop_name(signal_of(exc))}) after {done} of {len(scenes)} scenes"
    res = {"partial": partial, "n_scenes": done, "wall_s": time.perf_counter() - t0,
           "n_target_nodes": int(sum(int(s.target_mask.sum()) for s in scenes[:done])), "predictors": {}}
    if stopped:
        res["partial_reason"] = stopped
    for p in predictors:
        res["predictors"][p.name] = {"probabilistic": p.probabilistic, "metrics": acc[p.name].result(),
                                     "ssm": rates[p.name].result() if ssm else None}
        if graphs and graph_radius(p) is not None:        # only with mixed radii: other tables stay as they were
            res["predictors"][p.name]["r_max_m"] = graph_radius(p)
    res["ground_truth_ssm"] = truth.result() if ssm else None
    try:
        res["paired"] = paired_horizons(acc, predictors[0].name) if predictors else {}
    except ValueError:
        if not partial:
            raise
        res["paired"] = {}          # interrupted between two predictors' updates of one batch
    return res


def _f(v, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    return f"{100 * v:.1f}" if pct else f"{v:.3f}"


def _coverage(m: dict) -> str:
    return "—" if m.get("coverage95") is None else f"{_f(m['coverage50'], True)} / {_f(m['coverage95'], True)}"


def markdown_table(results: dict[str, dict]) -> str:
    """One table per setting: predictor × horizon × metric, the ground-truth SSM row beside."""
    lines = []
    for setting, res in results.items():
        lines.append(f"### {setting}\n")
        n = {h: next(iter(res["predictors"].values()))["metrics"][h]["n"] for h in plots.HORIZONS} \
            if res["predictors"] else {}
        lines.append(f"{res['n_scenes']} scenes; samples with a full future: "
                     + ", ".join(f"{h}: n = {n[h]}" for h in n) + (" — **PARTIAL**" if res.get("partial") else ""))
        lines.append("")
        ssm_cols = [plots.SSM_LABELS[k] + " %" for k in SSM_KINDS] + ["jitter (m)"]
        lines.append("| Horizon | Predictor | ADE (m) | FDE (m) | RMSE (m) | NLL | In 50 / 95 % ellipse (%) | "
                     "Miss >2 m (%) | " + " | ".join(ssm_cols) + " |")
        lines.append("|" + "---|" * (8 + len(ssm_cols)))
        for t in HORIZON_STEPS:
            h = HORIZON_NAMES[t]
            for name, pr in res["predictors"].items():
                m = pr["metrics"][h]
                s = pr["ssm"][h] if pr["ssm"] else {}
                lines.append(f"| {h} | {PRETTY.get(name, name)} | {_f(m['ade'])} | {_f(m['fde'])} | "
                             f"{_f(pr['metrics']['rmse'][h])} | {_f(m.get('nll'))} | {_coverage(m)} | "
                             f"{_f(m['miss_rate'], True)} | "
                             + " | ".join(_f(s.get(k), True) for k in SSM_KINDS) + f" | {_f(s.get('jitter_m'))} |")
            if res.get("ground_truth_ssm"):
                g = res["ground_truth_ssm"][h]
                lines.append(f"| {h} | *ground truth* | | | | | | | " + " | ".join(_f(g[k], True) for k in SSM_KINDS)
                             + f" | {_f(g.get('jitter_m'))} |")
        lines += ["", "In 50 / 95 % ellipse: shares of samples whose true position at the horizon lies inside the "
                  "predicted Gaussian's 50 % / 95 % ellipse: 50 / 95 when the spreads are calibrated, less when they "
                  "are too narrow; more than 50 with less than 95 means heavier tails than a Gaussian."]
        if res.get("ground_truth_ssm"):
            lines += ["", "SSM rates: share of samples with an event within the horizon (lagat.ssm.ssm_events, speeds "
                      "from a line through ±0.2 s of positions); jitter: mean ‖pₖ₊₁ − 2pₖ + pₖ₋₁‖ per 0.1 s step of "
                      "the predicted means (ground truth: of the true futures), the step-to-step noise that any "
                      "speed taken from those positions inherits."]
        any_pred = next(iter(res["predictors"].values()), None)
        if any_pred:
            r = any_pred["metrics"]["rmse"]
            lines.append("")
            lines.append("RMSE (m) at 1..5 s from the 5 s head (CS-LSTM protocol): ")
            lines.append("")
            lines.append("| Predictor | " + " | ".join(r) + " |")
            lines.append("|---|" + "---|" * len(r))
            for name, pr in res["predictors"].items():
                lines.append(f"| {PRETTY.get(name, name)} | "
                             + " | ".join(_f(v) for v in pr["metrics"]["rmse"].values()) + " |")
            first = [(PRETTY.get(name, name), pr["metrics"].get("first_step_rmse"))
                     for name, pr in res["predictors"].items()]
            if all(v is not None for _, v in first):     # tables made before it was measured have none
                n1 = any_pred["metrics"]["first_step_n"]
                lines += ["", f"RMS error (m) of the first predicted step (0.1 s, 1 s head; n = {n1}), the step a "
                          "closed-loop rollout applies: " + ", ".join(f"{k} {_f(v)}" for k, v in first) + "."]
        lines += paired_markdown(res.get("paired") or {}, PRETTY)
        lines.append("")
    return "\n".join(lines)


LOSS_KEYS = ("epoch", *(f"{part}_{term}" for part in ("train", "val") for term in ("total", "nll", "ade", "ttc")))


def loss_histories(histories: dict[str, list] | None) -> dict[str, list[dict]]:
    """Per training run, the per-epoch losses of its log (``LOSS_KEYS``: what ``plots.loss_curves`` draws, with
    the loss parts), kept in results.json: without them the figure could be drawn only from the checkpoints or
    training runs, which a results folder does not keep."""
    return {name: [{k: row[k] for k in LOSS_KEYS if k in row} for row in rows]
            for name, rows in (histories or {}).items() if rows}


def write_outputs(results: dict[str, dict], out: Path, histories: dict[str, list] | None = None,
                  extra: dict | None = None, inputs: dict[str, str | Path] | None = None,
                  start: dict | None = None, markdown: str | None = None) -> dict[str, str]:
    """results.md (``markdown``, default ``markdown_table(results)``), the figures, provenance.json (software, git
    commit, digests of the ``inputs`` files: kept apart from results.json so that a regenerated table compares equal
    to the old one) and last results.json (with the ``loss_histories`` of ``histories``); returns the written paths.

    results.json marks a whole evaluation, as metrics.json a run folder: an earlier one is removed first and the new
    one written last (``marked_outputs``): a write that fails (a full disk) or an interrupt left new provenance beside
    old results."""
    out.mkdir(parents=True, exist_ok=True)
    payload = {"partial": any(r.get("partial") for r in results.values()), "settings": results,
               "loss_histories": loss_histories(histories), **(extra or {})}
    with marked_outputs(out, "results.json"):
        atomic_write_text(out / "results.md", markdown_table(results) if markdown is None else markdown)
        figures = write_figures(results, out, payload["loss_histories"])
        atomic_write_text(out / "provenance.json", json.dumps(provenance(inputs, start=start), indent=1) + "\n")
        atomic_write_text(out / "results.json", json.dumps(payload, indent=1, default=float))
    files = {"json": str(out / "results.json"), "markdown": str(out / "results.md"),
             "provenance": str(out / "provenance.json")}
    return {**files, **figures}


def write_figures(results: dict[str, dict], out: Path, histories: dict[str, list] | None) -> dict[str, str]:
    """The figures of ``results`` (and of the training runs' ``histories``) in ``out``; returns their paths."""
    files = {"ade_fde": str(plots.ade_fde_by_horizon(results, out / "ade_fde_by_horizon.png"))}
    for setting, res in results.items():
        if res.get("ground_truth_ssm"):
            slug = "".join(c if c.isalnum() else "_" for c in setting).strip("_")
            files[f"ssm_{slug}"] = str(plots.ssm_rates(res, out / f"ssm_rates_{slug}.png", setting))
    if histories and any(histories.values()):
        files["loss_curves"] = str(plots.loss_curves(histories, out / "loss_curves.png"))
    # a reused --out: figures of an earlier table (other settings, --no-ssm, no training log) must not stay
    for old in [*out.glob("ssm_rates_*.png"), out / "loss_curves.png"]:
        if old.is_file() and str(old) not in files.values():
            old.unlink()
    return files


def redraw(results_json: str | Path, out: str | Path) -> dict[str, str]:
    """The figures of an evaluation or ``lagat.reproduce`` drawn again from its results.json alone (no
    checkpoint, data or training run) into ``out``; one written before results.json kept ``loss_histories``
    has no loss curves to draw (a note says so)."""
    payload = read_json(results_json, DataError)
    settings = payload.get("settings")
    if not isinstance(settings, dict) or not all(isinstance(r, dict) and "predictors" in r
                                                 for r in settings.values()):
        raise DataError(f"{results_json}: no 'settings' of evaluated predictors (not a results.json of "
                        "lagat.evaluate / lagat.reproduce)")
    if "loss_histories" not in payload:
        print(f"note: {results_json} holds no loss_histories (written before they were kept): no loss curves",
              file=sys.stderr)
    return write_figures(settings, writable_folder(out), payload.get("loss_histories"))


def _checkpoint_predictors(specs: list[str]) -> list[Predictor]:
    """The ``--checkpoint`` list's predictors, in its order (the first is paired with every other one): each
    ``[NAME=]PATH`` a checkpoint, each ``[NAME=]module.path:attribute`` a predictor of one's own."""
    out, names = [], set()
    for spec in specs:
        # the label ends at the first "=", so the path may hold one (lr=0.1/best.pt); so may a bare existing file
        name, _, path = spec.partition("=") if "=" in spec and not Path(spec).is_file() else ("", "", spec)
        p = load_predictor(path, name=name or None)
        if p.name in BASELINE_NAMES:     # a label, or the name a predictor of one's own gives itself
            raise CheckpointError(f"--checkpoint {spec}: {p.name!r} is a baseline's name; label it otherwise")
        base = p.name
        k = 2
        while p.name in names:
            p.name = f"{base}_{k}"
            k += 1
        names.add(p.name)
        out.append(p)
    return out


def eval_scene_indices(ds, split: str) -> np.ndarray:
    """Scenes evaluated: those with a test-part target (``test``) or with any known future (``all``)."""
    if split == "test":
        return ds.scene_indices("test")
    return np.unique(np.concatenate([ds.scene_indices(part) for part in ds.parts]))   # every vehicle has a part


def scene_groups(ds, indices: np.ndarray) -> np.ndarray:
    """The recording of each scene (for ``evaluate_predictors(groups=...)``)."""
    return ds.packed["scene_recording"].numpy()[indices]


def no_scenes_reason(ds, split: str, split_seed: int) -> str:
    """Why ``split`` has no scene: a test part without any vehicle (a recording of a few vehicles) is not data
    too short for a window, which the one message blamed, with no word of ``--split all``."""
    n = len(ds.split_table)
    if split == "test" and len(ds) and not (ds.split_table["part"] == "test").any():
        return (f"the 70/15/15 split (seed {split_seed}) gave the test part none of the {n} vehicles: evaluate "
                "the whole recording with --split all")
    return (f"no evaluation scenes with target vehicles in split {split!r} (is the data too short for a 30-frame "
            "history + future?)")


def load_eval_scenes(paths, fmt, split: str, stride: int, r_max: float, split_seed: int,
                     cache_dir: str | os.PathLike | None, reader_options: dict | None = None):
    """(scenes, their recording groups, dataset) of ``split`` (``test`` or ``all`` vehicles as targets)."""
    from lagat.samples import load_dataset
    ds = load_dataset(paths, format=fmt, stride=stride, split="70/15/15", split_seed=split_seed, r_max=r_max,
                      cache_dir=cache_dir, reader_options=reader_options)
    idx = eval_scene_indices(ds, split)
    part = "test" if split == "test" else None
    return [ds.scene(int(s), part) for s in idx], scene_groups(ds, idx), ds


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    refuse_below_one(ap, a, "batch_size", "stride", "threads")   # --threads 0 ran on all cores without a word
    with stop_signals_interrupt():      # a SIGTERM takes Ctrl-C's path: the scenes scored so far written, partial
        try:
            return _main(ap, a)
        except KeyboardInterrupt as exc:    # reading the data, or writing the results
            return interrupted(f"no complete results in {a.out}", signal_of(exc))
        except WriteError as exc:           # a full disk: no results.json is left there (write_outputs)
            return write_failed(exc)


def _main(ap: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    """``main``'s body: check the inputs, evaluate, write; every refused input is an error line, exit 2, and
    leaves no new --out (it is made after the inputs' checks, before the evaluation whose results it is to hold)."""
    if a.redraw is not None:
        if a.checkpoint or a.data:
            ap.error("--redraw draws from the results.json alone: not with --checkpoint / --data")
        try:
            print(json.dumps(redraw(a.redraw, a.out), indent=1))
        except (DataError, OutputFolderError) as exc:   # missing, damaged or no evaluation output: names the file
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return 0
    if not (a.checkpoint and a.data):
        ap.error("the following arguments are required: --checkpoint, --data (or --redraw RESULTS.json)")
    opts = reader_options(a)
    start = start_record()
    set_threads(a.threads)
    try:
        models = _checkpoint_predictors(a.checkpoint)
    except (CheckpointError, PredictorError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    checkpoints = [m for m in models if isinstance(m, ModelPredictor)]
    if not checkpoints:
        print("error: --checkpoint: name at least one checkpoint; its R_max and split seed define the samples",
              file=sys.stderr)
        return 2
    first = checkpoints[0]
    split_seed = a.split_seed if a.split_seed is not None else int(
        first.checkpoint.get("provenance", {}).get("settings", {}).get("split_seed", 0))
    other_radii = sorted({graph_radius(m) for m in models} - {graph_radius(first), None})
    try:
        scenes, groups, ds = load_eval_scenes(a.data, a.format, a.split, a.stride, first.r_max, split_seed,
                                              a.cache_dir, opts)
        for line in ds.report.note_lines():
            print(line, file=sys.stderr)
        graphs = {r: load_eval_scenes(a.data, a.format, a.split, a.stride, r, split_seed, a.cache_dir, opts)[0]
                  for r in other_radii}
    except ValueError as exc:                       # DataError: names the file, column and row
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if other_radii:
        print(f"checkpoints trained with R_max {[graph_radius(m) for m in models]} m: each predicts on its own "
              "scene graphs, all are scored on the same samples", file=sys.stderr)
    if not scenes:
        print(f"error: {', '.join(map(str, a.data))}: {no_scenes_reason(ds, a.split, split_seed)}", file=sys.stderr)
        return 2
    out = writable_out(ap, a.out)
    predictors: list[Predictor] = list(models) + ([] if a.no_baselines else [ConstantVelocity(), ConstantAcceleration()])
    setting = a.setting or f"{', '.join(Path(p).name for p in a.data)} ({a.split})"
    try:
        res = evaluate_predictors(predictors, scenes, a.batch_size, ssm=not a.no_ssm, desc=setting, groups=groups,
                                  graphs=graphs)
    except (DataError, NonFiniteOutput) as exc:     # same_samples' check, a broken model; a bug stays a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    res["data_provenance"] = ds.provenance
    histories = {m.name: m.checkpoint.get("training", {}).get("history", []) for m in checkpoints}
    inputs = {**{f"checkpoint.{m.name}": m.path for m in models},
              **{f"data.{Path(d).name}": d for d in a.data if Path(d).is_file()}}
    files = write_outputs({setting: res}, out, histories, inputs=inputs, start=start)
    print(markdown_table({setting: res}))
    print(json.dumps(files, indent=1))
    return 128 + named_signal(res.get("partial_reason")) if res["partial"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
