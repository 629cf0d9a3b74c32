"""Sweep files (``scenarios/sweeps/*.toml``): the grid of runs they name, refused at load where a run would be.

A ``[grid]`` of scenarios, seeds, demand scales, predictors and driver parameters is the product of its axes,
one ``RunSpec`` per point; each knows its folder name (``run_id``, stable, so a re-run resumes) and its
``sim_bridge.run`` command. Every value is checked by the runs' own checks (scenario loading, ``with_overrides``,
``predictor_spec``), so a bad value names its key at load, not as failed rows after the other points ran.
``sim_bridge.sweep`` launches and tabulates the runs.
"""
from __future__ import annotations

import argparse
import hashlib
import itertools
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from sim_bridge.scenario import (ScenarioConfig, ScenarioError, beside, folder_name_problem, load_scenario,
                                 read_toml)

SPEC_KEYS = {"sweep", "grid"}
SWEEP_KEYS = {"name", "duration", "base_seed", "extra_args"}
GRID_KEYS = {"scenario", "demand_scale", "seed", "predictor", "driver"}
# the run flags a sweep sets itself (and --set, grid.driver), and the key that sets each: in extra_args (added after
# them) one won, silently: every run wrote into one --out outside the sweep folder, or ran --seed 9 in folders
# named seed1, seed2
SWEEP_FLAGS = {"out": "the sweep (--out)", "scenario": "grid.scenario", "net": "grid.scenario (a scenario TOML)",
               "routes": "grid.scenario (a scenario TOML)", "seed": "grid.seed", "demand_scale": "grid.demand_scale",
               "predictors": "grid.predictor", "no_predict": 'grid.predictor "none"', "duration": "sweep.duration"}


class SweepSpecError(ValueError):
    """The sweep spec is malformed; the message names the file and key."""


@dataclass(frozen=True)
class RunSpec:
    """One point of the grid: everything needed to launch and name one run."""

    scenario: str
    seed: int
    demand_scale: float = 1.0
    predictor: str = "none"
    driver: tuple[tuple[str, float], ...] = ()
    duration: float | None = None
    extra_args: tuple[str, ...] = ()

    @property
    def run_id(self) -> str:
        """Readable and stable: the same grid point always maps to the same folder (enables resume)."""
        parts = [scenario_tag(self.scenario), f"ds{self.demand_scale:g}", f"seed{self.seed}",
                 f"p-{predictor_tag(self.predictor)}"]
        if self.driver:
            digest = hashlib.sha1(repr(self.driver).encode()).hexdigest()[:6]
            parts.append("drv-" + "-".join(f"{k.split('.')[-1]}{v:g}" for k, v in self.driver) + f"-{digest}")
        return "__".join(parts)

    def command(self, out_dir: Path) -> list[str]:
        """The ``sim_bridge.run`` command line of this run."""
        cmd = [sys.executable, "-m", "sim_bridge.run", "--scenario", self.scenario, "--seed", str(self.seed),
               "--out", str(out_dir), "--demand-scale", _exact(self.demand_scale)]
        if self.duration is not None:
            cmd += ["--duration", _exact(self.duration)]
        if self.predictor == "none":
            cmd += ["--no-predict"]
        else:   # runs already fill the cores in parallel: a prediction worker per run would only compete
            cmd += ["--predictors", self.predictor, "--pipeline", "off"]
        for key, value in self.driver:
            cmd += ["--set", f"{key}={_exact(value)}"]
        return cmd + list(self.extra_args)


def _exact(value: float) -> str:
    """A number for a command line: short where that is exact (``1``, ``0.5``), else every digit."""
    short = f"{value:g}"
    return short if float(short) == value else repr(float(value))


def scenario_tag(scenario: str) -> str:
    """The ``--scenario`` value as a folder name: a scenario name as it is; a path to a .toml as its stem and a
    digest of the path, since the path itself would put the run folder outside the sweep folder (an absolute
    one) or nest folders, and two files of one stem stay apart."""
    if "/" not in scenario and "\\" not in scenario and not scenario.endswith(".toml"):
        return scenario
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(scenario).stem)
    return f"{stem}-{hashlib.sha1(scenario.encode()).hexdigest()[:6]}"


