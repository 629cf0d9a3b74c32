"""Pool several closed-loop runs (e.g. simulation seeds): ``python -m sim_bridge.pool RUN [RUN ...]``.

One run has few device conflicts (10–70 on sqm_w2 at the default calibration), so most of its F1 differences
between predictors have intervals that reach 0, and its ADE differences between close predictors can go
either way from seed to seed. Runs of other simulation seeds (or sites) are independent samples of the same
question; pooling them is what the README means by "a study of conflicts should pool seeds". Pooled ADE /
FDE and precision / recall / F1 are over every sample / (tick, pair) instance of every run; the paired
differences resample whole vehicles as one run's ``prediction_paired`` and ``paired_f1`` do, stratified by
run (each run's vehicles are drawn from that run, so every resample keeps each run's vehicle count: the runs
are independent experiments of fixed size; a vehicle id in two runs is two vehicles; the strata in scenario and
seed order, ``strata``, whatever the order the runs are given in), so pooling one run gives that run's own figures.

Input: run folders (``metrics.json`` and the files ``prediction_vehicles.parquet``, ``conflict_pairs.parquet``
and ``conflict_leads.parquet`` the closed loop writes; with ``ssm_pairs_ours.csv`` / ``ssm_pairs_device.csv``
in every run, the SSM agreement is pooled too), or folders holding run folders one level down (a
sweep's).
Refused, with the folder named: a folder that is not such a run, a run that scored no prediction (too short for a
tick with a full history and its future), a partial run (unless ``--allow-partial``),
runs whose SSM thresholds or scoring tick spacing differ, and two runs of the same traffic (``config.json``
equal but for its duration, warm-up and the scenario file's path: a copy, a command run twice, a shorter run of the
same seed or one with another warm-up — its vehicles would count twice). Predictors compared: those of the first run present in
every run; the reference is the first run's first predictor, or ``--reference NAME`` (so one run with
several predictors can be read paired against any of them); the others are listed as dropped. The median
lead time is over the detected device conflicts of all runs (``conflict_leads.parquet``), and the paired lead
difference over the conflicts both predictors detected in any run (``paired_leads``). ``--out DIR``
writes ``pooled.md``, ``provenance.json`` (the files read, with each run's own provenance), a run's by-horizon
and lead-time figures (``--no-plots``: none) and last ``pooled.json`` (``write_pooled``).
"""
from __future__ import annotations

import argparse
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from lagat.atomic import OutputFolderError, WriteError, atomic_write_text, marked_outputs, read_json, writable_folder
from lagat.cli_checks import interrupted, say, signal_of, stop_signals_interrupt, write_failed
from lagat.bootstrap import GROUP_BITS, ClusterTotals, cluster_keys, paired_bootstrap, paired_markdown
from lagat.provenance import provenance
from lagat.schema import HORIZON_NAMES, HORIZON_STEPS
from sim_bridge import run_folder as rf
from sim_bridge.conflict_prediction import (GROUND_TRUTH, LEAD_COLUMNS, PAIR_COLUMNS, conflict_table_lines,
                                            fmt_cell, median_lead, paired_from_pairs, paired_leads, paired_section,
                                            precision_recall_f1, scored_predictors, spacing_phrase)
from sim_bridge.ssm_agreement import agreement, agreement_lines

HORIZONS = [HORIZON_NAMES[h] for h in HORIZON_STEPS]
SSM_COLUMNS = ("a", "b", "min_ttc", "cls")      # what ssm_agreement.agreement reads of a pair table


class PoolError(ValueError):
    """Runs that cannot be pooled; the message names the folder and why."""


@dataclass(frozen=True)
class ScoredRun:
    """What pooling needs of one closed-loop run folder."""
    path: Path
    scenario: str
    seed: int
    partial: bool
    section: dict             # metrics.json's conflict_prediction
    pairs: pd.DataFrame       # conflict_pairs.parquet
    leads: pd.DataFrame       # conflict_leads.parquet
    vehicles: pd.DataFrame    # prediction_vehicles.parquet
    ssm_pairs: tuple[pd.DataFrame, pd.DataFrame] | None   # ssm_pairs_ours / _device.csv (None: not written)
    simulation: str           # config.json but duration and file path: equal for runs of the same traffic
    teleport_breaks: int | None = None   # ssm_agreement.tracks_broken_at_teleports (None: a run made before it)
    checkpoints: dict[str, str | None] | None = None   # predictor → its checkpoint's sha256 (provenance.json)

    @property
    def predictors(self) -> list[str]:
        return scored_predictors(self.section)


