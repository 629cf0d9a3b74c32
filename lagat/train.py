"""Training CLI: ``python -m lagat.train pretrain|finetune --data PATH... [options]`` (DESIGN §5).

Paper defaults: pretrain AdamW lr 1e-3 / wd 1e-4, clip 5, ReduceLROnPlateau(patience 3, factor 0.5),
10 epochs, batch 32 scenes, 70/15/15 split by vehicle; finetune: ``--init`` required, the encoder (BiLSTM +
its projection) frozen — only the GATv2 layers and heads train — lr 3e-4, 8 epochs, 70/30 split.
Outputs in ``--out``: ``best.pt`` (lowest validation loss), ``last.pt`` (every epoch, atomic, with
optimizer/scheduler state so ``--resume`` continues), ``metrics.jsonl`` + ``metrics.csv`` (one row per
epoch), ``status.json`` (``partial`` true until the run finishes; an interrupted run says so).
Deterministic: same seed, data and thread count → same numbers (seeded init, epoch-seeded scene order); the
torch thread count changes the float sums, so each epoch's row records the ``threads`` it trained with.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from lagat.cache import add_cache_dir_argument
from lagat.omp import parse_before_torch
from lagat.reader_args import add_reader_arguments, reader_options
from lagat.schema import DT, HORIZON_STEPS, MODEL_KINDS, T_OBS

STAGES = {
    "pretrain": dict(lr=1e-3, epochs=10, split="70/15/15"),
    "finetune": dict(lr=3e-4, epochs=8, split="70/30"),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lagat.train", description=__doc__.split("\n")[0])
    p.add_argument("stage", choices=list(STAGES))
    p.add_argument("--data", nargs="+", required=True, help="recording files (NGSIM .txt/.csv, UTE .csv)")
    p.add_argument("--format", default=None, help="reader format (default: detect)")
    p.add_argument("--out", default=None, help="output folder (default results/train/<stage>-<model>-s<seed>)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--stride", type=int, default=10, help="frames between prediction times")
    p.add_argument("--init", help="checkpoint to start from (required for finetune)")
    p.add_argument("--model", choices=MODEL_KINDS, default="lagat")
    p.add_argument("--lambda-ttc", type=float, default=0.0, help="λ₂ weight of the TTC penalty (paper: 0)")
    p.add_argument("--cv-residual", action="store_true",
                   help="mean = constant-velocity displacement + learned correction (not the paper's model)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default $LAGAT_THREADS or all cores)")
    add_cache_dir_argument(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bars (a line per epoch remains)")
    add_reader_arguments(p)
    return p


if __name__ == "__main__":      # python -m lagat.train: --help, usage errors and OMP_WAIT_POLICY before torch loads
    parse_before_torch(build_parser(), sys.argv[1:])

import torch  # noqa: E402
from torch_geometric.data import Batch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from lagat.atomic import WriteError, atomic_write_text, read_json, writable_folder  # noqa: E402
from lagat.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint  # noqa: E402
from lagat.cli_checks import (interrupted, refuse_below_one, signal_of, stop_signals_interrupt,  # noqa: E402
                              write_failed)
from lagat.losses import LossConfig, lagat_loss  # noqa: E402
from lagat.metrics import MetricAccumulator  # noqa: E402
from lagat.model import LAGAT, ModelConfig  # noqa: E402
from lagat.normalisation import fit_normaliser  # noqa: E402
from lagat.provenance import file_digest  # noqa: E402


@dataclass
class TrainConfig:
    stage: str = "pretrain"
    model: str = "lagat"
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    clip: float = 5.0
    patience: int = 3
    factor: float = 0.5
    seed: int = 0
    lambda_ttc: float = 0.0
    cv_residual: bool = False
    init: str | None = None
    threads: int | None = None
    progress: bool = True
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ValueError(f"stage {self.stage!r} not in {list(STAGES)}")
        if self.model not in MODEL_KINDS:
            raise ValueError(f"--model {self.model!r} not in {MODEL_KINDS}")
        if self.stage == "finetune" and not self.init:
            raise ValueError("finetune needs --init CHECKPOINT (a pretrained model)")
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise ValueError("epochs, batch size and lr must be positive")


def set_threads(threads: int | None) -> int:
    """Torch intra-op threads: ``threads`` or $LAGAT_THREADS or all cores."""
    n = threads or int(os.environ.get("LAGAT_THREADS", 0)) or os.cpu_count() or 1
    torch.set_num_threads(n)
    return n


def batches(scenes: list, batch_size: int, generator: torch.Generator | None = None):
    """Mini-batches of whole scenes; shuffled by ``generator`` (deterministic) or in order."""
    order = torch.randperm(len(scenes), generator=generator).tolist() if generator is not None else range(len(scenes))
    order = list(order)
    for k in range(0, len(order), batch_size):
        yield Batch.from_data_list([scenes[i] for i in order[k:k + batch_size]])


@torch.no_grad()
def evaluate_loss(model: LAGAT, scenes: list, batch_size: int, loss_cfg: LossConfig) -> dict[str, float]:
    """Mean loss parts over scenes (weighted by batch) plus ADE/FDE per horizon of the validation set."""
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    acc = MetricAccumulator(probabilistic=True)
    for b in batches(scenes, batch_size):
        preds = model(b)
        parts = lagat_loss(preds, b, loss_cfg)
        w = b.num_graphs
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + float(v) * w
        count += w
        acc.update(preds, b)
    out = {k: v / max(count, 1) for k, v in sums.items()}
    m = acc.result()
    for h in ("1s", "3s", "5s"):
        out[f"ade_{h}"] = m[h]["ade"]
        out[f"fde_{h}"] = m[h]["fde"]
    return out


def write_log(out: Path, history: list[dict]) -> None:
    atomic_write_text(out / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in history))
    if history:
        buf = io.StringIO()
        keys = list(dict.fromkeys(k for r in history for k in r))
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(history)
        atomic_write_text(out / "metrics.csv", buf.getvalue())


def build_model(cfg: TrainConfig, train_scenes: list) -> tuple[LAGAT, float | None]:
    """Fresh model (pretrain; normalisation fitted on the training scenes) or the --init model (finetune;
    its normalisation is kept because the frozen encoder was trained on it). Returns (model, init r_max)."""
    if cfg.init:
        model, ck = load_checkpoint(cfg.init)
        if model.config.kind != cfg.model:
            raise CheckpointError(f"--init {cfg.init} is a {model.config.kind!r} model, --model is {cfg.model!r}")
        return model, ck["r_max"]
    model = LAGAT(ModelConfig(kind=cfg.model, cv_residual=cfg.cv_residual),
                  fit_normaliser(train_scenes, cv_residual=cfg.cv_residual))
    return model, None


@dataclass
class TrainResult:
    out_dir: Path
    best_path: Path
    last_path: Path
    history: list[dict]
    best_val: float
    wall_s: float
    stopped_by: int | None = None   # the signal that interrupted the run (SIGINT: Ctrl-C, SIGTERM); None: finished

    @property
    def partial(self) -> bool:
        """Interrupted: the epochs done are saved, the status marked, ``--resume`` continues it."""
        return self.stopped_by is not None


# not what is trained: threads change only its float rounding, and the --init checkpoint is compared by its sha256
# (a work dir copied elsewhere names another path for the same bytes)
VOLATILE_CONFIG = ("threads", "progress", "init")
RESUME_FREE = (*VOLATILE_CONFIG, "epochs")        # may differ on --resume: the epochs trained stay what they were


def config_changes(stored: dict, cfg: TrainConfig, ignore: tuple[str, ...] = VOLATILE_CONFIG) -> dict:
    """``{field: (stored, now)}`` for the fields of ``cfg`` that differ from a stored run's config (its JSON form)."""
    mine = json.loads(json.dumps(asdict(cfg)))
    return {k: (stored.get(k), v) for k, v in mine.items() if k not in ignore and stored.get(k) != v}


