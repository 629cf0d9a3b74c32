"""Scenario files (``scenarios/<name>.toml``): dataclasses, TOML load with strict validation, route writing.

A scenario is declarative: network, demand (flows per origin, vehicle mix), vehicle types with their driver
parameters, duration + warm-up, step, seed, SSM device settings, lateral-motion model. Validation is strict
so that a typo never silently falls back to a SUMO default: an unknown key or a bad value raises
``ScenarioError`` naming the file and the dotted key (e.g. ``vtypes[2].params.tua``).
"""
from __future__ import annotations

import difflib
import math
import numbers
import re
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable
from xml.sax.saxutils import quoteattr

from lagat.schema import DT

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"

# SUMO vType attributes a scenario may set (car-following, lane-change, junction and geometry attributes), each one
# SUMO 1.28 reads (measured: a value it cannot parse, e.g. "abc", stops it). An attribute it does not know it ignores
# whatever the value, as jmStopLineGap (SUMO's is jmStoplineGap), lcCooperativeHelpSpeed and speedTable, once listed
# here. The model is the vtype's ``car_follow_model`` key: a ``carFollowModel`` param would replace it unchecked.
VTYPE_ATTRIBUTES = frozenset({
    "accel", "decel", "emergencyDecel", "apparentDecel", "sigma", "tau", "length", "width", "height",
    "minGap", "maxSpeed", "desiredMaxSpeed", "speedFactor", "speedDev", "actionStepLength", "color",
    "delta", "stepping", "adaptFactor", "adaptTime", "tauLast", "startupDelay",
    "collisionMinGapFactor", "minGapLat", "maxSpeedLat", "latAlignment", "laneChangeModel",
    "lcStrategic", "lcCooperative", "lcSpeedGain", "lcKeepRight", "lcOvertakeRight", "lcOpposite",
    "lcLookaheadLeft", "lcSpeedGainRight", "lcSpeedGainLookahead", "lcCooperativeRoundabout",
    "lcCooperativeSpeed", "lcAssertive", "lcImpatience", "lcTimeToImpatience", "lcAccelLat", "lcSigma",
    "lcMaxSpeedLatStanding", "lcMaxSpeedLatFactor", "lcMaxDistLatStanding", "lcTurnAlignmentDistance",
    "lcLaneDiscipline", "lcSublane", "lcPushy", "lcPushyGap", "lcStrategicLookahead", "lcOvertakeDeltaSpeedFactor",
    "lcKeepRightAcceptanceTime", "lcSpeedGainUrgency",
    "jmCrossingGap", "jmIgnoreKeepClearTime", "jmDriveAfterYellowTime", "jmDriveAfterRedTime",
    "jmIgnoreFoeProb", "jmIgnoreFoeSpeed", "jmSigmaMinor", "jmTimegapMinor", "jmIgnoreJunctionFoeProb",
    "jmAdvance", "jmExtraGap", "jmStoplineGap", "jmStoplineGapMinor",
})
# attributes that take text: speedFactor a distribution ("normc(…)") or a number, latAlignment a word ("center") or an
# offset, color and laneChangeModel text only (SUMO refuses a number); every other attribute is a number
TEXT_VTYPE_ATTRIBUTES = frozenset({"speedFactor", "latAlignment", "color", "laneChangeModel"})
WORD_VTYPE_ATTRIBUTES = frozenset({"color", "laneChangeModel"})
# road models only: "Rail" (trains; a passenger vType on it stopped SUMO with "Process Error") and "CC" (needs a
# lanesCount attribute that vTypes here cannot carry; SUMO refuses to start) are left out
CAR_FOLLOW_MODELS = frozenset({"Krauss", "KraussOrig1", "KraussPS", "IDM", "IDMM", "EIDM", "ACC", "CACC",
                               "W99", "Wiedemann", "BKerner", "SmartSK", "Daniel1", "PWagner2009"})
VCLASS_TO_NGSIM = {"motorcycle": 1, "moped": 1, "passenger": 2, "taxi": 2, "private": 2, "evehicle": 2,
                   "delivery": 3, "truck": 3, "trailer": 3, "bus": 3, "coach": 3}