def run_folders(paths: list[Path]) -> list[Path]:
    """Each path itself if it is a run folder, else its direct subfolders that are (sorted), e.g. a sweep's; a
    subfolder with a run's files but no metrics.json (a sweep's run that failed, a run killed) is a ``note:`` line,
    as it is not pooled: the pool of a sweep had dropped it without a word."""
    out = []
    for p in map(Path, paths):
        if (p / rf.METRICS_JSON).is_file():
            out.append(p)
            continue
        if not p.exists():
            raise PoolError(f"{p}: no such folder" + (" (a shell pattern that matched nothing)"
                                                      if any(c in p.name for c in "*?[") else ""))
        subfolders = sorted(d for d in p.iterdir() if d.is_dir()) if p.is_dir() else []
        inner = [d for d in subfolders if (d / rf.METRICS_JSON).is_file()]
        if not inner:
            raise PoolError(f"{p}: not a run folder (no {rf.METRICS_JSON}) and holds none")
        for d in subfolders:
            if d not in inner and any((d / name).exists() for name in (*rf.RUN_OUTPUTS, rf.SWEEP_LOG)):
                say(f"note: {d}: not pooled, no {rf.METRICS_JSON} (a run that did not finish: failed or killed)",
                    file=sys.stderr)
        out += inner
    return out


def load_run(path: Path) -> ScoredRun:
    metrics = read_json(path / rf.METRICS_JSON, PoolError)
    section = metrics.get("conflict_prediction")
    if not section:
        raise PoolError(f"{path}: {rf.METRICS_JSON} has no conflict_prediction: {_unscored_reason(path, metrics)}")
    missing = _missing_counts(section)
    if missing:
        raise PoolError(f"{path / rf.METRICS_JSON}: conflict_prediction lacks {', '.join(missing)} (a damaged file: "
                        f"every run writes them)")
    pairs = _table(path / rf.CONFLICT_PAIRS, PAIR_COLUMNS, ("a", "b"))
    leads = _table(path / rf.CONFLICT_LEADS, LEAD_COLUMNS, ("a", "b"))
    ours, device = path / rf.SSM_PAIRS_OURS, path / rf.SSM_PAIRS_DEVICE
    ssm_pairs = ((_csv(ours, SSM_COLUMNS), _csv(device, (*SSM_COLUMNS, "type_cls")))
                 if ours.is_file() and device.is_file() else None)
    vehicles = _table(path / rf.PREDICTION_VEHICLES, rf.VEHICLE_COLUMNS, ("vehicle",))
    if vehicles.empty:          # else refused below as a run without its reference predictor
        raise PoolError(f"{path}: no prediction was scored ({rf.PREDICTION_VEHICLES} holds no sample): "
                        f"{_unsampled_reason(metrics)}")
    # the same scenario and seed give the same traffic whatever the duration (a shorter run is a prefix), the
    # warm-up (it only moves the measured window over that traffic: the windows of two warm-ups share vehicles)
    # and wherever the scenario file lies (its path differs between checkouts)
    traffic = {k: v for k, v in read_json(path / rf.CONFIG_JSON, PoolError).items()
               if k not in ("duration_s", "warmup_s", *rf.NON_SIMULATION_KEYS)}
    simulation = json.dumps(traffic, sort_keys=True)
    return ScoredRun(path=path, scenario=str(metrics.get("scenario")), seed=int(metrics.get("seed", -1)),
                     partial=bool(metrics.get("partial")) or bool(section.get("partial")), section=section,
                     pairs=pairs, leads=leads, vehicles=vehicles, ssm_pairs=ssm_pairs, simulation=simulation,
                     teleport_breaks=(metrics.get("ssm_agreement") or {}).get("tracks_broken_at_teleports"),
                     checkpoints=_checkpoint_digests(path))