def init_digest(cfg: TrainConfig) -> str | None:
    """sha256 of the ``--init`` checkpoint: its path stays the same when the pre-training behind it is redone."""
    return file_digest(Path(cfg.init))["sha256"] if cfg.init else None


def check_resumable(ck: dict, cfg: TrainConfig, provenance: dict | None, path: Path) -> None:
    """Refuse to continue a run with other settings or data: its log, checkpoint and provenance would claim
    settings the kept epochs were not trained with (the optimizer state keeps the stored learning rate)."""
    diff = config_changes((ck.get("training") or {}).get("config") or {}, cfg, RESUME_FREE)
    if diff:
        raise CheckpointError(f"--resume: {path} was trained with other settings (stored, now): {diff}; "
                              "resume with the stored settings or train into another --out")
    key, now = (ck.get("provenance") or {}).get("cache_key"), (provenance or {}).get("cache_key")
    if key != now:
        raise CheckpointError(f"--resume: {path} was trained on other data or data-layer code (dataset cache key "
                              f"{str(key)[:12]} stored, {str(now)[:12]} now); train into another --out")
    stored_init, init = (ck.get("training") or {}).get("init_sha256"), init_digest(cfg)
    if stored_init != init:
        raise CheckpointError(f"--resume: {path} was fine-tuned from another --init checkpoint (sha256 "
                              f"{str(stored_init)[:12]} stored, {str(init)[:12]} now: {cfg.init}); train into "
                              "another --out")