# car-following parameters that only some models read; the others load the vType and ignore them. Measured on SUMO
# 1.28 for every model of CAR_FOLLOW_MODELS, two ways that agree: a text value ("abc") stops SUMO only for the models
# listed, and a changed value changes the trajectories only for them (an IDM run with sigma 0.9 is that of sigma 0;
# IDMM keeps its own delta of 4)
MODEL_VTYPE_PARAMS: dict[str, frozenset[str]] = {
    "sigma": frozenset({"Krauss", "KraussOrig1", "KraussPS", "SmartSK", "Daniel1", "PWagner2009"}),
    "delta": frozenset({"IDM", "EIDM"}),
    "stepping": frozenset({"IDM", "IDMM", "EIDM"}),
    "adaptFactor": frozenset({"IDMM"}),
    "adaptTime": frozenset({"IDMM"}),
    "tauLast": frozenset({"PWagner2009"}),
}
DEPART_LANE_WORDS = frozenset({"random", "free", "allowed", "best", "first"})
DEPART_SPEED_WORDS = frozenset({"random", "max", "desired", "speedLimit", "last", "avg"})
SSM_MEASURES = frozenset({"TTC", "DRAC", "PET", "PPET", "MDRAC", "BR", "SGAP", "TGAP"})
SEED_MAX = 2**31 - 1     # SUMO's --seed is a 32-bit int: "'2147483648' is not a valid integer"
# SUMO options of a scenario's [sumo] extra_args that write files where they say (SUMO 1.28's FILE options: every
# *-output / *.output, *-dump, the logs, save-*, device.*.file, output-prefix/-suffix, which renames the run's own
# files) or load a configuration (-c: its outputs write where it says, its step length and begin lose silently to
# the run's options): a scenario file from elsewhere wrote /tmp/…/outside_fcd.xml, outside the run folder
WRITING_SUMO_OPTION = re.compile(r"--(save-.*|output-(prefix|suffix)|.*[-.]output|.*-dump|(.*-)?log|.*\.file"
                                 r"|configuration-file)")
SHORT_SUMO_OPTIONS = {"-c": "--configuration-file", "-C": "--save-configuration", "-l": "--log"}


@dataclass(frozen=True)
class Bounds:
    """The range a (finite) number must lie in: ``low`` (left out when ``low_open``) to ``high``."""
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False

    def __contains__(self, value: float) -> bool:
        return (value > self.low if self.low_open else value >= self.low) and value <= self.high

    def __str__(self) -> str:
        if self.high == math.inf:
            return f"{'>' if self.low_open else '>='} {_fmt(self.low)}"
        return f"within {'(' if self.low_open else '['}{_fmt(self.low)}, {_fmt(self.high)}]"


ANY, POSITIVE, NON_NEGATIVE, SHARE = Bounds(), Bounds(0.0, low_open=True), Bounds(0.0), Bounds(0.0, 1.0)
SEEDS = Bounds(0, SEED_MAX)
# the ranges SUMO 1.28 holds these vType attributes to (measured: outside them it refuses to start, after the run
# folder is made); actionStepLength > 0 is this project's rule (SUMO only warns)
VTYPE_BOUNDS: dict[str, Bounds] = {
    **dict.fromkeys(("accel", "decel", "emergencyDecel", "apparentDecel", "tau", "stepping", "length", "width",
                     "maxSpeed", "desiredMaxSpeed", "maxSpeedLat", "lcAccelLat", "actionStepLength"), POSITIVE),
    **dict.fromkeys(("height", "minGap", "minGapLat", "speedDev", "jmAdvance", "jmCrossingGap", "jmDriveAfterRedTime",
                     "jmDriveAfterYellowTime", "jmIgnoreFoeProb", "jmIgnoreFoeSpeed", "jmIgnoreJunctionFoeProb",
                     "jmIgnoreKeepClearTime", "jmStoplineGap", "jmStoplineGapMinor", "lcAssertive", "lcImpatience",
                     "lcLaneDiscipline", "lcLookaheadLeft", "lcMaxSpeedLatStanding", "lcOvertakeRight", "lcPushyGap",
                     "lcSigma", "lcSpeedGainRight", "lcTimeToImpatience", "lcTurnAlignmentDistance"), NON_NEGATIVE),
    "sigma": SHARE, "jmSigmaMinor": SHARE, "lcOvertakeDeltaSpeedFactor": Bounds(-1.0, 1.0),
}


class ScenarioError(ValueError):
    """A scenario file is missing, malformed or has an unknown key / bad value (message: file + key)."""


@dataclass(frozen=True)
class VType:
    id: str
    vclass: str = "passenger"
    probability: float = 1.0
    car_follow_model: str = "Krauss"
    params: dict[str, float | str] = field(default_factory=dict)


@dataclass(frozen=True)
class Flow:
    """Demand from one origin along one route; ``profile`` is piecewise-constant [(begin_s, veh/h), ...]."""
    id: str
    route: tuple[str, ...]
    profile: tuple[tuple[float, float], ...]
    arrival: str = "poisson"            # "poisson" (exponential headways, seeded) or "uniform"
    depart_lane: str | int = "best"     # SUMO departLane (word or SUMO lane index)
    depart_speed: str | float = "desired"
    vtype: str = "mix"                  # a vType id, or "mix" for the scenario's type distribution


@dataclass(frozen=True)
class SSMSettings:
    measures: tuple[str, ...] = ("TTC", "DRAC", "PET")
    thresholds: tuple[float, ...] = (1.5, 3.4, 2.0)
    range_m: float = 50.0
    extratime_s: float = 5.0