def _missing_counts(section: dict) -> list[str]:
    """The counts of a run's ``conflict_prediction`` that ``pool_conflicts`` adds up and ``section`` lacks (a
    KeyError traceback, naming no file); every closed loop has written them."""
    missing = [k for k in ("ticks", "device_conflicts") if k not in section]
    return missing + [f"{name}.{h}.{k}" for name in scored_predictors(section) for h in HORIZONS
                      for k in ("device_conflicts_in_scope", "device_conflicts_detected")
                      if k not in (section[name].get(h) or {})]


def _checkpoint_digests(path: Path) -> dict[str, str | None] | None:
    """Each predictor's checkpoint sha256 as the run's provenance.json recorded it (None: a baseline); None
    when the run has none. A damaged one is refused: read as none, it would skip the check that a predictor name
    is one checkpoint in every run."""
    file = path / rf.PROVENANCE_JSON
    if not file.is_file():
        return None
    inputs = read_json(file, PoolError).get("inputs") or {}
    return {k.split(".", 1)[1]: (v or {}).get("sha256") for k, v in inputs.items() if k.startswith("checkpoint.")}


def _unscored_reason(path: Path, metrics: dict) -> str:
    """Why a run folder has no conflict prediction to pool, as far as its files tell."""
    if "closed_loop" not in metrics:
        return "no predictor ran (a run with --no-predict)"
    if (metrics.get("sumo_ssm") or {}).get("device") == "off":
        return "the run was made without the SSM device"
    if (metrics.get("sim") or {}).get("vehicles_inserted") == 0:
        return "no vehicle was inserted, so the SSM device logged nothing to score against"
    if metrics.get("observer_errors"):
        return "the closed loop failed at the end: " + "; ".join(metrics["observer_errors"])
    if not (path / rf.SSM_XML).is_file():
        return f"the SSM device wrote no {rf.SSM_XML}"
    return "its closed loop did not score conflicts"


def _unsampled_reason(metrics: dict) -> str:
    """Why a run scored no sample, from its closed loop's counts and coverage notes (a run too short)."""
    cl = metrics.get("closed_loop") or {}
    counts = f"{cl.get('ticks', 0)} prediction tick(s), {cl.get('ticks_scored', 0)} scored"
    return "; ".join([counts, *(cl.get("notes") or ())])