def longest_future_steps(scenes: list) -> int:
    """The most future frames any target of ``scenes`` has (``fut_mask`` counts only the frames present)."""
    return max((int(s.fut_mask[s.target_mask].sum(dim=1).max()) for s in scenes if bool(s.target_mask.any())),
               default=0)


def check_full_futures(scenes: list, part: str, source: str = "") -> None:
    """Refuse scenes none of whose targets has a future as long as the longest horizon (5 s). Shorter futures
    are masked, so such data trains without an error, but the 5 s head never sees a target (its loss and
    ADE@5s are NaN / missing) and the checkpoint is untrained where the closed loop scores it; the typical
    cause is a recording shorter than one window (3 s of history + 5 s of future of one vehicle)."""
    need = max(HORIZON_STEPS)
    longest = longest_future_steps(scenes)
    if longest >= need:
        return
    raise ValueError(
        f"{source}no {part} target has a full {need * DT:g} s future (the longest has {longest * DT:.1f} s): a "
        f"sample needs {T_OBS * DT:g} s of history and {need * DT:g} s of future of one vehicle "
        f"({T_OBS + need} frames at {1 / DT:g} Hz); the recording is too short or its tracks are cut into "
        "short pieces: record longer (e.g. sim_bridge.record --duration)")


class TrainingDiverged(ValueError):
    """The loss became NaN / inf: every later step would be NaN too, and ``last.pt`` would hold NaN weights."""


def check_finite_loss(loss: float, where: str, cfg: TrainConfig) -> None:
    """Stop at the first non-finite loss (a NaN loss never improves on ``best``, so the run went on to its last
    epoch, saved NaN weights as ``last.pt`` and reported an infinite best validation loss with no ``best.pt``)."""
    if not math.isfinite(loss):
        raise TrainingDiverged(f"training diverged: the loss is {loss} at {where} (--lr {cfg.lr:g}); train again "
                               "with a lower --lr")