@dataclass(frozen=True)
class LateralSettings:
    """Continuous lateral motion: SUMO's sub-lane model or a finite lane-change duration."""
    model: str = "lanechange_duration"  # or "sublane"
    lanechange_duration_s: float = 3.0
    lateral_resolution_m: float = 0.8


@dataclass(frozen=True)
class SumoSettings:
    collision_action: str = "warn"
    time_to_teleport_s: float = 300.0
    extra_args: tuple[str, ...] = ()


def _target(bounds: Bounds, integer: bool = False) -> Any:
    """A ``[targets]`` field: unset (None) by default; the file's value is checked against ``bounds``."""
    return field(default=None, metadata={"bounds": bounds, "integer": integer})


@dataclass(frozen=True)
class CalibrationTargets:
    """What a scenario is calibrated for (``[targets]``); each run is checked against them, None = unchecked.

    Conflicts count the device's TTC rows (it logs an encounter from both vehicles); incidents are
    collisions + teleports over the vehicles inserted.
    """
    min_speed_share: float | None = _target(SHARE)                # measured mean speed / speed limit
    max_last_to_first_third: float | None = _target(NON_NEGATIVE)  # mean speed of the last third / of the first
    min_ttc_conflicts: int | None = _target(NON_NEGATIVE, integer=True)  # device conflicts with TTC below threshold
    max_incident_share: float | None = _target(SHARE)             # (collisions + teleports) / vehicles inserted


@dataclass(frozen=True)
class ScenarioConfig:
    name: str
    net: str                              # site name in sumo_nets/ or a path to a .net.xml
    duration_s: float
    warmup_s: float = 60.0
    step_s: float = 0.1
    seed: int = 1
    description: str = ""
    vtypes: tuple[VType, ...] = ()
    flows: tuple[Flow, ...] = ()
    routes_file: str | None = None        # a user's own .rou.xml (then vtypes/flows are not used)
    ssm: SSMSettings = SSMSettings()
    lateral: LateralSettings = LateralSettings()
    sumo: SumoSettings = SumoSettings()
    checkpoint: str | None = None         # [predictor] checkpoint: the runs' LA-GAT checkpoint unless --checkpoint
    targets: CalibrationTargets = CalibrationTargets()
    source: str = ""                      # file the config came from

    @property
    def end_s(self) -> float:
        return self.warmup_s + self.duration_s

    def with_overrides(self, **kw: Any) -> "ScenarioConfig":
        """A copy with the non-None keyword values replaced (CLI flags, or a script's keywords). ``duration_s``,
        ``warmup_s`` and ``seed`` are held to the scenario file's ranges (``OVERRIDE_RULES``) before SUMO starts,
        for a script as for the CLI: unchecked, a NaN duration ended in a traceback and a negative seed ran."""
        given = {k: v for k, v in kw.items() if v is not None}
        for key in OVERRIDE_RULES.keys() & given.keys():
            given[key] = _override(key, given[key])
        step = given.get("step_s", self.step_s)
        if "duration_s" in given and round(given["duration_s"] / step) < 1:   # Simulation.n_steps: none measured
            raise ScenarioError(f"duration_s (--duration): {given['duration_s']:g} is shorter than one {step:g} s step: "
                                "nothing would be measured")
        return replace(self, **given)

    def with_demand_scale(self, factor: float) -> "ScenarioConfig":
        """A copy with every flow's rate multiplied by ``factor`` (sweeps over demand). A routes file is
        SUMO's to read, not scaled here: any factor but 1 is refused rather than silently ignored."""
        where = self.source or self.name
        if not (math.isfinite(factor) and factor >= 0):
            raise ScenarioError(f"{where}: --demand-scale {factor!r}: must be a finite number >= 0")
        if self.routes_file is not None:
            if factor != 1:
                raise ScenarioError(f"{where}: --demand-scale {factor:g}: not supported with a routes file "
                                    f"({self.routes_file}); it scales the [[flows]] of a scenario TOML")
            return self
        flows = tuple(replace(f, profile=tuple((b, r * factor) for b, r in f.profile)) for f in self.flows)
        return replace(self, flows=flows)

    def with_vtype_params(self, assignments: dict[str, float | str]) -> "ScenarioConfig":
        """A copy with driver parameters set, keys ``<vtype id>.<SUMO vType attribute>`` (``--set``, sweeps),
        checked as the scenario file's are: SUMO ignores an unknown attribute, so a typo would give runs equal
        to the default's under another name."""
        where = self.source or self.name
        if self.routes_file is not None:
            raise ScenarioError(f"{where}: --set applies to the [[vtypes]] of a scenario TOML; it is not supported "
                                f"with a routes file ({self.routes_file}): edit the vTypes there")
        vtypes = {vt.id: vt for vt in self.vtypes}
        for key, value in assignments.items():
            vt_id, _, param = key.partition(".")
            flag = f"--set {key}={_fmt(value)}"
            if vt_id not in vtypes or not param:
                raise ScenarioError(f"{where}: {flag}: expected <vtype>.<param> with vtype one of {sorted(vtypes)}")
            vt = vtypes[vt_id]
            problem = vtype_param_problem(param, value, vt.car_follow_model)
            if problem is not None:
                raise ScenarioError(f"{where}: {flag}: vtype {vt_id!r}, parameter {param!r}: {problem}")
            vtypes[vt_id] = replace(vt, params={**vt.params, param: value})
        return replace(self, vtypes=tuple(vtypes[vt.id] for vt in self.vtypes))