def _csv(file: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    """One of a run's SSM pair tables (``ssm_agreement.agreement`` reads ``columns``); empty when no pair. A run
    writes whole lines, so one that does not end in a line break was cut short: its last row would be pooled with
    cells lost (NaN, or a number cut to fewer digits)."""
    data = file.read_bytes()
    if not data.endswith(b"\n"):
        raise PoolError(f"{file}: cut short ({'empty' if not data else 'no line break at its end'}; a run writes "
                        f"whole lines)")
    try:
        df = pd.read_csv(io.BytesIO(data))
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise PoolError(f"{file}: not a readable CSV file ({exc})") from exc
    except pd.errors.EmptyDataError:
        df = pd.DataFrame()
    if len(df):
        missing = [c for c in columns if c not in df.columns]
        if missing:
            raise PoolError(f"{file}: missing column(s) {', '.join(missing)}")
    return df


def _table(file: Path, columns: tuple[str, ...], ids: tuple[str, ...]) -> pd.DataFrame:
    """A run's parquet table with ``columns``; its vehicle ``ids`` must fit a pooled key (``cluster_keys``)."""
    if not file.is_file():
        raise PoolError(f"{file}: missing (the run predates this file; run it again with the command in its "
                        f"provenance.json)")
    df = rf.read_parquet(file, PoolError)
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise PoolError(f"{file}: missing column(s) {', '.join(missing)}")
    for c in ids:
        bad = df.index[(df[c] < 0) | (df[c] >= 1 << GROUP_BITS)]
        if len(bad):
            raise PoolError(f"{file}: row {bad[0]}, column {c}: vehicle id {df[c][bad[0]]} outside 0 … 2³² − 1")
    return df


def check_poolable(runs: list[ScoredRun], allow_partial: bool = False, reference: str | None = None) -> str:
    """The reference predictor, once the runs are found poolable (else PoolError)."""
    if not runs:
        raise PoolError("no runs to pool")
    seen: dict[str, Path] = {}
    first = runs[0].section
    for r in runs:
        if r.partial and not allow_partial:
            raise PoolError(f"{r.path}: partial run (interrupted); pass --allow-partial to pool it anyway")
        if r.simulation in seen:
            raise PoolError(f"{seen[r.simulation]} and {r.path}: the same traffic (scenario, seed and demand in "
                            f"{rf.CONFIG_JSON}); its vehicles would count twice")
        seen[r.simulation] = r.path
        for name, digest in (r.checkpoints or {}).items():
            other = next((o for o in runs if o.checkpoints and o.checkpoints.get(name, digest) != digest), None)
            if other is not None:                   # two models pooled under one name
                raise PoolError(f"predictor {name!r} is checkpoint {str(digest)[:12]} in {r.path} but "
                                f"{str(other.checkpoints[name])[:12]} in {other.path}: pool runs of one model per name")
        for key in ("ttc_threshold_s", "drac_threshold_mps2", "every_steps", "time_of_device_conflict"):
            if r.section.get(key) != first.get(key):
                raise PoolError(f"{r.path}: conflict_prediction.{key} = {r.section.get(key)!r}, but "
                                f"{runs[0].path} has {first.get(key)!r}")
    ref = reference or runs[0].predictors[0]
    missing = [str(r.path) for r in runs if ref not in r.predictors or ref not in set(r.vehicles["predictor"])]
    if missing or ref == GROUND_TRUTH:
        raise PoolError(f"the reference predictor {ref!r} is not in {', '.join(missing) or 'any run as a predictor'}")
    return ref


def pool(runs: list[ScoredRun], allow_partial: bool = False, reference: str | None = None) -> dict:
    """``runs``, ``prediction`` / ``prediction_paired`` (``pool_prediction``) and ``conflict_prediction``
    (``pool_conflicts``), shaped as in a run's metrics.json."""
    ref = check_poolable(runs, allow_partial, reference)
    return {"runs": [{"path": str(r.path), "scenario": r.scenario, "seed": r.seed, "partial": r.partial,
                      "device_conflicts": r.section["device_conflicts"]} for r in runs],
            "partial": any(r.partial for r in runs), **pool_prediction(runs, ref),
            "ssm_agreement": pool_agreement(runs), "conflict_prediction": pool_conflicts(runs, ref)}


def strata(runs: list[ScoredRun]) -> list[tuple[int, ScoredRun]]:
    """(stratum, run) in one fixed order, scenario then seed then the rest of the run's traffic, whatever order
    the runs were given in: the stratum is part of each vehicle's key, and the keys order the bootstrap's draws,
    so ``pool B A`` gave other intervals than ``pool A B`` (and a sweep's folder, listed seed1, seed10, seed2,
    other ones than its runs named in seed order)."""
    return list(enumerate(sorted(runs, key=lambda r: (r.scenario, r.seed, r.simulation))))


def pool_prediction(runs: list[ScoredRun], reference: str) -> dict:
    """Pooled ``prediction`` (per predictor and horizon: samples, mean ADE / FDE) and ``prediction_paired``
    (the reference − each other predictor, ``paired_bootstrap`` over the vehicles of all runs, drawn within
    each run)."""
    order = [list(pd.unique(r.vehicles["predictor"])) for r in runs]
    names = _reference_first([n for n in order[0] if all(n in o for o in order)], reference)
    table = pd.concat([r.vehicles.assign(vehicle=cluster_keys(i, r.vehicles["vehicle"]))
                       for i, r in strata(runs)], ignore_index=True)
    prediction: dict = {}
    paired: dict = {}
    for h in HORIZONS:
        for m in ("ade", "fde"):
            rows = table[(table["horizon"] == h) & (table["metric"] == m)]
            totals = {}
            for name in names:
                mine = rows[rows["predictor"] == name]
                totals[name] = ClusterTotals.from_table(mine["vehicle"], mine["sum"], mine["n"])
                n = int(mine["n"].sum())
                prediction.setdefault(name, {}).setdefault(h, {"n": n})[m] = float(mine["sum"].sum()) / n if n else None
            if len(names) > 1:
                paired.setdefault(h, {})[m] = paired_bootstrap(totals, names[0], stratified=True)
    return {"prediction": prediction, "prediction_paired": paired,
            "prediction_dropped": sorted({n for o in order for n in o} - set(names))}


def pool_agreement(runs: list[ScoredRun]) -> dict | None:
    """``ssm_agreement`` over the pairs of all runs (``agreement`` on their concatenated pair tables, a pair of
    two runs kept apart); None unless every run wrote its pair tables."""
    if any(r.ssm_pairs is None for r in runs):
        return None
    tables = []
    for k in (0, 1):
        parts = [_pair_keys(r.ssm_pairs[k], i) for i, r in strata(runs) if len(r.ssm_pairs[k])]
        tables.append(pd.concat(parts, ignore_index=True) if parts else pd.DataFrame())
    sec = agreement(*tables)
    sec.update(method=f"the pair tables of {len(runs)} runs pooled (each: ssm_events on chunks of its streamed "
                      f"trajectories)", ttc_threshold_s=runs[0].section["ttc_threshold_s"],
               drac_threshold_mps2=runs[0].section["drac_threshold_mps2"],   # the runs' (check_poolable)
               tracks_broken_at_teleports=(None if any(r.teleport_breaks is None for r in runs)
                                           else sum(r.teleport_breaks for r in runs)))
    return sec


def pool_conflicts(runs: list[ScoredRun], reference: str) -> dict:
    """The pooled ``conflict_prediction`` (predictor → horizon → P / R / F1 and counts; ``paired_f1``)."""
    common = set.intersection(*(set(r.predictors) for r in runs))
    names = _reference_first([n for n in runs[0].predictors if n in common], reference)
    compared = [n for n in names if n != GROUND_TRUTH]
    table = pd.concat([_pair_keys(r.pairs, i) for i, r in strata(runs)], ignore_index=True)
    first = runs[0].section
    out: dict = {"dropped": sorted({n for r in runs for n in r.predictors} - common),
                 "ttc_threshold_s": first["ttc_threshold_s"], "drac_threshold_mps2": first["drac_threshold_mps2"],
                 "every_steps": first["every_steps"], "spacing_steps": _pooled_spacing(runs),
                 "time_of_device_conflict": first.get("time_of_device_conflict"),
                 "ticks": sum(r.section["ticks"] for r in runs),
                 "device_conflicts": sum(r.section["device_conflicts"] for r in runs),
                 # None for runs made before the count existed (pooled only with runs dated alike)
                 "device_encounters": (sum(r.section["device_encounters"] for r in runs)
                                       if all("device_encounters" in r.section for r in runs) else None)}
    paired, paired_lead = {}, {}
    for h in HORIZONS:
        rows = table[table["horizon"] == h]
        detected = []
        for name in names:
            mine = rows[rows["predictor"] == name]
            tp, fp, fn = (int(mine[c].sum()) for c in ("tp", "fp", "fn"))
            prec, rec, f1 = precision_recall_f1(tp, fp, fn)
            leads = pd.concat([_pair_keys(_detections(r, name, h), i) for i, r in strata(runs)])
            detected.append(leads)
            out.setdefault(name, {})[h] = {
                "precision": prec, "recall": rec, "f1": f1, "tp": tp, "fp": fp, "fn": fn,
                "device_conflicts_in_scope": sum(r.section[name][h]["device_conflicts_in_scope"] for r in runs),
                "device_conflicts_detected": len(leads), "median_lead_s": median_lead(leads["lead_s"])}
        sec = paired_from_pairs(rows, compared, stratified=True)
        if sec is not None:
            paired[h] = sec
        sec = paired_leads(pd.concat(detected), compared, stratified=True)
        if sec is not None:
            paired_lead[h] = sec
    if paired:
        out["paired_f1"] = paired_section(compared[0], paired, strata=len(runs))
    if paired_lead:
        out["paired_lead"] = paired_section(compared[0], paired_lead, strata=len(runs))
    return out


def _pooled_spacing(runs: list[ScoredRun]) -> list[int] | None:
    """[min, max] steps between scored ticks over the runs (None unless every run records its spacing): the runs
    share ``every_steps``, a block length, but their ``--predict-every`` may differ and so their tick spacing."""
    spans = [r.section.get("spacing_steps") for r in runs]
    if not spans or any(s is None for s in spans):
        return None
    return [min(s[0] for s in spans), max(s[1] for s in spans)]


def _pair_keys(table: pd.DataFrame, run: int) -> pd.DataFrame:
    """A run's pair table with its vehicle ids ``a`` / ``b`` made pooled keys (``cluster_keys(run, id)``)."""
    return table.assign(a=cluster_keys(run, table["a"]), b=cluster_keys(run, table["b"]))


def _detections(run: ScoredRun, name: str, horizon: str) -> pd.DataFrame:
    """One run's detected device conflicts of a predictor and horizon; as many as its metrics.json counts."""
    rows = run.leads[(run.leads["predictor"] == name) & (run.leads["horizon"] == horizon)]
    counted = run.section[name][horizon]["device_conflicts_detected"]
    if len(rows) != counted:
        raise PoolError(f"{run.path / rf.CONFLICT_LEADS}: {len(rows)} detections of {name} at {horizon}, but "
                        f"{rf.METRICS_JSON} counts {counted}")
    return rows


def _reference_first(names: list[str], reference: str) -> list[str]:
    return [reference, *(n for n in names if n != reference)]


def pooled_markdown(pooled: dict) -> str:
    n = len(pooled["runs"])
    lines = [f"# {n} closed-loop run{'s' if n != 1 else ''} pooled", "",
             "| run | scenario | seed | device conflicts |", "|---|---|---|---|"]
    lines += [f"| {r['path']}{' (partial)' if r['partial'] else ''} | {r['scenario']} | {r['seed']} | "
              f"{r['device_conflicts']} |" for r in pooled["runs"]]
    lines += ["", "## Prediction against the simulated futures", "",
              "| predictor | ADE 1s | ADE 3s | ADE 5s | FDE 1s | FDE 3s | FDE 5s | samples 5s |",
              "|---|---|---|---|---|---|---|---|"]
    for name, sec in pooled["prediction"].items():
        cells = [fmt_cell(sec[h][m], "{:.3f}") for m in ("ade", "fde") for h in HORIZONS]
        lines.append(f"| {name} | {' | '.join(cells)} | {sec[HORIZONS[-1]]['n']} |")
    lines += paired_markdown(pooled["prediction_paired"])
    lines += (agreement_lines(pooled["ssm_agreement"]) if pooled["ssm_agreement"] else
              ["", "SSM agreement not pooled: a run without its pair tables (run with the SSM agreement off)."])
    cp = pooled["conflict_prediction"]
    dropped = sorted(set(pooled["prediction_dropped"]) | set(cp["dropped"]))
    lines += ["", "## Predicted conflicts vs the SSM device", "",
              f"Device conflicts: {cp['device_conflicts']}"
              + (f" (in {cp['device_encounters']} encounters)" if cp["device_encounters"] is not None else "")
              + f"; a device conflict is {cp['time_of_device_conflict']}. Ticks scored: {cp['ticks']} "
              f"({spacing_phrase(cp)}); TTC < {cp['ttc_threshold_s']} s or DRAC > {cp['drac_threshold_mps2']} m/s². Median lead: "
              f"over the detected device conflicts of all runs."
              + (f" Not in every run, so not compared: {', '.join(dropped)}." if dropped else ""), ""]
    return "\n".join(lines + conflict_table_lines(cp)) + "\n"


def pool_provenance(runs: list[ScoredRun]) -> dict:
    """This command's provenance, the digests of the files it read, and each run's own git state and inputs."""
    files = {f"{r.path}/{name}": r.path / name for r in runs
             for name in (rf.METRICS_JSON, rf.CONFLICT_PAIRS, rf.CONFLICT_LEADS, rf.PREDICTION_VEHICLES,
                          *((rf.SSM_PAIRS_OURS, rf.SSM_PAIRS_DEVICE) if r.ssm_pairs is not None else ()))}
    own = {}
    for r in runs:
        f = r.path / rf.PROVENANCE_JSON
        rec = read_json(f, PoolError) if f.is_file() else {}
        own[str(r.path)] = {k: rec.get(k) for k in ("command", "git", "inputs")}
        files[f"{r.path}/{rf.PROVENANCE_JSON}"] = f if f.is_file() else None
    return provenance(files, runs=own)


def runs_label(runs: list[ScoredRun], partial: bool = False) -> str:
    """Which runs pooled figures show, for their titles: ``sqm_w2 seeds 1, 2, 3 pooled`` (a sweep's runs of one
    seed at several demands: ``sqm_w2 seed 1 (2 runs) pooled``)."""
    seeds: dict[str, list[int]] = {}
    for r in runs:
        seeds.setdefault(r.scenario, []).append(r.seed)
    parts = []
    for scenario, s in seeds.items():
        u = sorted(set(s))
        parts.append(f"{scenario} seed{'s' if len(u) > 1 else ''} {', '.join(map(str, u))}"
                     + (f" ({len(s)} runs)" if len(s) > len(u) else ""))
    return "; ".join(parts) + " pooled" + (" (partial)" if partial else "")


def pool_plots(pooled: dict, runs: list[ScoredRun], out: Path) -> list[Path]:
    """A run's by-horizon and lead-time figures, of the pooled runs; a failed plot is reported, never fatal."""
    from sim_bridge import loop_plots
    try:
        cp = pooled["conflict_prediction"]
        leads = pd.concat([_pair_keys(r.leads, i) for i, r in strata(runs)], ignore_index=True)
        run = runs_label(runs, pooled["partial"])
        by_horizon, pr, lead = (out / name for name in rf.PLOTS)
        return [loop_plots.prediction_by_horizon(pooled["prediction"], by_horizon, run),
                loop_plots.conflict_pr_by_horizon(cp, pr, run),
                loop_plots.conflict_leads(leads, scored_predictors(cp), lead, run)]
    except Exception as exc:   # a plot must never cost the pooled figures
        print(f"warning: pooled plots failed: {exc}", file=sys.stderr)
        return []


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim_bridge.pool", description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders, or folders of run folders (a sweep's)")
    p.add_argument("--out", type=Path, help="write pooled.json, pooled.md, provenance.json and the figures here")
    p.add_argument("--allow-partial", action="store_true", help="pool interrupted runs too (marked partial)")
    p.add_argument("--no-plots", action="store_true", help="with --out: no figures (ADE / FDE, precision / recall "
                                                          "by horizon and lead times, as a run's)")
    p.add_argument("--reference", help="the predictor compared with every other one (default: the first run's "
                                       "first); any predictor of the runs, so one run can be re-read paired otherwise")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with stop_signals_interrupt():      # a SIGTERM takes Ctrl-C's path: one line, exit 143, no temp file left
        try:
            return _main(args)
        except KeyboardInterrupt as exc:
            return interrupted("the pooling did not finish" + (f"; {args.out} may hold only some of its files"
                                                               if args.out else ""), signal_of(exc))
        except WriteError as exc:           # a full disk: no pooled.json is left there (write_pooled)
            return write_failed(exc)


