"""Predictor-driven rollout (``--drive-share F``): a seeded share of vehicles is moved by the predictor.

Choice of vehicles: at insertion, by a hash of (seed, SUMO id) — the same vehicles for the same seed and
share, independent of the predictor. A chosen vehicle is driven by SUMO until it has a full 30-frame history
in the study area; from then on, every step, the predictor's mean position 0.1 s ahead (first step of the
1 s head, absolute = last_pos + displacement) is applied with ``vehicle.moveToXY(..., keepRoute=1)`` (SUMO
takes a front bumper: half a length ahead of that centre along the lane under it, ``front_positions``): SUMO
maps the position onto its route, keeps the lane bookkeeping (leaders, followers, the SSM device and
collision checks all see the moved vehicle) and, without the sub-lane model, puts it on the nearest lane
(a lane change happens when the predicted centre crosses a lane boundary). Its speed is set to the predicted
longitudinal speed with speed checks off (``speedMode 0``) and SUMO's own lane changes are off
(``laneChangeMode 0``), so the predictor's errors feed back into the traffic around it.

Events (per driven vehicle-step, from the network's lane shapes in the canonical frame):
- ``off_road``: the commanded centre lies on no lane of its carriageway at that x (outside the paved lanes,
  or on a dropped lane past its end);
- ``lane_invalid``: it lies on a lane, but SUMO placed the vehicle on another lane or more than
  ``PLACE_TOL_M`` away (the commanded lane is not usable on its route, e.g. a dropped lane past its end:
  the vehicle is held at the lane end);
- ``move_failed``: ``moveToXY`` raised (position cannot be mapped onto the route).
Collisions come from SUMO's collision output, which registers a collision as soon as a follower is closer
than its minGap (bumpers still apart); physical contacts (``contact_pairs_bbox``: bounding boxes overlap,
``lagat.ssm.ssm_events`` on the streamed trajectories) are reported beside them, for both runs.

A driven vehicle that collides is handed back to its driver model (``released_after_collision``, a
disengagement): with the scenario's collision action ("warn") a predictor that keeps driving into the vehicle
ahead would leave the two overlapping for the rest of the run — a state a real vehicle never reaches, in
which the SSM device's never-ending encounters grow SUMO's memory without bound (measured: > 10 GB within
minutes in a jam of overlapping vehicles). Likewise a driven vehicle that SUMO cannot place where the
predictor wants it for ``STUCK_STEPS`` consecutive steps (e.g. held at the end of a dropped lane it never
leaves) is handed back (``released_stuck``). ``on_end`` re-runs the same scenario and seed without
prediction (a subprocess: libsumo runs one simulation per process) and reports both side by side.
"""
from __future__ import annotations

import json
import logging
import math
import os
import resource
import subprocess
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sim_bridge import run_folder as rf
from sim_bridge.network import LaneMap
from sim_bridge.observers import RunMeta
from sim_bridge.online import HistoryBuffer, OnlinePredictor
from sim_bridge.scenario import ScenarioConfig
from sim_bridge.simulation import move_to_xy, starting_teleports, sumo_api

log = logging.getLogger(__name__)
BASELINE_DIR = rf.SUMO_DRIVEN_DIR
PLACE_TOL_M = 1.0
STUCK_STEPS = 50                   # 5 s of failed placements → back to SUMO's driver model
CONTACT_GRACE_S = 2.0              # a driven vehicle handed back at a SUMO collision still caused the contact after it
SUMO_SPEED_MODE = 31               # SUMO's defaults, restored on release
SUMO_LANE_CHANGE_MODE = 1621


@dataclass(frozen=True)
class RolloutConfig:
    share: float = 0.1
    seed: int = 1
    compare: bool = True        # run the SUMO-driven reference of the same seed at the end
    max_rss_fraction: float = 0.5   # stop driving (all vehicles back to SUMO) above this share of RAM
    scenario_args: tuple[str, ...] = ()   # the run's --demand-scale / --set flags, repeated for the reference

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"drive share must be within [0, 1], got {self.share}")


def chosen(sumo_id: str, seed: int, share: float) -> bool:
    """Seeded, order-independent choice of a driven vehicle."""
    return zlib.crc32(f"{seed}/{sumo_id}".encode()) / 2**32 < share