# run settings a caller overrides (ScenarioConfig.with_overrides): the flag that sets each, its range as a scenario
# file's key has it, and whether it is an integer
OVERRIDE_RULES: dict[str, tuple[str, Bounds, bool]] = {
    "duration_s": ("--duration", POSITIVE, False), "warmup_s": ("--warmup", NON_NEGATIVE, False),
    "seed": ("--seed", SEEDS, True)}


def _override(key: str, value: Any) -> float | int:
    """An override's value as a plain float (int for ``seed``; numpy numbers taken), or ``ScenarioError`` naming
    the keyword and its flag."""
    flag, bounds, integer = OVERRIDE_RULES[key]
    if isinstance(value, numbers.Number) and not isinstance(value, bool):
        if isinstance(value, numbers.Integral):
            value = int(value)
        elif isinstance(value, numbers.Real):
            value = float(value)
    why = _number_problem(value, bounds, integer)
    if why is not None:
        raise ScenarioError(f"{key} ({flag}): {why}")
    return value if integer else float(value)


def vtype_param_problem(param: str, value: Any, car_follow_model: str | None = None) -> str | None:
    """Why ``value`` cannot be SUMO vType attribute ``param`` (None: it can) of a type with ``car_follow_model``;
    the scenario file and ``--set`` share these checks."""
    if param not in VTYPE_ATTRIBUTES:
        where = " (the model is the vtype's car_follow_model key)" if param == "carFollowModel" else ""
        return f"unknown key{where} (valid: {', '.join(sorted(VTYPE_ATTRIBUTES))})"
    models = MODEL_VTYPE_PARAMS.get(param)
    if models is not None and car_follow_model is not None and car_follow_model not in models:
        return (f"car_follow_model {car_follow_model!r} has no {param}: SUMO would ignore {param} = {_fmt(value)} "
                f"({param} applies to {', '.join(sorted(models))})")
    if param in WORD_VTYPE_ATTRIBUTES:
        return _string_problem(value)
    bounds = VTYPE_BOUNDS.get(param, ANY)
    if isinstance(value, str) and param not in TEXT_VTYPE_ATTRIBUTES:
        return f"bad value {value!r} (must be a number{'' if bounds == ANY else f' {bounds}'})"
    return None if isinstance(value, str) else _number_problem(value, bounds)


# ----------------------------------------------------------------------------------------------- validation
_REQUIRED: Any = object()     # default of a key that must be given


def _number_problem(value: Any, bounds: Bounds = ANY, integer: bool = False) -> str | None:
    """Why ``value`` is not a finite number (an integer if ``integer``) within ``bounds``; None: it is."""
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        return f"expected {'an integer' if integer else 'a number'}, got {value!r}"
    if not math.isfinite(value):
        return f"bad value {value!r} (must be finite)"
    return None if value in bounds else f"bad value {value!r} (must be {bounds})"


def _string_problem(value: Any, choices: frozenset[str] | None = None, empty: bool = False) -> str | None:
    """Why ``value`` is not a string (non-empty unless ``empty``; one of ``choices`` if given); None: it is."""
    if not isinstance(value, str) or not (value or empty):
        return f"expected {'a' if empty else 'a non-empty'} string, got {value!r}"
    if choices is not None and value not in choices:
        return f"bad value {value!r} (valid: {', '.join(sorted(choices))})"
    return None


# characters a SUMO id cannot hold (SUMO refuses them in ids; a blank also splits a route's edge list) and that
# would break the routes XML written from the file
_ID_FORBIDDEN = frozenset(" \t\n\r|\\;'\"<>&")


def _id_problem(value: Any, path_part: bool = False) -> str | None:
    """Why ``value`` is not a SUMO id (a non-empty string without blanks, quotes, ``<>&|;\\``) — and, with
    ``path_part``, not a single folder name either (the scenario's name is that of its run folder under
    ``results/``: no ``/`` and no leading dot, so it cannot point outside it); None: it is."""
    why = _string_problem(value)
    if why is None and (set(value) & _ID_FORBIDDEN or (path_part and ("/" in value or value.startswith(".")))):
        rule = "a folder name: no blanks, quotes, '/', '\\', <>&|; or leading '.'" if path_part else \
            "a SUMO id: no blanks, quotes, '\\' or <>&|;"
        why = f"bad value {value!r} (must be {rule})"
    return why