def train(cfg: TrainConfig, train_scenes: list, val_scenes: list, r_max: float, out_dir: str | Path,
          provenance: dict | None = None, resume: bool = False) -> TrainResult:
    """Train on in-memory scenes; the CLI and ``lagat.reproduce`` both call this."""
    files = [str(f.get("path")) if isinstance(f, dict) else str(f) for f in (provenance or {}).get("files") or []]
    source = f"{', '.join(files)}: " if files else ""            # errors name the data they are about
    if not train_scenes:
        raise ValueError(f"{source}no training scenes (is the data too short for a 30-frame history + future?)")
    check_full_futures(train_scenes, "training", source)   # first: too short a recording also leaves val empty
    if not val_scenes:
        raise ValueError(f"{source}no validation scenes: the split gave the validation part no samples")
    out = Path(out_dir)
    threads = set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model, _ = build_model(cfg, train_scenes)
    if cfg.stage == "finetune":
        for p in model.encoder.parameters():
            p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", patience=cfg.patience, factor=cfg.factor)
    loss_cfg = LossConfig(ttc_weight=cfg.lambda_ttc)
    history: list[dict] = []
    best_val = math.inf
    start_epoch = 1
    earlier_s = 0.0
    last_path, best_path = out / "last.pt", out / "best.pt"
    if resume:
        if not last_path.is_file():
            raise CheckpointError(f"--resume: {last_path} does not exist")
        ck = read_checkpoint(last_path)
        check_resumable(ck, cfg, provenance, last_path)
        model.load_state_dict(ck["state_dict"])
        st = ck.get("resume") or {}
        if not st:
            raise CheckpointError(f"{last_path} has no resume state")
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        history = list(ck["training"].get("history", []))
        best_val = float(st["best_val"])
        start_epoch = int(st["epoch"]) + 1
        # the kept epochs' wall time, so that a resumed run reports its whole training time
        if (out / "status.json").is_file():
            earlier_s = float(read_json(out / "status.json").get("wall_s", 0.0))
    else:   # a fresh start: an earlier run's checkpoints must not be taken for this run's (resume, reuse)
        if last_path.is_file() or best_path.is_file():   # (an --out under a file has none: its error comes below)
            print(f"note: {out} held an earlier training run; its checkpoints are replaced by this run's "
                  "(--resume continues one)", file=sys.stderr)
            for stale in (last_path, best_path):
                stale.unlink(missing_ok=True)
    check_full_futures(val_scenes, "validation", source)
    writable_folder(out)        # once the checks passed: a refused training leaves no new --out (OutputFolderError)
    meta = {"stage": cfg.stage, "config": asdict(cfg), "init_sha256": init_digest(cfg),
            "n_train_scenes": len(train_scenes),
            "n_val_scenes": len(val_scenes),
            "n_train_targets": int(sum(int(s.target_mask.sum()) for s in train_scenes))}
    status = {"partial": True, "epochs_done": start_epoch - 1, "epochs": cfg.epochs, "wall_s": earlier_s, **meta}
    atomic_write_text(out / "status.json", json.dumps(status, indent=1))
    t0 = time.perf_counter()

    def wall_s() -> float:
        """Training time of this run so far, the kept epochs of earlier calls included."""
        return earlier_s + time.perf_counter() - t0

    try:
        for epoch in range(start_epoch, cfg.epochs + 1):
            model.train()
            g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
            n_b = math.ceil(len(train_scenes) / cfg.batch_size)
            sums = {"total": 0.0, "nll": 0.0, "ade": 0.0, "ttc": 0.0}
            te = time.perf_counter()
            n_sc = n_veh = 0
            # a bar on a terminal only (None: tqdm asks stderr); in a batch log it was carriage-return garbage
            bar = tqdm(batches(train_scenes, cfg.batch_size, g), total=n_b, disable=None if cfg.progress else True,
                       desc=f"{cfg.stage} {cfg.model} epoch {epoch}/{cfg.epochs}", file=sys.stderr, leave=False,
                       mininterval=1.0)
            for i, b in enumerate(bar, 1):
                parts = lagat_loss(model(b), b, loss_cfg)
                check_finite_loss(float(parts["total"].detach()), f"epoch {epoch}, batch {i} of {n_b}", cfg)
                opt.zero_grad(set_to_none=True)
                parts["total"].backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.clip)
                opt.step()
                for k in sums:
                    if k in parts:
                        sums[k] += float(parts[k].detach()) * b.num_graphs
                n_sc += b.num_graphs
                n_veh += b.num_nodes
                bar.set_postfix(loss=f"{float(parts['total'].detach()):.3f}", refresh=False)
            train_s = time.perf_counter() - te
            val = evaluate_loss(model, val_scenes, cfg.batch_size, loss_cfg)
            check_finite_loss(val["total"], f"epoch {epoch}, validation", cfg)
            lr = opt.param_groups[0]["lr"]          # the rate this epoch trained at, before the plateau step
            sched.step(val["total"])
            row = {"epoch": epoch, "lr": lr, "threads": threads,
                   **{f"train_{k}": v / max(n_sc, 1) for k, v in sums.items() if k != "ttc" or cfg.lambda_ttc},
                   **{f"val_{k}": v for k, v in val.items()},
                   "train_s": train_s, "scenes_per_s": n_sc / train_s, "vehicles_per_s": n_veh / train_s}
            history.append(row)
            improved = val["total"] < best_val
            if improved:
                best_val = val["total"]
            training = {**meta, "epoch": epoch, "best_val": best_val, "history": history}
            if improved:
                save_checkpoint(best_path, model, r_max, provenance, training)
            save_checkpoint(last_path, model, r_max, provenance, training,
                            extra_state={"optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                                         "epoch": epoch, "best_val": best_val})
            write_log(out, history)
            status.update(epochs_done=epoch, best_val=best_val, wall_s=wall_s())
            atomic_write_text(out / "status.json", json.dumps(status, indent=1))
            # one line per epoch, with or without bars (the log of a parallel job has no bars); its newline in the
            # same write, so a Ctrl-C / SIGTERM landing between the two writes of end="\n" cannot glue the next line on
            tqdm.write(f"[{cfg.stage} {cfg.model}] epoch {epoch}: train {row['train_total']:.4f} "
                       f"val {val['total']:.4f} ADE@5s {val['ade_5s']:.3f} m "
                       f"({row['scenes_per_s']:.1f} scenes/s){' *' if improved else ''}\n", file=sys.stderr, end="")
    except TrainingDiverged as exc:     # the epochs before stay as saved (their checkpoints finite)
        done = status["epochs_done"]
        status.update(partial=True, diverged=str(exc))
        atomic_write_text(out / "status.json", json.dumps(status, indent=1))
        raise TrainingDiverged(f"{exc}; {done} epoch(s) before it saved in {out}" if done else
                               f"{exc}; no epoch saved in {out}") from exc
    except WriteError as exc:           # a full disk: the checkpoints of the epochs before are whole (atomic writes)
        done = status["epochs_done"]
        raise WriteError(f"{exc}; {done} epoch(s) saved in {out} (free some space, then --resume)" if done else
                         f"{exc}; no epoch in {out} to --resume from") from exc
    except KeyboardInterrupt as exc:    # Ctrl-C, or a SIGTERM where the caller took it as one (stop_signals_interrupt)
        status.update(partial=True, interrupted=True)
        atomic_write_text(out / "status.json", json.dumps(status, indent=1))
        interrupted(f"{status['epochs_done']} epoch(s) saved in {out} (resume with --resume)", signal_of(exc))
        return TrainResult(out, best_path, last_path, history, best_val, wall_s(), signal_of(exc))
    status.update(partial=False, wall_s=wall_s())
    atomic_write_text(out / "status.json", json.dumps(status, indent=1))
    return TrainResult(out, best_path, last_path, history, best_val, status["wall_s"])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    # --threads 0 trained on all cores without a word; --epochs / --batch-size 0 named neither flag nor value
    refuse_below_one(parser, a, "epochs", "batch_size", "stride", "threads")
    with stop_signals_interrupt():      # a SIGTERM takes Ctrl-C's path: epochs saved, status interrupted, exit 143
        try:
            return _main(a)
        except KeyboardInterrupt as exc:    # before the first epoch began (reading the data, building scenes)
            return interrupted("nothing trained", signal_of(exc))
        except WriteError as exc:           # a full disk: the epochs saved before stay (atomic writes)
            return write_failed(exc)


def _main(a: argparse.Namespace) -> int:
    """``main``'s body: the data, then training; every refused input is an error line, exit 2."""
    d = STAGES[a.stage]
    try:
        cfg = TrainConfig(stage=a.stage, model=a.model, epochs=d["epochs"] if a.epochs is None else a.epochs,
                          batch_size=a.batch_size, lr=d["lr"] if a.lr is None else a.lr, seed=a.seed,
                          lambda_ttc=a.lambda_ttc, cv_residual=a.cv_residual, init=a.init, threads=a.threads,
                          progress=not a.no_progress)
        init = read_checkpoint(a.init) if a.init else None
        init_r_max = init["r_max"] if init else None
        if init and a.cv_residual != bool(init["model_config"].get("cv_residual")):
            cfg = replace(cfg, cv_residual=bool(init["model_config"].get("cv_residual")))
        from lagat.samples import load_dataset     # the data layer, imported only by the CLI that needs it
        ds = load_dataset(a.data, format=a.format, stride=a.stride, split=d["split"], split_seed=a.split_seed,
                          r_max=init_r_max, cache_dir=a.cache_dir, reader_options=reader_options(a))
        for line in ds.report.note_lines():
            print(line, file=sys.stderr)
        res = train(cfg, ds.scenes("train"), ds.scenes("val"), ds.r_max,      # train() makes --out, after its checks
                    a.out or f"results/train/{a.stage}-{a.model}-s{a.seed}", provenance=ds.provenance, resume=a.resume)
    except (ValueError, CheckpointError) as exc:    # DataError, OutputFolderError: ValueErrors naming what
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"out": str(res.out_dir), "best": str(res.best_path), "best_val": res.best_val,
                      "partial": res.partial, "wall_s": round(res.wall_s, 1)}))
    return 128 + res.stopped_by if res.stopped_by is not None else 0


if __name__ == "__main__":
    raise SystemExit(main())