class LaneGeometry:
    """Recorded lanes of each carriageway in the canonical frame: the x range of each edge lane, and every lane's
    centre line (junction lanes included) as segments, each with the lane's width and number and its travel
    direction in SUMO coordinates.

    A point is on a lane when it lies within half the lane's width of a segment of its centre line (measured
    across the segment): a ramp at an angle to the road, whose y changes along it, and the junction lanes that
    lead onto a ramp are lanes like the others (a box of x range and median y put a vehicle on them off-road)."""

    def __init__(self, lane_map: LaneMap) -> None:
        import sumolib
        net = sumolib.net.readNet(str(lane_map.net_file), withInternal=True)
        rows, segs = [], []
        for internal in (False, True):          # edge lanes first: they answer where a junction lane overlaps
            for lid, info in lane_map.lanes.items():
                if lid.startswith(":") != internal or not info.record:
                    continue
                lane = net.getLane(lid)
                shp = np.asarray(lane.getShape(), float)[:, :2]
                cw = np.full(len(shp), info.carriageway)
                x, y = lane_map.to_canonical(shp, cw)
                if not internal:
                    rows.append((info.carriageway, x.min(), x.max()))
                step = np.diff(shp, axis=0)
                with np.errstate(divide="ignore", invalid="ignore"):   # a zero-length segment covers no x
                    along = step / np.hypot(step[:, 0], step[:, 1])[:, None]
                for k in range(len(x) - 1):
                    segs.append((info.carriageway, x[k], y[k], x[k + 1], y[k + 1], lane.getWidth(), info.lane,
                                 *along[k]))
        self.cw, self.x0, self.x1 = np.array(rows, dtype=float).reshape(-1, 3).T
        a = np.array(segs, dtype=float).reshape(-1, 9)
        self.seg_cw, self.sx0, self.sy0, self.sx1, self.sy1, self.w, self.lane = a[:, :7].T
        self.sumo_dir = a[:, 7:9]               # [S, 2] unit travel direction of each segment in SUMO (x, y)
        # per segment, once (lane_at runs for every driven vehicle each step): x span, run, rise and length
        self.lo, self.hi = np.minimum(self.sx0, self.sx1), np.maximum(self.sx0, self.sx1)
        self.dx, self.dy = self.sx1 - self.sx0, self.sy1 - self.sy0
        self.abs_dx, self.seg_len = np.abs(self.dx), np.hypot(self.dx, self.dy)

    def _across(self, cw: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """[N, S] distance of each point (canonical ``x``, ``y`` on carriageway ``cw``) across each segment;
        +inf where the segment belongs to another carriageway or does not cover the point's x."""
        x, y = np.asarray(x, float)[:, None], np.asarray(y, float)[:, None]
        cover = (self.seg_cw == np.asarray(cw)[:, None]) & (self.lo <= x) & (x <= self.hi) & (self.hi > self.lo)
        with np.errstate(divide="ignore", invalid="ignore"):
            yc = self.sy0 + (x - self.sx0) * self.dy / self.dx        # centre line's y at x
            across = np.abs(yc - y) * self.abs_dx / self.seg_len      # distance across the segment
        return np.where(cover, across, np.inf)

    def lane_at(self, cw: int, x: float, y: float) -> tuple[int, bool]:
        """(canonical lane number or 0 when on no lane, whether x is within the carriageway's lanes)."""
        inside = bool((((self.cw == cw) & (self.x0 <= x) & (x <= self.x1))).any())
        hit = self._across(np.array([cw]), np.array([x]), np.array([y]))[0] <= self.w / 2
        if not hit.any():
            return 0, inside
        return int(self.lane[np.flatnonzero(hit)[0]]), inside

    def lane_heading(self, cw: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Travel direction [N, 2] in SUMO (x, y) of the lane under each point, and [N] whether there is one.

        The lane is the one ``lane_at`` answers (edge lanes before junction lanes); a point on no lane takes the
        lane whose centre line passes closest across it at its x — the lane SUMO maps a vehicle there onto. The
        direction is that of the centre line's segment under the point (a lane's shape is a polyline)."""
        across = self._across(cw, x, y)
        on = across <= self.w / 2
        seg = np.where(on.any(axis=1), np.argmax(on, axis=1), np.argmin(across, axis=1))
        found = np.isfinite(across[np.arange(len(seg)), seg])
        return self.sumo_dir[seg], found


def front_positions(geom: LaneGeometry, lane_map: LaneMap, x: np.ndarray, y: np.ndarray, cw: np.ndarray,
                    length: np.ndarray) -> np.ndarray:
    """SUMO (x, y) [N, 2] of the front bumpers that put the vehicles' centres at canonical (``x``, ``y``).

    ``moveToXY`` places a vehicle's front on its lane and SUMO then gives it the lane's heading; the frame
    stream takes the centre as front − heading · length / 2 with that heading. The front must therefore lie
    half a length ahead of the centre along the lane under the centre (whose direction is, on a straight or
    gently curved lane, that of the chord from the back to the front), not along the carriageway's axis: on
    a ramp at 17° to the road the axis put the centre read back 0.09 m (length / 2 · (1 − cos 17°)) short of
    the command every step, and a constant-velocity vehicle there braked and then reversed. A centre on no
    lane takes the lane nearest across it (``LaneGeometry.lane_heading``); one beyond every lane's x range keeps
    the carriageway's heading (``LaneMap.heading``). On a road whose lanes run along its axis both are the
    same vector, so such a site's rollouts are unchanged."""
    heading = lane_map.heading(x, cw)
    along_lane, found = geom.lane_heading(cw, x, y)
    heading[found] = along_lane[found]
    return lane_map.to_sumo(x, y, cw) + heading * (np.asarray(length, float) / 2)[:, None]


class RolloutObserver:
    """Drives the chosen vehicles with ``predictor`` (its own history buffer, one forward pass per step)."""

    def __init__(self, predictor, config: RolloutConfig = RolloutConfig()) -> None:
        self.predictor = predictor
        self.config = config
        self.online = OnlinePredictor([predictor])

    def on_start(self, meta: RunMeta) -> None:
        self.sumo = sumo_api()                 # libsumo, or traci with --traci / --gui
        self.meta = meta
        self.lane_map = meta.lane_map
        self.geom = LaneGeometry(meta.lane_map)
        self.buffer = HistoryBuffer()
        self.sumo_of: list[str] = []           # int id - 1 -> SUMO id
        self.chosen: set[int] = set()          # chosen int ids
        self.driven: set[int] = set()          # chosen and not removed / handed back
        self.active: set[int] = set()          # chosen and already under predictor control
        self.seen: set[int] = set()           # int ids met in a measured frame
        self.collided: set[int] = set()       # handed back after a SUMO collision
        self.commands: dict[int, tuple[int, float, float]] = {}   # id -> (cw, x, y) commanded for next frame
        self.counts = {"vehicle_steps_driven": 0, "off_road": 0, "lane_invalid": 0, "move_failed": 0,
                       "ticks_failed": 0, "released_after_collision": 0, "released_stuck": 0,
                       "released_left_area": 0, "released_memory_guard": 0}
        self.control: dict[int, list[float]] = {}   # id -> [first, last] time under predictor control
        self.stuck: dict[int, int] = {}        # id -> consecutive failed placements
        self.stopped: str | None = None
        self.snap: list[float] = []

    def _refresh_ids(self, frame: dict[str, np.ndarray]) -> None:
        """New SUMO ids; a vehicle is chosen (or not) when it first appears in a measured frame, so the count
        leaves out the warm-up's vehicles that had left before the measurement began."""
        ids = self.meta.id_map
        if len(ids) > len(self.sumo_of):
            self.sumo_of.extend(list(ids)[len(self.sumo_of):])
        for vid in set(np.asarray(frame["vehicle_id"], dtype=np.int64).tolist()) - self.seen:
            self.seen.add(vid)
            if chosen(self.sumo_of[vid - 1], self.config.seed, self.config.share):
                self.chosen.add(vid)
                if not self.stopped:
                    self.driven.add(vid)

    def _check_commands(self, frame: dict[str, np.ndarray]) -> None:
        """Compare last step's commanded positions with where SUMO put the vehicles."""
        if not self.commands:
            return
        rows = {int(v): r for r, v in enumerate(frame["vehicle_id"])}
        for vid, (cw, x, y) in list(self.commands.items()):   # _release drops a command
            r = rows.get(vid)
            if r is None:
                continue
            lane_cmd, inside = self.geom.lane_at(cw, x, y)
            if not inside:
                continue
            err = float(np.hypot(float(frame["x"][r]) - x, float(frame["y"][r]) - y))
            self.snap.append(err)
            failed = True
            if lane_cmd == 0:
                self.counts["off_road"] += 1
            elif lane_cmd != int(frame["lane"][r]) or err > PLACE_TOL_M:
                self.counts["lane_invalid"] += 1
            else:
                failed = False
            self.stuck[vid] = self.stuck.get(vid, 0) + 1 if failed else 0
            if self.stuck[vid] >= STUCK_STEPS:
                self._release(vid)
        self.commands = {}

    def _release(self, vid: int, why: str = "released_stuck") -> None:
        """Hand a driven vehicle back to SUMO's driver model for the rest of its trip."""
        sid = self.sumo_of[vid - 1]
        try:
            self.sumo.vehicle.setSpeed(sid, -1)
            self.sumo.vehicle.setSpeedMode(sid, SUMO_SPEED_MODE)
            self.sumo.vehicle.setLaneChangeMode(sid, SUMO_LANE_CHANGE_MODE)
        except self.sumo.TraCIException:
            pass                                # arrived: nothing to hand back
        if vid in self.control:
            self.control[vid][1] = self.sumo.simulation.getTime()
        self.driven.discard(vid)
        self.stuck.pop(vid, None)
        self.commands.pop(vid, None)
        self.counts[why] += 1

    def _release_departed(self, frame: dict[str, np.ndarray]) -> None:
        """Hand back driven vehicles that left the study area (or arrived): commands reach only vehicles in the
        frame, so one outside it would keep its last speed with SUMO's safety checks off."""
        present = set(np.asarray(frame["vehicle_id"], dtype=np.int64).tolist())
        for vid in [v for v in self.active & self.driven if v not in present]:
            self._release(vid, "released_left_area")

    def _release_collided(self) -> None:
        """Hand driven vehicles that collided in the last step back to SUMO."""
        colliding = set(self.sumo.simulation.getCollidingVehiclesIDList())
        for vid in [v for v in self.active if v in self.driven and self.sumo_of[v - 1] in colliding]:
            self._release(vid, "released_after_collision")
            self.collided.add(vid)

    def _memory_guard(self, step: int) -> None:
        """Safety net: if the process grows past ``max_rss_fraction`` of RAM, stop driving for the rest of the run."""
        if step % 100 or self.stopped:
            return
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        limit = self.config.max_rss_fraction * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        if rss > limit:
            for vid in list(self.driven & self.active):
                self._release(vid, "released_memory_guard")
            self.driven.clear()
            self.stopped = f"memory guard at measured step {step}: max RSS {rss / 2**30:.1f} GiB"
            log.warning("rollout stopped driving: %s", self.stopped)

    def on_step(self, frame: dict[str, np.ndarray], step: int) -> None:
        self._memory_guard(step)
        self._refresh_ids(frame)
        self._release_collided()
        self._release_departed(frame)
        self._check_commands(frame)
        self.buffer.push(frame, restart=starting_teleports(self.meta.id_map))
        if not self.driven or step >= self.meta.n_steps - 1:
            return          # on the last step a move would wait for a step that never runs (``move_to_xy``)
        wins = self.buffer.windows()
        if not wins:
            return
        ids_all = np.concatenate([w.vehicle_id for _, w in wins])
        want = np.isin(ids_all, np.fromiter(self.driven, np.int64, len(self.driven)))
        if not want.any():
            return
        tick = self.online.predict(wins, int(frame["frame"][0]))
        if tick.failed:
            self.counts["ticks_failed"] += 1
            log.warning("rollout: prediction failed at frame %s (%s); driven vehicles keep their last command",
                        frame["frame"][0], tick.failed)
            return
        step1 = tick.raw[self.predictor.name][10][:, 0, 0:2].numpy().astype(np.float64)
        last = tick.batch.last_pos.numpy().astype(np.float64)
        rec_of = {name: k for k, name in enumerate(self.lane_map_recordings())}
        cw = np.concatenate([np.full(len(w.vehicle_id), rec_of.get(n, 0)) for n, w in wins]).astype(np.int64)
        target = last + step1
        rows = np.flatnonzero(want)
        length = tick.batch.length.numpy().astype(np.float64)[rows]
        front = front_positions(self.geom, self.lane_map, target[rows, 0], target[rows, 1], cw[rows], length)
        v = self.sumo.vehicle
        for k, r in enumerate(rows):
            vid = int(ids_all[r])
            sid = self.sumo_of[vid - 1]
            try:
                if vid not in self.active:
                    v.setSpeedMode(sid, 0)
                    v.setLaneChangeMode(sid, 0)
                    self.active.add(vid)
                    self.control[vid] = [self.sumo.simulation.getTime(), math.inf]
                v.setSpeed(sid, max(0.0, float(step1[r, 0]) / self.meta.dt))
                move_to_xy(sid, float(front[k, 0]), float(front[k, 1]))
                self.commands[vid] = (int(cw[r]), float(target[r, 0]), float(target[r, 1]))
                self.counts["vehicle_steps_driven"] += 1
            except self.sumo.TraCIException as exc:
                self.counts["move_failed"] += 1
                log.debug("moveToXY failed for %s: %s", sid, exc)

    def lane_map_recordings(self) -> list[str]:
        """Recording names per carriageway index, as the frame stream writes them."""
        rec = f"seed{self.meta.seed}"
        return [rec + self.lane_map.recording_suffix(i) for i in range(len(self.lane_map.carriageways))]

    def on_end(self) -> dict:
        out = self.meta.out_dir
        coll = pd.read_csv(out / "collisions.csv") if (out / "collisions.csv").is_file() else pd.DataFrame()
        int_of = self.meta.id_map
        involve, pairs = 0, 0
        if len(coll):
            hit = np.array([self._controlled(int_of.get(a, 0), t) or self._controlled(int_of.get(b, 0), t)
                            for a, b, t in zip(coll["collider"], coll["victim"], coll["time"])], dtype=bool)
            involve = int(hit.sum())
            pairs = len({tuple(sorted(p)) for p in zip(coll.loc[hit, "collider"], coll.loc[hit, "victim"])})
        steps = max(self.counts["vehicle_steps_driven"], 1)
        contacts = self._contacts(out)
        contacts_driven = int(sum(self._controlled(a, t, CONTACT_GRACE_S) or self._controlled(b, t, CONTACT_GRACE_S)
                                  for a, b, t in zip(contacts["a"], contacts["b"], contacts["time"])))
        sec = {
            "drive_share": self.config.share, "predictor": self.predictor.name, "seed": self.config.seed,
            "vehicles_chosen": len(self.chosen), "vehicles_driven": len(self.active), **self.counts,
            "off_road_per_1000_steps": 1000 * self.counts["off_road"] / steps,
            "lane_invalid_per_1000_steps": 1000 * self.counts["lane_invalid"] / steps,
            "placement_error_m": {"mean": float(np.mean(self.snap)) if self.snap else None,
                               "p95": float(np.percentile(self.snap, 95)) if self.snap else None},
            "collisions_involving_driven": involve, "collision_pairs_involving_driven": pairs,
            "contact_pairs_bbox": int(len(contacts)), "contact_pairs_bbox_involving_driven": contacts_driven,
            "stopped_driving": self.stopped,
            "partial": self.meta.partial,
        }
        if self.config.compare and not self.meta.partial:
            sec["sumo_driven"] = self._reference_run(out / BASELINE_DIR)
        return {"rollout": sec}

    def _controlled(self, vid: int, t: float, after_collision_s: float = 0.0) -> bool:
        """Whether vehicle ``vid`` was moved by the predictor at time ``t`` (frames' clock): after its first
        command (given at a frame's time, it moves the vehicle in the next step) and up to its hand-back, the step
        whose collision made it be handed back included — and ``after_collision_s`` beyond that hand-back: SUMO
        reports a collision at a gap below minGap, so the boxes touch a few tenths of a second after it."""
        span = self.control.get(int(vid))
        if span is None:
            return False
        extra = after_collision_s if int(vid) in self.collided else 0.0
        return span[0] + 1e-6 < t <= span[1] + extra + 1e-6

    def _contacts(self, folder: Path) -> pd.DataFrame:
        """Pairs in physical contact (bounding boxes overlap) on a run's trajectories (``lagat.ssm``)."""
        from sim_bridge.ssm_agreement import CONTACT_COLUMNS, bbox_contacts
        path = folder / rf.TRAJECTORIES
        if not path.is_file():
            return pd.DataFrame({"a": [], "b": [], "time": []})
        return bbox_contacts(rf.read_trajectories(path, CONTACT_COLUMNS), self.meta.dt)

    def _reference_run(self, folder: Path) -> dict:
        """The same scenario, seed, duration, warm-up, demand and driver settings with SUMO's driver models only
        (subprocess)."""
        cfg = self.meta.config
        cmd = [sys.executable, "-m", "sim_bridge.run", *scenario_flags(cfg), "--seed", str(cfg.seed),
               "--duration", f"{cfg.duration_s!r}",
               "--warmup", f"{cfg.warmup_s!r}", *self.config.scenario_args, "--out", str(folder), "--no-predict",
               "--no-progress"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        mpath = folder / rf.METRICS_JSON
        if res.returncode != 0 or not mpath.is_file():
            return {"error": f"reference run failed (rc {res.returncode}): {res.stderr[-500:]}", "command": cmd}
        m = json.loads(mpath.read_text())
        return {"folder": BASELINE_DIR, "collisions": m["sim"]["collisions"], "teleports": m["sim"]["teleports"],
                "contact_pairs_bbox": int(len(self._contacts(folder))),
                "emergency_brakes": m["sim"]["emergency_brakes"], "mean_speed_mps": m["sim"]["mean_speed_mps"],
                "sumo_ssm_conflicts": m["sumo_ssm"]["conflicts"],
                "ttc_below_threshold": m["sumo_ssm"]["ttc_below_threshold"], "command": " ".join(cmd)}


def scenario_flags(cfg: ScenarioConfig) -> list[str]:
    """The ``sim_bridge.run`` flags that give ``cfg`` again: its scenario TOML when it came from one (all its
    settings; its ``net`` may be a site name, which ``--net`` does not take), else the user's ``--net/--routes``."""
    if cfg.source and Path(cfg.source).is_file():
        return ["--scenario", cfg.source]
    if cfg.routes_file:
        return ["--net", cfg.net, "--routes", cfg.routes_file]
    return ["--scenario", cfg.name]


def summary_lines(ro: dict, metrics: dict | None = None) -> list[str]:
    ref = ro.get("sumo_driven") or {}
    sim, ssm = (metrics or {}).get("sim", {}), (metrics or {}).get("sumo_ssm", {})
    lines = ["", "## Predictor-driven rollout", "",
             f"{ro['vehicles_driven']} of {ro['vehicles_chosen']} chosen vehicles (share {ro['drive_share']:g}, "
             f"seed {ro['seed']}) were moved by `{ro['predictor']}` for {ro['vehicle_steps_driven']} vehicle-steps; "
             f"off-road {ro['off_road']}, lane-invalid {ro['lane_invalid']}, moveToXY failures {ro['move_failed']}; "
             f"handed back to SUMO after a collision {ro.get('released_after_collision', 0)} / after "
             f"{STUCK_STEPS} failed placements {ro.get('released_stuck', 0)}; "
             f"collisions involving a driven vehicle: {ro['collisions_involving_driven']} "
             f"({ro['collision_pairs_involving_driven']} distinct pairs). SUMO registers a collision as soon as a follower "
             "is closer than its minGap; physical contacts (boxes overlap, from the trajectories) are the "
             "separate column below.", ""]
    if ro.get("stopped_driving"):
        lines += [f"**Driving stopped early** ({ro['stopped_driving']}); every driven vehicle was handed back to SUMO.", ""]
    if "error" in ref:
        lines.append(f"SUMO-driven reference run failed: {ref['error']}")
    elif ref:
        lines += ["| run (same seed) | SUMO collisions (gap < minGap) | contacts (boxes overlap) | teleports | "
                  "emergency brakes | device conflicts: logged rows (TTC < thr) | mean speed (m/s) |",
                  "|---|---|---|---|---|---|---|",
                  f"| {ro['drive_share']:g} driven by {ro['predictor']} | {sim.get('collisions')} | "
                  f"{ro.get('contact_pairs_bbox')} ({ro.get('contact_pairs_bbox_involving_driven')} with a driven vehicle) | "
                  f"{sim.get('teleports')} | {sim.get('emergency_brakes')} | {ssm.get('conflicts')} "
                  f"({ssm.get('ttc_below_threshold')}) | {sim.get('mean_speed_mps') or float('nan'):.2f} |",
                  f"| SUMO-driven | {ref['collisions']} | {ref.get('contact_pairs_bbox')} | {ref['teleports']} | "
                  f"{ref['emergency_brakes']} | {ref['sumo_ssm_conflicts']} ({ref['ttc_below_threshold']}) | "
                  f"{ref['mean_speed_mps'] or float('nan'):.2f} |"]
    return lines