def predictor_tag(predictor: str) -> str:
    """The ``--predictors`` value as a folder name: labels joined by ``+`` (SUMO splits its file options at
    commas, so ``p-lagat,cv/routes.rou.xml`` would name two files), and a digest where a checkpoint path is
    named (its slashes would nest folders; two checkpoints under one label stay apart)."""
    items = predictor.split(",")
    tag = "+".join(re.sub(r"[^A-Za-z0-9_.-]", "_", item.split("=", 1)[0]) for item in items)
    if any("=" in item or "/" in item for item in items):
        tag += "-" + hashlib.sha1(predictor.encode()).hexdigest()[:6]
    return tag


@dataclass
class SweepSpec:
    """A parsed sweep file."""

    name: str
    runs: list[RunSpec] = field(default_factory=list)


def _as_list(value: object, path: Path, key: str, kind: type) -> list:
    values = value if isinstance(value, list) else [value]
    for v in values:
        ok = isinstance(v, kind) or (kind is float and isinstance(v, int) and not isinstance(v, bool))
        if not ok or isinstance(v, bool):
            raise SweepSpecError(f"{path}: key {key!r}: value {v!r} is not a {kind.__name__}")
    return [kind(v) for v in values]


def _check_extra_args(extra: tuple[str, ...], predictors: list[str], path: Path) -> argparse.Namespace:
    """``extra_args`` as the runs read them; refused where a run would refuse them: a value the run refuses, or
    beside a ``predictor = "none"`` point (run with ``--no-predict``) a flag that acts only on prediction; found at
    load, not as failed rows after the other points ran. A flag the sweep sets itself (``SWEEP_FLAGS``) too, and
    ``--gui`` (a window per run: a sweep is a batch)."""
    from sim_bridge.run import read_partial_command
    try:
        own = read_partial_command(extra, tuple(SWEEP_FLAGS))[1]
        args, flags = read_partial_command(extra)
    except argparse.ArgumentError as exc:
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': {exc}") from None
    if args.set:                    # an appending flag: given where its list is not empty
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': --set is set by grid.driver for each run; give it there")
    if own:
        key = SWEEP_FLAGS[own[0].removeprefix("--").replace("-", "_")]
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': {own[0]} is set by {key} for each run; give it there")
    if args.backend == "gui":       # with DISPLAY unset, every run failed alike, as rows after the others started
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': --gui opens a sumo-gui window per run, --workers of "
                             "them at once; sweep with --traci (the same numbers), watch one run with "
                             "python -m sim_bridge.run --gui")
    if flags and "none" in predictors:
        verb = "act" if len(flags) > 1 else "acts"
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': {', '.join(flags)} {verb} only with prediction on, "
                             "and grid.predictor holds \"none\" (run with --no-predict); drop it or the \"none\" point")
    return args


def _scenario_beside(scenario: str, path: Path) -> str:
    """A ``grid.scenario`` path taken from the sweep file's folder, as a scenario file's ``net`` / ``routes_file``
    are from its own (it was taken from the working directory only: a spec and its scenario files unpacked
    together were refused, or another file of that name was run); a name of ``scenarios/`` as it is."""
    if scenario_tag(scenario) == scenario:          # a name, not a path
        return scenario
    return beside(path, scenario) or scenario       # not found: load_scenario names it


def _checkpoints_beside(predictor: str, path: Path) -> str:
    """A ``grid.predictor`` list with each ``LABEL=FILE`` checkpoint taken from the sweep file's folder first, as
    ``grid.scenario`` (``extra_args`` is a command line: its ``--checkpoint`` is read as the run reads it)."""
    items = []
    for item in predictor.split(","):
        label, given, value = item.partition("=")
        items.append(f"{label}={beside(path, value) or value}" if given else item)
    return ",".join(items)


