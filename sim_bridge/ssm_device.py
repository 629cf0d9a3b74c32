"""Parse SUMO's SSM-device XML (and the collision output) into tables.

The SSM device logs one ``<conflict>`` per (ego, foe) encounter with the extreme values of each measure
(``minTTC``, ``maxDRAC``, ``PET``); "NA" means the measure was not defined in that encounter.
``min_ttc_x`` / ``min_ttc_y`` are the device's conflict point at its min TTC as SUMO writes it, in the
network's coordinates (m), not the canonical road frame of ``trajectories.parquet``. The device
logs each encounter from both sides (ego/foe swapped), so ``conflicts`` counts logged rows and
``pairs`` the unordered vehicle pairs. With ``--device.ssm.trajectories`` (the runner sets it) each conflict
also holds its per-step values (``timeSpan``, ``TTCSpan``, ``DRACSpan``): ``read_ssm`` returns them as a
long table, one row per step, so a breach can be dated by the steps it lasted and not only by its extreme.

Clocks: SUMO's outputs stamp the state a step computes with the time at which that step began, while
libsumo's ``simulation.getTime()`` after the step — the time of our frames — is one step later. So the device's
minTTC of a pair is reproduced from our frame at its logged time + one step, not at its logged time
(measured on a real run: TTC and DRAC from SUMO's own speeds and gaps match the device's values there). The
parsers add ``clock_offset`` (the step length) to every time, so the tables are on the frames' clock;
``ssm.xml`` / ``collisions.xml`` keep SUMO's own stamps.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

CONFLICT_COLUMNS = ["ego", "foe", "begin", "end", "min_ttc", "min_ttc_time", "min_ttc_x", "min_ttc_y",
                    "min_ttc_type", "max_drac", "max_drac_time", "max_drac_type", "min_pet", "min_pet_time",
                    "ego_id", "foe_id", "in_window"]
STEP_COLUMNS = ["conflict", "time", "ttc", "drac"]   # conflict: row of the conflicts table
COLLISION_COLUMNS = ["time", "collider", "victim", "type", "lane", "pos", "collider_speed", "victim_speed"]


class SSMParseError(ValueError):
    """The SSM / collision XML is malformed (message names the file and the element)."""


def _num(val: str | None) -> float:
    if val is None or val in ("NA", ""):
        return np.nan
    return float(val)


def _xy(val: str | None) -> tuple[float, float]:
    if val is None or val in ("NA", ""):
        return np.nan, np.nan
    parts = val.split(",")
    return float(parts[0]), float(parts[1])


def _iter_elements(path: Path, tag: str):
    """Yield elements of ``tag`` from a possibly unterminated XML file (an interrupted SUMO run)."""
    parser = ET.XMLPullParser(events=("end",))
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 16), b""):
            try:
                parser.feed(chunk)
                for _, elem in parser.read_events():
                    if elem.tag == tag:
                        yield elem
            except ET.ParseError as exc:
                raise SSMParseError(f"{path}: malformed XML near <{tag}>: {exc}") from exc
    # an unterminated root (run killed before SUMO closed the file) is fine: complete elements were yielded


class SSMLog(NamedTuple):
    conflicts: pd.DataFrame   # one row per logged conflict (CONFLICT_COLUMNS)
    steps: pd.DataFrame       # one row per step of each conflict (STEP_COLUMNS); empty without trajectories


def _span(el: ET.Element, tag: str) -> np.ndarray:
    """A ``<tagSpan values="…"/>`` child as floats ("NA" → NaN); empty when the device wrote none."""
    child = el.find(tag)
    if child is None or not child.get("values"):
        return np.empty(0)
    return np.array([_num(v) for v in child.get("values").split()], dtype=float)


def read_ssm(path: Path, id_map: dict[str, int] | None = None, window_start: float = 0.0,
             clock_offset: float = 0.0) -> SSMLog:
    """Conflicts and their per-step values of one SSM XML file, times + ``clock_offset``; ``in_window`` marks
    conflicts that begin after the warm-up of ``window_start`` s: SUMO stamp ≥ ``window_start``, i.e. at or after
    the first measured frame (``window_start`` + one step on the frames' clock); one that began at the warm-up's
    last state (frames' clock ``window_start``) began in the warm-up."""
    path = Path(path)
    empty = SSMLog(pd.DataFrame({c: pd.Series(dtype=float) for c in CONFLICT_COLUMNS}),
                   pd.DataFrame({c: pd.Series(dtype=float) for c in STEP_COLUMNS}))
    if not path.is_file():
        return empty
    id_map = id_map or {}
    rows, steps = [], []
    at = lambda val: _num(val) + clock_offset  # noqa: E731  (NaN stays NaN)
    for el in _iter_elements(path, "conflict"):
        try:
            ttc = el.find("minTTC")
            drac = el.find("maxDRAC")
            pet = el.find("PET")
            x, y = _xy(ttc.get("position") if ttc is not None else None)
            begin = float(el.get("begin")) + clock_offset
            times, ttcs, dracs = _span(el, "timeSpan"), _span(el, "TTCSpan"), _span(el, "DRACSpan")
            if len(times):
                for name, v in (("TTCSpan", ttcs), ("DRACSpan", dracs)):
                    if len(v) not in (0, len(times)):
                        raise ValueError(f"{name} has {len(v)} values for {len(times)} steps in timeSpan")
                full = lambda v: v if len(v) else np.full(len(times), np.nan)  # noqa: E731  (measure not logged)
                steps.append(pd.DataFrame({"conflict": len(rows), "time": times + clock_offset,
                                           "ttc": full(ttcs), "drac": full(dracs)}))
            rows.append({
                "ego": el.get("ego"), "foe": el.get("foe"), "begin": begin, "end": float(el.get("end")) + clock_offset,
                "min_ttc": _num(ttc.get("value")) if ttc is not None else np.nan,
                "min_ttc_time": at(ttc.get("time")) if ttc is not None else np.nan,
                "min_ttc_x": x, "min_ttc_y": y,
                "min_ttc_type": _num(ttc.get("type")) if ttc is not None else np.nan,
                "max_drac": _num(drac.get("value")) if drac is not None else np.nan,
                "max_drac_time": at(drac.get("time")) if drac is not None else np.nan,
                "max_drac_type": _num(drac.get("type")) if drac is not None else np.nan,
                "min_pet": _num(pet.get("value")) if pet is not None else np.nan,
                "min_pet_time": at(pet.get("time")) if pet is not None else np.nan,
                "ego_id": id_map.get(el.get("ego"), 0), "foe_id": id_map.get(el.get("foe"), 0),
                "in_window": begin - clock_offset >= window_start - 1e-9,   # SUMO's stamp vs the warm-up
            })
        except (TypeError, ValueError) as exc:
            raise SSMParseError(f"{path}: bad <conflict ego={el.get('ego')!r} foe={el.get('foe')!r} "
                                f"begin={el.get('begin')!r}>: {exc}") from exc
    if not rows:
        return empty
    return SSMLog(pd.DataFrame(rows, columns=CONFLICT_COLUMNS),
                  pd.concat(steps, ignore_index=True).astype({"conflict": np.int64}) if steps else empty.steps)


def ssm_summary(conflicts: pd.DataFrame, ttc_thr: float, drac_thr: float) -> dict:
    """The ``sumo_ssm`` section of metrics.json (conflicts that begin in the measured window)."""
    c = conflicts[conflicts["in_window"].astype(bool)] if len(conflicts) else conflicts
    ttc = c["min_ttc"].to_numpy(dtype=float) if len(c) else np.empty(0)
    drac = c["max_drac"].to_numpy(dtype=float) if len(c) else np.empty(0)
    below = np.isfinite(ttc) & (ttc < ttc_thr)
    pairs = {tuple(sorted(p)) for p in zip(c["ego"], c["foe"])} if len(c) else set()
    pairs_below = {tuple(sorted(p)) for p, b in zip(zip(c["ego"], c["foe"]), below) if b} if len(c) else set()
    return {
        "conflicts": int(len(c)),
        "ttc_below_threshold": int(below.sum()),
        "drac_above_threshold": int((np.isfinite(drac) & (drac > drac_thr)).sum()),
        "min_ttc_s": float(np.nanmin(ttc)) if np.isfinite(ttc).any() else None,
        "pairs": len(pairs),
        "pairs_ttc_below_threshold": len(pairs_below),
    }


def parse_collisions(path: Path, clock_offset: float = 0.0) -> pd.DataFrame:
    """Collision-output XML → table (one row per collision SUMO detected), times + ``clock_offset``."""
    path = Path(path)
    if not path.is_file():
        return pd.DataFrame({c: pd.Series(dtype=float) for c in COLLISION_COLUMNS})
    rows = []
    for el in _iter_elements(path, "collision"):
        try:
            rows.append({"time": float(el.get("time")) + clock_offset, "collider": el.get("collider"), "victim": el.get("victim"),
                         "type": el.get("type"), "lane": el.get("lane"), "pos": _num(el.get("pos")),
                         "collider_speed": _num(el.get("colliderSpeed")), "victim_speed": _num(el.get("victimSpeed"))})
        except (TypeError, ValueError) as exc:
            raise SSMParseError(f"{path}: bad <collision time={el.get('time')!r}>: {exc}") from exc
    return pd.DataFrame(rows, columns=COLLISION_COLUMNS)


def count_emergency_brakes(log_path: Path) -> int:
    """Emergency-braking warnings in SUMO's message log (SUMO's own definition of the event)."""
    path = Path(log_path)
    if not path.is_file():
        return 0
    with open(path, encoding="utf-8", errors="replace") as fh:
        return sum(1 for line in fh if "performs emergency braking" in line)