def _main(args: argparse.Namespace) -> int:
    """``main``'s body: read and check the runs, pool, write."""
    try:
        runs = [load_run(p) for p in run_folders(args.runs)]
        check_poolable(runs, args.allow_partial, args.reference)  # first: a refused pool leaves no new --out
        if args.out:                        # before the pooling, whose results it is to hold
            writable_folder(args.out)
        pooled = pool(runs, args.allow_partial, args.reference)
        prov = pool_provenance(runs) if args.out else None     # read before anything is written
    except (PoolError, OutputFolderError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = pooled_markdown(pooled)
    if args.out:
        write_pooled(args.out, pooled, text, prov, runs if not args.no_plots else None)
    print(text, end="")
    return 0


def write_pooled(out: Path, pooled: dict, text: str, prov: dict, runs: list[ScoredRun] | None) -> None:
    """pooled.md, provenance.json, the figures (of ``runs``; None: none) and last pooled.json into ``out``.

    pooled.json marks a whole pool, as results.json an evaluation (``lagat.atomic.marked_outputs``); the earlier
    pool's figures are removed first too, so that a figure that is not drawn (``--no-plots``, a failed plot) leaves
    none of another pool's."""
    with marked_outputs(out, "pooled.json", stale=rf.PLOTS):
        atomic_write_text(out / "pooled.md", text)
        rf.write_json(out / rf.PROVENANCE_JSON, prov)
        if runs is not None:
            pool_plots(pooled, runs, out)
        rf.write_json(out / "pooled.json", pooled)


if __name__ == "__main__":
    raise SystemExit(main())