def _check_scenarios(scenarios: list[str], path: Path) -> dict[str, ScenarioConfig]:
    """Each ``grid.scenario`` value loaded as its runs load it (an unknown name lists the valid ones, as
    ``--scenario`` does; a malformed file names its key): found at load, not as failed rows after the other
    points ran."""
    configs = {}
    for scenario in scenarios:
        try:
            configs[scenario] = load_scenario(scenario)
        except ScenarioError as exc:
            raise SweepSpecError(f"{path}: key 'grid.scenario': {exc}") from None
    return configs


def _check_settings(configs: dict[str, ScenarioConfig], duration: float | None, warmup: float | None,
                    seeds: list[int], seed_key: str, scales: list[float], drivers: list[tuple[str, float]],
                    path: Path) -> None:
    """Refuse a duration, warm-up (``extra_args``), seed, demand scale or driver value that a run would refuse, by
    the runs' own checks (``ScenarioConfig.with_overrides``, ``with_demand_scale``, ``with_vtype_params``) on each
    scenario, naming the key: ``duration = -5`` or ``seed = [-1]`` loaded, and every run failed on its own."""
    for config in configs.values():
        _refuse_as(path, "sweep.duration", lambda: config.with_overrides(duration_s=duration))
        _refuse_as(path, "sweep.extra_args", lambda: config.with_overrides(warmup_s=warmup))
        for seed in seeds:
            _refuse_as(path, seed_key, lambda: config.with_overrides(seed=seed))
        for scale in scales:
            _refuse_as(path, "grid.demand_scale", lambda: config.with_demand_scale(scale))
        for key, value in drivers:
            _refuse_as(path, f"grid.driver.{key}", lambda: config.with_vtype_params({key: value}))


def _refuse_as(path: Path, key: str, check: Callable[[], object]) -> None:
    """``check()``; its ScenarioError as the SweepSpecError of ``key``."""
    try:
        check()
    except ScenarioError as exc:
        raise SweepSpecError(f"{path}: key {key!r}: {exc}") from None


def _check_predictors(predictors: list[str], scenarios: dict[str, ScenarioConfig], given: str | None, path: Path,
                      find_modules: bool) -> None:
    """Refuse a ``grid.predictor`` value that its runs would refuse (an unknown name, a missing checkpoint, a
    predictor of one's own whose module is not found) by the runs' own check (``sim_bridge.run.predictor_spec``,
    against ``given``, the ``--checkpoint`` of ``extra_args``, or else each scenario's checkpoint): found at load,
    not as failed rows after the other points ran. Nothing is loaded; ``find_modules`` False skips finding the
    modules (a Ray cluster's workers may have modules this machine lacks)."""
    from sim_bridge.run import predictor_spec
    if given and not Path(given).is_file():
        raise SweepSpecError(f"{path}: key 'sweep.extra_args': --checkpoint {given}: file not found")
    for scenario, config in scenarios.items():
        checkpoint = given or config.checkpoint
        for predictor in predictors:
            if predictor == "none":
                continue
            try:
                predictor_spec(predictor, checkpoint, find_modules)
            except (ValueError, FileNotFoundError) as exc:
                where = f" (scenario {scenario!r})" if len(scenarios) > 1 else ""
                raise SweepSpecError(f"{path}: key 'grid.predictor': value {predictor!r}{where}: {exc}") from None