def folder_name_problem(value: Any) -> str | None:
    """Why ``value`` cannot name a folder or file stem under an output folder (a scenario's, a sweep's, a run
    folder's ``config.json`` name): a ``/`` or a leading ``.`` would point outside it; None: it can."""
    return _id_problem(value, path_part=True)


def seed_problem(value: Any) -> str | None:
    """Why ``value`` cannot be a run's seed (a scenario's ``seed``, a run folder's ``config.json`` one): SUMO's
    ``--seed``, a whole number in ``SEEDS``; None: it can."""
    return _number_problem(value, SEEDS, integer=True)


def _number_or_word_problem(value: Any, words: frozenset[str], what: str, integer: bool = False) -> str | None:
    """A SUMO depart value: a number >= 0 (an integer if ``integer``) or one of ``words``; ``what`` names the number."""
    if isinstance(value, str):
        return None if value in words else f"bad value {value!r} ({what} >= 0 or one of {', '.join(sorted(words))})"
    return _number_problem(value, NON_NEGATIVE, integer)


class _Ctx:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: key {key!r}: {msg}")

    def table(self, data: Any, key: str, allowed: set[str] | frozenset[str] | None) -> dict:
        """``data`` as a table with keys from ``allowed`` (None: any, the caller checks them)."""
        if not isinstance(data, dict):
            raise self.fail(key, f"expected a table, got {type(data).__name__}")
        for k in data:
            if allowed is not None and k not in allowed:
                full = f"{key}.{k}" if key else k
                raise self.fail(full, f"unknown key (valid: {', '.join(sorted(allowed))})")
        return data

    def value(self, data: dict, key: str, prefix: str, default: Any, problem: Callable[[Any], str | None]) -> Any:
        """``data[key]`` (``default`` if it is not there; ``_REQUIRED``: refused), refused if ``problem`` says why."""
        full = f"{prefix}.{key}" if prefix else key
        if key not in data:
            if default is _REQUIRED:
                raise self.fail(full, "required key missing")
            return default
        why = problem(data[key])
        if why is not None:
            raise self.fail(full, why)
        return data[key]

    def number(self, data: dict, key: str, prefix: str, default: Any = _REQUIRED, bounds: Bounds = ANY,
               integer: bool = False) -> Any:
        return self.value(data, key, prefix, default, lambda v: _number_problem(v, bounds, integer))

    def string(self, data: dict, key: str, prefix: str, default: Any = _REQUIRED,
               choices: frozenset[str] | None = None, empty: bool = False) -> Any:
        return self.value(data, key, prefix, default, lambda v: _string_problem(v, choices, empty))


_TOP = {"name", "description", "net", "routes_file", "duration_s", "warmup_s", "step_s", "seed", "vtypes",
        "flows", "ssm", "lateral", "sumo", "predictor",
        "targets"}


def _vtype(ctx: _Ctx, raw: Any, key: str) -> VType:
    d = ctx.table(raw, key, {"id", "vclass", "probability", "car_follow_model", "params"})
    params = ctx.table(d.get("params", {}), f"{key}.params", None)     # keys checked by vtype_param_problem
    model = ctx.string(d, "car_follow_model", key, "Krauss", CAR_FOLLOW_MODELS)
    for pk, pv in params.items():
        problem = vtype_param_problem(pk, pv, model)
        if problem is not None:
            raise ctx.fail(f"{key}.params.{pk}", problem)
    return VType(id=ctx.value(d, "id", key, _REQUIRED, _id_problem),
                 vclass=ctx.string(d, "vclass", key, "passenger", frozenset(VCLASS_TO_NGSIM)),
                 probability=ctx.number(d, "probability", key, 1.0, POSITIVE),
                 car_follow_model=model, params=dict(params))


