"""Figures mirroring the paper's (matplotlib Agg, PNG): loss curves (Fig. 2), ADE/FDE by horizon and
setting (Fig. 3), SSM rates on predictions beside ground truth (Fig. 4). Every figure is drawn from
measured results passed in; nothing is invented. A predictor has one colour in every figure of the project,
these and the closed loop's (``palette``)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from lagat.atomic import atomic_write  # noqa: E402

HORIZONS = ("1s", "3s", "5s")
SSM_LABELS = {"collision_centre": "collision (<2 m)", "collision_bbox": "collision (bbox)",
              "ttc_violation": "TTC < 1.5 s", "drac_exceedance": "DRAC > 3.4"}
COLOURS = {"lagat": "tab:red", "nolane": "tab:orange", "lstm": "tab:purple", "cv": "tab:blue",
           "ca": "tab:green", "ground_truth": "black"}
LABEL_COLOURS = ("tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")   # checkpoints named LABEL=FILE
#: lines of no single predictor (a sweep's ``predictor = "none"`` runs, a value listing several): colours the
#: palette never gives, drawn with hollow markers, so that none is read as a labelled checkpoint's line
GROUP_COLOURS = ("teal", "navy", "goldenrod", "lime", "magenta")
HATCHES = ("", "//", "xx", "oo", "..", "\\\\")   # bars of one predictor in several settings: one hatch per setting


def palette(names: Iterable[str]) -> dict[str, str]:
    """Colour per predictor: fixed for the built-in names, the next free one for each labelled checkpoint
    (matplotlib's own cycle starts with constant velocity's blue, and repeats after ten series)."""
    names = list(dict.fromkeys(names))
    labelled = [n for n in names if n not in COLOURS]
    return {**{n: COLOURS[n] for n in names if n in COLOURS},
            **{n: LABEL_COLOURS[i % len(LABEL_COLOURS)] for i, n in enumerate(labelled)}}


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save a figure as PNG atomically and close it (every figure of the project goes through here)."""
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight"))
    finally:
        plt.close(fig)


def loss_curves(histories: dict[str, list[dict]], path: str | Path) -> Path:
    """One panel per run (e.g. pretrain, finetune): train and validation loss per epoch."""
    runs = {k: h for k, h in histories.items() if h}
    fig, axes = plt.subplots(1, max(len(runs), 1), figsize=(5 * max(len(runs), 1), 3.6), squeeze=False)
    for ax, (name, h) in zip(axes[0], runs.items()):
        ep = [r["epoch"] for r in h]
        ax.plot(ep, [r["train_total"] for r in h], "o-", label="train")
        ax.plot(ep, [r["val_total"] for r in h], "s-", label="validation")
        ax.set_title(name)
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))   # one epoch: no 0.98 tick
        ttc = any("train_ttc" in r or "val_ttc" in r for r in h)   # trained with --lambda-ttc > 0
        ax.set_ylabel("loss (NLL + 0.5·ADE + λ₂·TTC penalty)" if ttc else "loss (NLL + 0.5·ADE)")
        ax.grid(alpha=0.3)
        ax.legend()
    return save_figure(fig, path)


def _bars(ax, groups: list[str], series: dict[str, list[float]], ylabel: str,
          styles: dict[str, tuple[str, str]]) -> None:
    """Grouped bars; ``styles[label]`` = (colour, hatch) of each series."""
    k = max(len(series), 1)
    width = 0.8 / k
    for s, (name, vals) in enumerate(series.items()):
        xs = [g + (s - (k - 1) / 2) * width for g in range(len(groups))]
        missing = [v is None or math.isnan(v) for v in vals]   # no samples: "n/a", not a bar of height 0
        colour, hatch = styles[name]
        ax.bar(xs, [math.nan if m else v for v, m in zip(vals, missing)], width, label=name, color=colour,
               hatch=hatch, edgecolor="white" if hatch else colour, linewidth=0)
        for x, m in zip(xs, missing):
            if m:
                ax.text(x, 0, "n/a", ha="center", va="bottom", rotation=90, fontsize=7, color="0.4")
    ax.set_xticks(range(len(groups)), groups)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def ade_fde_by_horizon(results: dict[str, dict], path: str | Path) -> Path:
    """``results[setting]["predictors"][name]["metrics"][h]`` → ADE and FDE bars per horizon;
    one bar per (setting, predictor): the predictor's colour, the setting's hatch. The title names each
    setting (its data and split) and its sample count, as the closed loop's figures name their run."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")   # the title clears the panels'
    colours = palette(name for res in results.values() for name in res["predictors"])
    styles = {f"{setting}: {name}": (colours[name], HATCHES[i % len(HATCHES)])
              for i, (setting, res) in enumerate(results.items()) for name in res["predictors"]}
    for ax, metric in zip(axes, ("ade", "fde")):
        series = {}
        for setting, res in results.items():
            for name, pr in res["predictors"].items():
                series[f"{setting}: {name}"] = [pr["metrics"][h][metric] for h in HORIZONS]
        _bars(ax, list(HORIZONS), series, f"{metric.upper()} (m)", styles)
        ax.set_title(metric.upper())
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    counts = [f"{setting}: {_samples(res)}" for setting, res in results.items()]
    fig.suptitle("Offline displacement error by horizon" + (f" — {counts[0]}" if len(counts) == 1 else
                                                            "\n" + "\n".join(counts)), fontsize=10)
    return save_figure(fig, path)


def _samples(res: dict) -> str:
    """A setting's sample count: its samples with a full 5 s future (every predictor is scored on the same
    samples) and its scenes; a partial evaluation says so."""
    first = next(iter(res["predictors"].values()), None)
    parts = [f"n at 5 s = {first['metrics']['5s']['n'] if first else 0}"]
    if "n_scenes" in res:
        parts.append(f"{res['n_scenes']} scenes")
    return ", ".join(parts) + (" (PARTIAL)" if res.get("partial") else "")


def ssm_rates(result: dict, path: str | Path, title: str = "") -> Path:
    """Per SSM kind: rate per horizon for every predictor and the ground truth (one setting)."""
    kinds = list(SSM_LABELS)
    # constrained: no y label over the panel to its left, no title over the panels' titles
    fig, axes = plt.subplots(1, len(kinds), figsize=(4.2 * len(kinds), 3.6), layout="constrained")
    colours = palette(["ground_truth", *result["predictors"]])
    styles = {"ground truth": (colours["ground_truth"], ""), **{n: (colours[n], "") for n in result["predictors"]}}
    for ax, kind in zip(axes, kinds):
        series = {"ground truth": [100 * result["ground_truth_ssm"][h][kind] for h in HORIZONS]}
        for name, pr in result["predictors"].items():
            series[name] = [100 * pr["ssm"][h][kind] for h in HORIZONS]
        _bars(ax, list(HORIZONS), series, "% of target samples", styles)
        ax.set_title(SSM_LABELS[kind])
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)