def load_spec(path: Path, find_modules: bool = True) -> SweepSpec:
    """Parse and validate a sweep TOML file into the list of runs of its grid (``find_modules``: see
    ``_check_predictors``)."""
    try:
        raw = read_toml(path, SweepSpecError)
    except OSError as exc:
        raise SweepSpecError(f"{path}: cannot read sweep spec: {exc}") from exc
    for section, allowed in (("", SPEC_KEYS), ("sweep", SWEEP_KEYS), ("grid", GRID_KEYS)):
        table = raw if not section else raw.get(section, {})
        if not isinstance(table, dict):        # set() of a string would list its letters as unknown keys
            raise SweepSpecError(f"{path}: key {section!r} must be a table ([{section}]), not {table!r}")
        unknown = sorted(set(table) - allowed)
        if unknown:
            where = f"[{section}] " if section else ""
            raise SweepSpecError(f"{path}: unknown key {where}{unknown[0]!r} (allowed: {sorted(allowed)})")
    sweep, grid = raw.get("sweep", {}), raw.get("grid", {})
    if "scenario" not in grid:
        raise SweepSpecError(f"{path}: key 'grid.scenario' is required")
    scenarios = [_scenario_beside(s, path) for s in _as_list(grid["scenario"], path, "grid.scenario", str)]
    seeds = _as_list(grid.get("seed", [sweep.get("base_seed", 0)]), path, "grid.seed", int)
    scales = _as_list(grid.get("demand_scale", [1.0]), path, "grid.demand_scale", float)
    predictors = [_checkpoints_beside(p, path) for p in _as_list(grid.get("predictor", ["none"]), path,
                                                                  "grid.predictor", str)]
    drivers = grid.get("driver", {})
    if not isinstance(drivers, dict):
        raise SweepSpecError(f"{path}: key 'grid.driver' must be a table ([grid.driver]), not {drivers!r}")
    driver_axes = [[(k, v) for v in _as_list(vals, path, f"grid.driver.{k}", float)]
                   for k, vals in sorted(drivers.items())]
    for key, values in [("grid.scenario", scenarios), ("grid.seed", seeds), ("grid.demand_scale", scales),
                        ("grid.predictor", predictors),
                        *((f"grid.driver.{k}", axis) for k, axis in zip(sorted(drivers), driver_axes))]:
        if not values:                         # the grid would have no run (and the table no run_id column)
            raise SweepSpecError(f"{path}: key {key!r} is an empty list")
    duration = sweep.get("duration")
    if duration is not None:
        if isinstance(duration, bool) or not isinstance(duration, (int, float)):      # a list too
            raise SweepSpecError(f"{path}: key 'sweep.duration' must be one number of seconds, not {duration!r} "
                                 "(every run of a sweep has the same duration)")
        duration = float(duration)
    extra = tuple(_as_list(sweep.get("extra_args", []), path, "sweep.extra_args", str))
    extra_parsed = _check_extra_args(extra, predictors, path)
    configs = _check_scenarios(scenarios, path)
    _check_settings(configs, duration, extra_parsed.warmup, seeds, "grid.seed" if "seed" in grid else "sweep.base_seed",
                    scales, [value for axis in driver_axes for value in axis], path)
    _check_predictors(predictors, configs, extra_parsed.checkpoint, path, find_modules)
    runs = [RunSpec(scenario=s, seed=seed, demand_scale=ds, predictor=p, driver=tuple(drv),
                    duration=duration, extra_args=extra)
            for s, ds, seed, p, *drv in itertools.product(scenarios, scales, seeds, predictors, *driver_axes)]
    first: dict[str, RunSpec] = {}
    for r in runs:       # a repeated value, or two that the folder name rounds alike, would share one folder
        if r.run_id in first:
            raise SweepSpecError(f"{path}: two grid points share the run folder {r.run_id!r} ({first[r.run_id]} and "
                                 f"{r}): repeated values, or values that differ beyond 6 significant digits")
        first[r.run_id] = r
    return SweepSpec(name=_sweep_name(sweep, path), runs=runs)


def _sweep_name(sweep: dict, path: Path) -> str:
    """``sweep.name``, default the file's stem: the sweep folder ``results/sweeps/<name>``, so a folder name, as a
    scenario's ``name`` (``"/tmp/x"`` or ``"../../x"`` put the runs outside ``results/sweeps``)."""
    if "name" not in sweep:
        return path.stem
    why = folder_name_problem(sweep["name"])
    if why:
        raise SweepSpecError(f"{path}: key 'sweep.name': {why}")
    return sweep["name"]