def _flow(ctx: _Ctx, raw: Any, key: str, vtype_ids: set[str]) -> Flow:
    d = ctx.table(raw, key, {"id", "route", "vehs_per_hour", "profile", "arrival", "depart_lane",
                             "depart_speed", "vtype"})
    route = d.get("route")
    if not isinstance(route, list) or not route or not all(_id_problem(e) is None for e in route):
        raise ctx.fail(f"{key}.route", f"expected a non-empty list of edge ids, got {route!r}")
    if ("vehs_per_hour" in d) == ("profile" in d):
        raise ctx.fail(f"{key}.vehs_per_hour", "give exactly one of 'vehs_per_hour' or 'profile'")
    if "vehs_per_hour" in d:
        profile = ((0.0, float(ctx.number(d, "vehs_per_hour", key, bounds=NON_NEGATIVE))),)
    else:
        raw_p = d["profile"]
        if not isinstance(raw_p, list) or not raw_p:
            raise ctx.fail(f"{key}.profile", "expected a non-empty list of [begin_s, veh_per_hour] pairs")
        pts = []
        for i, p in enumerate(raw_p):
            if not (isinstance(p, list) and len(p) == 2 and all(_number_problem(v, NON_NEGATIVE) is None for v in p)):
                raise ctx.fail(f"{key}.profile[{i}]", f"expected [begin_s >= 0, veh_per_hour >= 0], got {p!r}")
            pts.append((float(p[0]), float(p[1])))
        if pts[0][0] != 0 or any(b[0] <= a[0] for a, b in zip(pts, pts[1:])):
            raise ctx.fail(f"{key}.profile", "begin times must start at 0 and increase")
        profile = tuple(pts)
    lane = ctx.value(d, "depart_lane", key, "best",
                     lambda v: _number_or_word_problem(v, DEPART_LANE_WORDS, "SUMO lane index", integer=True))
    speed = ctx.value(d, "depart_speed", key, "desired",
                      lambda v: _number_or_word_problem(v, DEPART_SPEED_WORDS, "speed in m/s"))
    vtype = ctx.string(d, "vtype", key, "mix")
    if vtype != "mix" and vtype not in vtype_ids:
        raise ctx.fail(f"{key}.vtype", f"unknown vtype {vtype!r} (defined: {', '.join(sorted(vtype_ids))}, or 'mix')")
    return Flow(id=ctx.value(d, "id", key, _REQUIRED, _id_problem), route=tuple(route), profile=profile,
                arrival=ctx.string(d, "arrival", key, "poisson", frozenset({"poisson", "uniform"})),
                depart_lane=lane, depart_speed=speed, vtype=vtype)


def _file_key(ctx: _Ctx, data: dict, key: str) -> str:
    """A ``net`` / ``routes_file`` value: a site name as it is; a file path relative to the scenario file's folder
    (else to the working directory, as before), refused naming the file and key when it is in neither."""
    value = ctx.string(data, key, "")
    if not value.endswith(".xml") and "/" not in value:
        return value                                      # a site of sumo_nets
    return _existing_file(ctx, key, value)


def _existing_file(ctx: _Ctx, key: str, value: str) -> str:
    """A file path of the scenario file's ``key``, taken from its folder (``beside``), or the error naming both."""
    found = beside(ctx.source, value)
    if found is None:
        raise ctx.fail(key, f"file {value!r} not found (relative paths are taken from the scenario file's folder)")
    return found


def beside(source: str | Path, value: str) -> str | None:
    """``value``, a path that the file ``source`` names, as a user reads it: a relative one from ``source``'s folder
    where that file is, else as given (from the working directory, as before); None where neither is a file."""
    path = Path(value)
    here = Path(source).parent / path
    if not path.is_absolute() and here.is_file():
        return str(here)
    return value if path.is_file() else None


