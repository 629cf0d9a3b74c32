"""``python -m lagat.compare [LABEL=]DIR [[LABEL=]DIR ...] [--out FILE]``: one table over several evaluation outputs.

Why: the paired intervals of one ``results.json`` cover the test samples, not training randomness; runs that
differ only in the training seed (``lagat.reproduce --seed N``) show how far a ranking of models survives it.
Per setting and horizon: each predictor's ADE in every run with the mean and range, and LA-GAT's (the first
predictor's) paired ADE difference to each other predictor per run, with its interval.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from lagat.atomic import WriteError, atomic_write_text, read_json
from lagat.bootstrap import format_interval
from lagat.cli_checks import write_failed
from lagat.schema import HORIZON_NAMES, HORIZON_STEPS, PRETTY


def load_results(dirs: list[str | Path]) -> dict[str, dict]:
    """``{run label: results.json payload}``; a missing or partial result is a clear error.

    A ``LABEL=DIR`` argument names its column ``LABEL`` (the label ends at the first ``=``, so DIR may hold one);
    a bare ``DIR`` (also one whose name holds ``=``, if it is a folder) is labelled by its folder name and seed.
    """
    out = {}
    folders: dict[Path, str] = {}       # each folder's real path → the argument: one given twice would count twice
    for spec in dirs:
        s = str(spec)
        given, _, d = s.partition("=") if "=" in s and not Path(s).is_dir() else ("", "", s)
        d = Path(d)
        path = d / "results.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no results.json (an output of lagat.evaluate / lagat.reproduce)")
        if d.resolve() in folders:
            raise ValueError(f"{s}: given twice (also as {folders[d.resolve()]}); its run would count twice in the "
                             f"mean and range")
        folders[d.resolve()] = s
        data = read_json(path)
        if data.get("partial"):
            raise ValueError(f"{path}: partial results (interrupted run) cannot be compared")
        seed = data.get("summary", {}).get("seed")
        label = given or (f"{d.name} (seed {seed})" if seed is not None else d.name)
        if given and given in out:
            raise ValueError(f"label {given!r} is given twice")
        out[str(d) if label in out else label] = data       # two folders of one name keep apart
    return out


HORIZONS = tuple(HORIZON_NAMES[t] for t in HORIZON_STEPS)     # 1s, 3s, 5s


def _finite(v: float | None) -> bool:
    return v is not None and math.isfinite(v)


def _metre(v: float | None) -> str:
    """A cell in metres; ``—`` where a horizon had no samples (its ADE NaN), as in results.md (it read ``nan``)."""
    return f"{v:.3f}" if _finite(v) else "—"


def comparison_markdown(runs: dict[str, dict]) -> str:
    """ADE per predictor per run (mean, range) and the first predictor's paired differences per run."""
    labels = list(runs)
    first = runs[labels[0]]["settings"]
    lines = ["# Comparison over runs", "", "Runs: " + ", ".join(f"`{k}`" for k in labels), ""]
    for setting in first:
        missing = [k for k in labels if setting not in runs[k]["settings"]]
        if missing:
            raise ValueError(f"setting {setting!r} is missing from {missing}")
        names = list(first[setting]["predictors"])
        other = [k for k in labels if list(runs[k]["settings"][setting]["predictors"]) != names]
        if other:
            raise ValueError(f"{setting!r}: runs {other} have other predictors than {names}")
        n = [runs[k]["settings"][setting]["predictors"][names[0]]["metrics"]["5s"]["n"] for k in labels]
        same = "equal in every run" if len(set(n)) == 1 else (
            "**they differ between runs** (e.g. another split seed): differences between runs then mix data and "
            "training")
        lines += [f"## {setting}", "", f"Samples with a full 5 s future: {', '.join(map(str, n))} — {same}.", "",
                  "ADE (m) per run, mean and range:", "",
                  "| Horizon | Predictor | " + " | ".join(labels) + " | mean | range |",
                  "|---|---|" + "---|" * (len(labels) + 2)]
        for h in HORIZONS:
            for name in names:
                v = [runs[k]["settings"][setting]["predictors"][name]["metrics"][h]["ade"] for k in labels]
                known = all(_finite(x) for x in v)
                lines.append(f"| {h} | {PRETTY.get(name, name)} | " + " | ".join(map(_metre, v))
                             + f" | {_metre(sum(v) / len(v) if known else None)} | "
                             + f"{_metre(max(v) - min(v) if known else None)} |")
        paired = [runs[k]["settings"][setting].get("paired") or {} for k in labels]
        # per horizon: one without samples (n = 0 at 5 s) has no pairs, and dropped the other horizons' rows too
        paired_h = [h for h in HORIZONS if all(p.get(h, {}).get("ade", {}).get("versus") for p in paired)]
        if paired_h:
            ref = paired[0][paired_h[0]]["ade"]["reference"]
            lines += ["", f"{PRETTY.get(ref, ref)} − other, ADE (m), 95 % vehicle-bootstrap interval per run:", "",
                      "| Horizon | versus | " + " | ".join(labels) + " |", "|---|---|" + "---|" * len(labels)]
            for h in paired_h:
                for name in paired[0][h]["ade"]["versus"]:
                    vs = [p[h]["ade"]["versus"][name] for p in paired]
                    cells = [format_interval(v["diff"], v["diff_ci"]) for v in vs]
                    lines.append(f"| {h} | {PRETTY.get(name, name)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it."""
    ap = argparse.ArgumentParser(prog="python -m lagat.compare", description=__doc__.split("\n")[0])
    ap.add_argument("dirs", nargs="+", help="folders holding a results.json each, optionally LABEL=DIR")
    ap.add_argument("--out", type=Path, default=None, help="write the Markdown here (default: print only)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        md = comparison_markdown(load_results(a.dirs))
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if a.out:
        try:
            atomic_write_text(a.out, md + "\n")
        except WriteError as exc:       # a full disk, an --out under a file: one line naming it, not a traceback
            return write_failed(exc)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