def parse_scenario(data: dict, source: str, default_name: str) -> ScenarioConfig:
    """Validate a parsed TOML document into a ``ScenarioConfig``."""
    ctx = _Ctx(source)
    ctx.table(data, "", _TOP)
    vt_raw = data.get("vtypes", [])
    if not isinstance(vt_raw, list):
        raise ctx.fail("vtypes", "expected an array of tables [[vtypes]]")
    vtypes = tuple(_vtype(ctx, v, f"vtypes[{i}]") for i, v in enumerate(vt_raw))
    ids = [v.id for v in vtypes]
    if len(set(ids)) != len(ids):
        raise ctx.fail("vtypes", f"duplicate vtype ids in {ids}")
    fl_raw = data.get("flows", [])
    if not isinstance(fl_raw, list):
        raise ctx.fail("flows", "expected an array of tables [[flows]]")
    flows = tuple(_flow(ctx, f, f"flows[{i}]", set(ids)) for i, f in enumerate(fl_raw))
    if len({f.id for f in flows}) != len(flows):
        raise ctx.fail("flows", "duplicate flow ids")
    routes_file = _file_key(ctx, data, "routes_file") if "routes_file" in data else None
    if routes_file is None and not flows:
        raise ctx.fail("flows", "a scenario needs [[flows]] (or routes_file)")
    if routes_file is not None and vtypes:      # (flows need vtypes) were kept and never run: the routes file is
        raise ctx.fail("vtypes", "given with routes_file, whose vTypes and demand are what runs: the [[vtypes]] "
                                 "and [[flows]] would be ignored; give one or the other")
    if flows and not vtypes:
        raise ctx.fail("vtypes", "flows need at least one [[vtypes]] entry")

    s = ctx.table(data.get("ssm", {}), "ssm", {"measures", "thresholds", "range_m", "extratime_s"})
    measures = s.get("measures", ["TTC", "DRAC", "PET"])
    thresholds = s.get("thresholds", [1.5, 3.4, 2.0])
    if (not isinstance(measures, list) or not all(isinstance(m, str) and m in SSM_MEASURES for m in measures)
            or not measures or len(set(measures)) != len(measures)):
        # SUMO turns the device off (and writes no ssm.xml) for a repeated measure: the run would read 0 conflicts
        raise ctx.fail("ssm.measures", f"expected distinct names of SUMO's SSM measures, got {measures!r}")
    if (not isinstance(thresholds, list) or len(thresholds) != len(measures)
            or not all(_number_problem(t, POSITIVE) is None for t in thresholds)):
        raise ctx.fail("ssm.thresholds", f"expected {len(measures)} finite numbers > 0, got {thresholds!r}")
    ssm = SSMSettings(tuple(measures), tuple(float(t) for t in thresholds),
                      ctx.number(s, "range_m", "ssm", 50.0, POSITIVE),
                      ctx.number(s, "extratime_s", "ssm", 5.0, NON_NEGATIVE))
    lat = ctx.table(data.get("lateral", {}), "lateral", {"model", "lanechange_duration_s", "lateral_resolution_m"})
    lateral = LateralSettings(ctx.string(lat, "model", "lateral", "lanechange_duration",
                                         frozenset({"lanechange_duration", "sublane"})),
                              ctx.number(lat, "lanechange_duration_s", "lateral", 3.0, POSITIVE),
                              ctx.number(lat, "lateral_resolution_m", "lateral", 0.8, POSITIVE))
    sm = ctx.table(data.get("sumo", {}), "sumo", {"collision_action", "time_to_teleport_s", "extra_args"})
    extra = sm.get("extra_args", [])
    if not isinstance(extra, list) or not all(isinstance(a, str) for a in extra):
        raise ctx.fail("sumo.extra_args", f"expected a list of strings, got {extra!r}")
    writing = [a for a in extra if WRITING_SUMO_OPTION.fullmatch(SHORT_SUMO_OPTIONS.get(a, a).split("=", 1)[0])]
    if writing:
        raise ctx.fail("sumo.extra_args", f"{writing[0]} writes files where it says, or loads a configuration that "
                                          "may (a run writes only into its run folder, which names its own outputs)")
    sumo = SumoSettings(ctx.string(sm, "collision_action", "sumo", "warn",
                                   frozenset({"warn", "none", "teleport", "remove"})),
                        ctx.number(sm, "time_to_teleport_s", "sumo", 300.0), tuple(extra))
    pred = ctx.table(data.get("predictor", {}), "predictor", {"checkpoint"})
    checkpoint = ctx.string(pred, "checkpoint", "predictor", None)
    if checkpoint is not None:      # was taken from the working directory, a missing one named "--checkpoint"
        checkpoint = _existing_file(ctx, "predictor.checkpoint", checkpoint)
    targets = _targets(ctx, data.get("targets", {}))
    step = ctx.number(data, "step_s", "", DT, POSITIVE)
    if abs(step - DT) > 1e-9:     # histories, horizons, baselines and the recorders' layouts are 10 Hz frames
        raise ctx.fail("step_s", f"must be {DT:g} s (the model and the NGSIM / UTE layouts are 10 Hz), got {step!r}")
    return ScenarioConfig(
        name=ctx.value(data, "name", "", default_name, folder_name_problem), net=_file_key(ctx, data, "net"),
        duration_s=float(ctx.number(data, "duration_s", "", bounds=POSITIVE)),
        warmup_s=float(ctx.number(data, "warmup_s", "", 60.0, NON_NEGATIVE)), step_s=float(step),
        seed=int(ctx.number(data, "seed", "", 1, SEEDS, integer=True)),
        description=ctx.string(data, "description", "", "", empty=True),
        vtypes=vtypes, flows=flows, routes_file=routes_file, ssm=ssm, lateral=lateral, sumo=sumo,
        checkpoint=checkpoint, targets=targets, source=source)


def _targets(ctx: _Ctx, raw: Any) -> CalibrationTargets:
    d = ctx.table(raw, "targets", {f.name for f in fields(CalibrationTargets)})
    return CalibrationTargets(**{f.name: ctx.number(d, f.name, "targets", None, **f.metadata)
                                 for f in fields(CalibrationTargets)})


def list_scenarios(scenario_dir: Path = SCENARIO_DIR) -> list[str]:
    return sorted(p.stem for p in scenario_dir.glob("*.toml"))


def _did_you_mean(name: str, valid: list[str]) -> str:
    """``; did you mean 'sqm_w2'?`` for a name close to one of ``valid`` (another case, ``-`` for ``_``, a
    ``.toml`` suffix, a typo), else empty."""
    key = Path(name).name.lower().removesuffix(".toml").replace("-", "_")
    match = difflib.get_close_matches(key, valid, n=1)
    return f"; did you mean {match[0]!r}?" if match else ""


def scenario_path(name_or_path: str, scenario_dir: Path = SCENARIO_DIR) -> Path:
    """Resolve a scenario name (``sqm_w2``) or a path to a .toml; unknown names list the valid ones (and the one
    meant, where one is close: ``SQM_W2``, ``sqm-w2``, ``sqm_w2.toml`` outside scenarios/)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.is_file():
        return p
    cand = scenario_dir / f"{name_or_path}.toml"
    if cand.is_file():
        return cand
    if not scenario_dir.is_dir():   # a non-editable install: scenarios/ and results/ stay in the checkout
        raise ScenarioError(f"unknown scenario {name_or_path!r}: no scenario folder {scenario_dir} (the package is "
                            f"used from its checkout: pip install -e . there; or give a path to a .toml)")
    valid = list_scenarios(scenario_dir)
    raise ScenarioError(f"unknown scenario {name_or_path!r}; valid scenarios: {', '.join(valid)}"
                        f"{_did_you_mean(name_or_path, valid)}")


def read_toml(path: Path, error: type[ValueError] = ScenarioError) -> dict:
    """A TOML file's table; ``error`` naming the file for one that is no TOML or no UTF-8 text (TOML is UTF-8 by
    definition: a binary file or one saved as Latin-1 ended in a UnicodeDecodeError traceback)."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start}; a TOML file "
                    f"is UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: malformed TOML: {exc}") from exc


def load_scenario(name_or_path: str, scenario_dir: Path = SCENARIO_DIR) -> ScenarioConfig:
    path = scenario_path(name_or_path, scenario_dir)
    return parse_scenario(read_toml(path), str(path), path.stem)


def user_scenario(net: str, routes: str, duration_s: float = 400.0, warmup_s: float = 0.0,
                  seed: int = 1) -> ScenarioConfig:
    """A scenario for a user's own ``--net FILE --routes FILE`` with the standard device/lateral settings."""
    for label, p in (("--net", net), ("--routes", routes)):
        if not Path(p).is_file():
            raise ScenarioError(f"{label} {p}: file not found")
    # absolute: the run folder's config.json must name the files from any directory (record --from-run)
    cfg = ScenarioConfig(name=Path(net).name.split(".")[0], net=str(Path(net).resolve()),
                         routes_file=str(Path(routes).resolve()), duration_s=400.0, warmup_s=0.0,
                         source=f"--net {net} --routes {routes}")
    return cfg.with_overrides(duration_s=duration_s, warmup_s=warmup_s, seed=seed)   # checked as a file's keys


# ------------------------------------------------------------------------------------------------- routes
def _fmt(v: float | str) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def routes_xml(cfg: ScenarioConfig) -> str:
    """The .rou.xml of a scenario: vTypes, the 'mix' distribution and flows covering [0, end_s]."""
    out = ['<?xml version="1.0" encoding="UTF-8"?>', f"<!-- generated from {cfg.source}; do not edit -->", "<routes>"]
    out.append('    <vTypeDistribution id="mix">')
    for vt in cfg.vtypes:
        attrs = {"id": vt.id, "vClass": vt.vclass, "probability": _fmt(float(vt.probability)),
                 "carFollowModel": vt.car_follow_model, **{k: _fmt(v) for k, v in vt.params.items()}}
        out.append("        <vType " + " ".join(f"{k}={quoteattr(str(v))}" for k, v in attrs.items()) + "/>")
    out.append("    </vTypeDistribution>")
    for fl in cfg.flows:
        out.append(f'    <route id="r_{fl.id}" edges="{" ".join(fl.route)}"/>')
    flows = []
    for fl in cfg.flows:
        for k, (begin, rate) in enumerate(fl.profile):
            end = fl.profile[k + 1][0] if k + 1 < len(fl.profile) else cfg.end_s
            end = min(end, cfg.end_s)
            if rate <= 0 or begin >= end:
                continue
            freq = (f'period="exp({rate / 3600.0:.6g})"' if fl.arrival == "poisson"
                    else f'vehsPerHour="{rate:g}"')
            flows.append((begin, f'    <flow id="{fl.id}_{k}" type="{fl.vtype}" route="r_{fl.id}" begin="{begin:g}" '
                                 f'end="{end:g}" {freq} departLane="{fl.depart_lane}" '
                                 f'departSpeed="{fl.depart_speed}" departPos="base"/>'))
    out += [line for _, line in sorted(flows, key=lambda t: t[0])]
    out.append("</routes>")
    return "\n".join(out) + "\n"


def config_dict(cfg: ScenarioConfig) -> dict:
    """JSON-friendly snapshot of a config (stored in the run folder)."""
    def conv(obj: Any) -> Any:
        if hasattr(obj, "__dataclass_fields__"):
            return {f.name: conv(getattr(obj, f.name)) for f in fields(obj)}
        if isinstance(obj, (list, tuple)):
            return [conv(v) for v in obj]
        if isinstance(obj, dict):
            return {k: conv(v) for k, v in obj.items()}
        return obj
    return conv(cfg)
