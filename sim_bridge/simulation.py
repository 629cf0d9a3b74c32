"""SUMO start/step/close and ``FrameStream``: subscriptions → one canonical frame per step.

libsumo (the default backend; TraCI or sumo-gui by ``sim_bridge.sumo_backend``) runs ONE simulation per process and
is not thread-safe: create one ``Simulation`` per process and drive it from one thread. ``Simulation`` is steppable
so that a gym env can call SUMO vehicle commands (``Simulation.sumo``) between ``step()`` calls;
``sim_bridge.run.run`` is the one loop built on it.

Per step the frame is built in one vectorised pass: every vehicle is subscribed on departure to the
variables below, ``vehicle.getAllSubscriptionResults()`` returns them all at once, and the canonical
transform / lane lookup run on numpy arrays (a per-lane table gather for straight carriageways, then
``LaneMap.follow_bends`` for the rows on bent ones). Static attributes (length, width, class, minGap) are read once
per vehicle type, not per step.
"""
from __future__ import annotations

import contextlib
import math
import os
import shlex
import sys
import tempfile
import weakref
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import IO, Iterator

import libsumo
import numpy as np
import traci
from libsumo import constants as tc

from lagat.schema import CANONICAL_COLUMNS
from sim_bridge.network import (LT_AX, LT_AY, LT_CW, LT_LANE, LT_LANE_COUNT, LT_LEFT_EDGE, LT_LX, LT_LY,
                                LT_MERGE, LT_O_ALONG, LT_RECORD, LaneMap, NetworkError, load_lane_map)
# SSM_XML … ROUTES_XML: files a run writes into its folder (named in run_folder with the folder's other files)
from sim_bridge.run_folder import COLLISIONS_XML, ROUTES_XML, SSM_XML, SUMO_LOG, atomic_write_text
from sim_bridge.scenario import VCLASS_TO_NGSIM, ScenarioConfig
from sim_bridge.sumo_backend import api, close_if_current, command, start_sumo

LEADER_LOOKAHEAD_M = 150.0


# SUMO's errors: TraCIException, and FatalTraCIError (not a subclass of it) for e.g. a route whose edges do not
# connect or an impossible departLane, found only when the vehicle is to be inserted; libsumo's classes and the ones
# TraCI raises (libsumo imports traci anyway), unrelated
SUMO_ERRORS = (libsumo.TraCIException, libsumo.FatalTraCIError, traci.TraCIException, traci.FatalTraCIError)


# the Simulation that started last in this process: libsumo runs one, and a start replaces the one loaded, so an
# older Simulation object (a gym env's, when a run starts beside it) can tell that it no longer has libsumo
_ACTIVE: "weakref.ref[Simulation] | None" = None

# the SUMO API (libsumo or traci) of the simulation that started last in this process (``sumo_api``)
_API: ModuleType = libsumo

# SUMO ids with a moveToXY sent since the last simulationStep (``move_to_xy``); libsumo's own queue of them is
# process-wide too
_PENDING_MOVES: set[str] = set()


def move_to_xy(sumo_id: str, x: float, y: float) -> None:
    """``vehicle.moveToXY(sumo_id, "", -1, x, y, keepRoute=1)`` (angle: the lane's), remembered until the next step.

    libsumo (1.28) queues the move as the vehicle's raw pointer in a process-wide map keyed by its id, which the
    next simulationStep applies and empties; ``libsumo.close()`` leaves it. A move still queued at close is
    then applied in the first step of the NEXT simulation in the process to the freed vehicle of the old one
    whenever a vehicle of the same id exists there (e.g. a flow's first vehicles, departing at t = 0 in both
    runs): a segfault inside simulationStep, or a SUMO error from the corrupted memory. Hence a run sends no
    move after its last step (``RolloutObserver``), and ``Simulation.close`` takes one more step when a run
    stopped early with moves queued.

    The id is remembered BEFORE the call, so the set always covers libsumo's queue: an exception landing just
    after libsumo queued the move (a second Ctrl-C, which ``stop_between_steps`` raises at once, between the
    two lines) left the move queued but unremembered, and the next simulation segfaulted. An id remembered for
    a call that then failed costs at most that one extra step at close."""
    _PENDING_MOVES.add(sumo_id)
    _API.vehicle.moveToXY(sumo_id, "", -1, x, y, tc.INVALID_DOUBLE_VALUE, keepRoute=1)


def sumo_api() -> ModuleType:
    """The SUMO API (libsumo or traci) of the simulation that started last in this process: where an observer's
    commands go (one simulation per process)."""
    return _API


def starting_teleports(id_map: dict[str, int]) -> set[int]:
    """Int ids of the vehicles whose teleport began in the last step. SUMO may put a teleported vehicle back
    on a later edge within that step, so it need not miss a frame; its history and future break there all
    the same (``HistoryBuffer.push(restart=)``, ``FutureScorer.observe``)."""
    return {id_map[v] for v in _API.simulation.getStartingTeleportIDList() if v in id_map}


class SimulationError(RuntimeError):
    """SUMO could not start or failed mid-run (message carries SUMO's error)."""


class SimulationStartError(SimulationError):
    """SUMO refused to start (bad network, routes or vType): no step ran. The message starts with SUMO's own
    error lines, which it prints to stderr only, not to its --log."""


@contextlib.contextmanager
def stderr_into(fd: int) -> Iterator[None]:
    """Point the process's fd 2 (where SUMO's C++ code prints) at ``fd``; restored on every exit path."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        os.dup2(fd, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def start_error(exc: Exception, stderr_text: str) -> str:
    """SUMO's reason for refusing to start, on one line: its ``Error:`` lines, then the exception's text where
    it adds to them (libsumo's exception holds only the last message, e.g. "Invalid parsing embedded VType")."""
    lines = [ln.strip().removeprefix("Error:").strip() for ln in stderr_text.splitlines() if ln.startswith("Error:")]
    lines += [ln.strip() for ln in str(exc).splitlines() if ln.strip() and ln.strip() not in lines]
    return "; ".join(lines) or type(exc).__name__


def resolve_net(net: str) -> Path:
    """A site name of sumo_nets (built on demand, cached) or a path to a ``.net.xml``."""
    p = Path(net)
    if p.suffix == ".xml" or p.is_file():
        if not p.is_file():
            raise SimulationError(f"network file not found: {p}")
        return p
    from sumo_nets.build import NetBuildError, build_net
    try:
        return build_net(net)
    except NetBuildError as exc:    # an unknown site, netconvert failing, no writable cache: an error line
        raise SimulationError(str(exc)) from exc


# root elements of the files given as --routes by mistake: SUMO reads them as a routes file without a word and the
# run measures an empty road (exit 0); a .sumocfg's step length, begin and outputs would be the run's own anyway
NOT_ROUTES_ROOTS = {"configuration": "a SUMO configuration (.sumocfg)", "net": "a SUMO network (.net.xml)"}


def routes_file_problem(path: Path) -> str | None:
    """Why SUMO must not start on this routes file, None where it may: a ``.sumocfg`` or ``.net.xml`` given as one
    (``NOT_ROUTES_ROOTS``), or the SSM device set in it (``<param key="has.ssm.device">`` or ``device.ssm.*`` in a
    vType, vehicle or flow): such a param wins over the run's options for its vehicles, silently (``has.ssm.device``
    false halved a run's conflicts, ``device.ssm.measures`` left TTC uncounted, and true in a recording, device off,
    wrote ``ssm_<vehicle>.xml`` into the working directory). A file that does not parse is SUMO's to name."""
    own: list[str] = []
    stack: list[ET.Element] = []
    try:
        for event, el in ET.iterparse(path, events=("start", "end")):
            if event == "start":
                if not stack and el.tag in NOT_ROUTES_ROOTS:
                    return (f"{path}: {NOT_ROUTES_ROOTS[el.tag]}, not a routes file (.rou.xml: <routes> of "
                            "vehicles, flows)")
                stack.append(el)
                continue
            stack.pop()
            key = el.get("key", "") if el.tag == "param" else ""
            if (key == "has.ssm.device" or key.startswith("device.ssm.")) and stack:
                own.append(f"{stack[-1].tag} {stack[-1].get('id')!r} param {key!r}")
            if el.tag != "param":
                el.clear()
    except (ET.ParseError, OSError):
        pass
    if not own:
        return None
    return (f"{path}: {own[0]} sets SUMO's SSM device itself ({len(own)} such param(s)); the run's device (every "
            "vehicle, the scenario's [ssm] measures and thresholds, its ssm.xml) is what its conflicts count: remove "
            "them from the routes file")


def sumo_args(cfg: ScenarioConfig, net_file: Path, routes_file: Path, out_dir: Path, seed: int,
              ssm: bool = True) -> list[str]:
    """Command line of one run (without the binary)."""
    args = ["-n", str(net_file), "-r", str(routes_file), "--begin", "0", "--end", f"{cfg.end_s:g}",
            "--step-length", f"{cfg.step_s:g}", "--seed", str(seed),
            "--collision.action", cfg.sumo.collision_action, "--collision-output", str(out_dir / COLLISIONS_XML),
            "--collision.check-junctions", "true",
            "--time-to-teleport", f"{cfg.sumo.time_to_teleport_s:g}",
            "--log", str(out_dir / SUMO_LOG), "--no-step-log", "true", "--duration-log.disable", "true",
            "--max-depart-delay", "-1", "--step-method.ballistic", "true",
            # each pending vehicle is tried on its own: one blocked lane must not hold back the whole flow
            # (without it, insertion stalls at ~2,000 veh/h per entry edge whatever the demand)
            "--eager-insert", "true"]
    if cfg.lateral.model == "sublane":
        args += ["--lateral-resolution", f"{cfg.lateral.lateral_resolution_m:g}"]
    else:
        args += ["--lanechange.duration", f"{cfg.lateral.lanechange_duration_s:g}"]
    if ssm:
        args += ["--device.ssm.probability", "1", "--device.ssm.deterministic", "true",
                 "--device.ssm.measures", " ".join(cfg.ssm.measures),
                 "--device.ssm.thresholds", " ".join(f"{t:g}" for t in cfg.ssm.thresholds),
                 "--device.ssm.range", f"{cfg.ssm.range_m:g}", "--device.ssm.extratime", f"{cfg.ssm.extratime_s:g}",
                 # per-step TTC / DRAC of each logged conflict: when a pair was in breach, not only its extreme
                 # (the conflict scoring dates a breach by its steps; +1.6 % SUMO time on sqm_w2, within noise)
                 "--device.ssm.file", str(out_dir / SSM_XML), "--device.ssm.trajectories", "true",
                 "--device.ssm.geo", "false", "--device.ssm.write-positions", "false",
                 "--device.ssm.write-lane-positions", "false", "--device.ssm.mdrac.prt", "1"]
    args += list(cfg.sumo.extra_args)
    return args


@dataclass
class _TypeInfo:
    length: float
    width: float
    min_gap: float
    vclass: int


class FrameStream:
    """Turns SUMO subscription results into canonical frames; keeps the SUMO-id → int-id mapping."""

    def __init__(self, lane_map: LaneMap, location: str, recording: str, sumo: ModuleType = libsumo) -> None:
        self._sumo = sumo
        self._vehicle = sumo.vehicle
        self._vtype = sumo.vehicletype
        self._tc = tc
        # libsumo hands the results sorted by SUMO id (a std::map), TraCI in subscription order: sorted for TraCI
        # too, so that a frame's rows, and the float sums over them, are the same on both
        self._sort = not sumo.isLibsumo()
        self.lane_map = lane_map
        self.location = location
        self.recordings = np.array([recording + lane_map.recording_suffix(i)
                                    for i in range(len(lane_map.carriageways))], dtype=object)
        self.ids: dict[str, int] = {}          # SUMO id -> int id (>= 1, insertion order)
        self.vtype_of: dict[str, str] = {}
        self._types: dict[str, _TypeInfo] = {}
        self._static: dict[str, tuple[float, float, float, int]] = {}
        self._location = np.full(256, location, dtype=object)
        self._row_of = np.zeros(1024, dtype=np.int64)
        self._unsubscribed: list[str] = []     # departed, not yet subscribed (see on_departed)
        self._framed = False                   # a frame has been built (subscriptions are live)
        self._vars = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_ACCELERATION, tc.VAR_LANE_ID,
                      tc.VAR_LEADER)

    def _type_info(self, type_id: str) -> _TypeInfo:
        info = self._types.get(type_id)
        if info is None:
            vt = self._vtype
            vclass = VCLASS_TO_NGSIM.get(vt.getVehicleClass(type_id), 2)
            info = _TypeInfo(vt.getLength(type_id), vt.getWidth(type_id), vt.getMinGap(type_id), vclass)
            self._types[type_id] = info
        return info

    def on_departed(self, departed: list[str]) -> None:
        """Give newly inserted vehicles int ids (insertion order; called every step, also during warm-up) and
        queue their subscriptions: SUMO evaluates a subscription on every step, so vehicles are subscribed
        only when the first frame is built (warm-up steps build none)."""
        for vid in departed:
            if vid not in self.ids:
                self.ids[vid] = len(self.ids) + 1
            tid = self._vehicle.getTypeID(vid)
            self.vtype_of[vid] = tid
            t = self._type_info(tid)
            self._static[vid] = (float(self.ids[vid]), t.length, t.width, t.min_gap, float(t.vclass))
            self._unsubscribed.append(vid)

    def _subscribe_queued(self) -> None:
        queued, self._unsubscribed = self._unsubscribed, []
        if not self._framed:                 # first frame: most vehicles of the warm-up have left already
            alive = set(self._vehicle.getIDList())
            queued = [v for v in queued if v in alive]
            self._framed = True
        params = {self._tc.VAR_LEADER: LEADER_LOOKAHEAD_M}
        for vid in queued:
            try:
                self._vehicle.subscribe(vid, self._vars, parameters=params)
            except self._sumo.TraCIException:   # left between its departure and the next frame: never framed
                pass

    def results(self) -> dict[str, dict]:
        """This step's raw subscription results (vehicles queued since the last call subscribed first)."""
        if self._unsubscribed or not self._framed:
            self._subscribe_queued()
        res = self._vehicle.getAllSubscriptionResults()
        return dict(sorted(res.items())) if self._sort else res

    def frame(self, step_index: int, t: float) -> dict[str, np.ndarray]:
        """All vehicles in the study area at this step as canonical columns (one vectorised pass)."""
        P, A, S, ACC, L, LEAD = self._vars
        res = self.results()
        n = len(res)
        if n == 0:
            return empty_frame()
        static_of, lane_get, ids_get = self._static, self.lane_map.lane_index_get, self.ids.get
        # ONE pass over the subscription dict into one float array (libsumo gives ("", -1) for no leader)
        num = np.array([(*r[P], r[A], r[S], r[ACC], *static_of[v], lane_get(r[L], -1),
                         ids_get((lv := r[LEAD])[0], 0), lv[1]) for v, r in res.items()], dtype=float)
        rows = num[:, 10].astype(np.int64)
        # per-lane table gather (row -1 = unknown lane hits the sentinel row: not recorded)
        lt = self.lane_map.lane_table[rows]
        keep = lt[:, LT_RECORD] > 0
        if not keep.all():
            num, rows, lt = num[keep], rows[keep], lt[keep]
            n = len(rows)
            if n == 0:
                return empty_frame()
        ang = num[:, 2] * (np.pi / 180.0)
        length = num[:, 6]
        # SUMO position = front bumper centre; heading is navigational (0 = north, clockwise)
        half = length * 0.5
        cx = num[:, 0] - np.sin(ang) * half
        cy = num[:, 1] - np.cos(ang) * half
        # straight projection from the lane table; rows on a bent carriageway then take its road-following frame
        x = cx * lt[:, LT_AX] + cy * lt[:, LT_AY] - lt[:, LT_O_ALONG]
        y = lt[:, LT_LEFT_EDGE] - (cx * lt[:, LT_LX] + cy * lt[:, LT_LY])
        cw = lt[:, LT_CW].astype(np.int64)
        if self.lane_map.bent:
            x, y = self.lane_map.follow_bends(np.column_stack([cx, cy]), cw, x, y)
        int_id = num[:, 5].astype(np.int64)
        lead_id, lead_gap, follower = self._sumo_leaders(int_id, num, length, n)
        return {
            "location": self._location_col(n),
            "recording": self.recordings[cw],
            "vehicle_id": int_id,
            "frame": np.full(n, step_index, dtype=np.int64),
            "t": np.full(n, t, dtype=float),
            "x": x, "y": y, "v": num[:, 3], "a": num[:, 4],
            "lane": lt[:, LT_LANE].astype(np.int64),
            "lane_count": lt[:, LT_LANE_COUNT].astype(np.int64),
            "length": length, "width": num[:, 7],
            "leader_id": lead_id, "follower_id": follower,
            "leader_gap": lead_gap,
            "vclass": num[:, 9].astype(np.int64),
            "is_merge_lane": lt[:, LT_MERGE] > 0,
        }

    def _sumo_leaders(self, int_id: np.ndarray, num: np.ndarray, length: np.ndarray,
                      n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Leader ids / front-to-front gaps from SUMO's VAR_LEADER, followers by inverting the relation."""
        lead_id = num[:, 11].astype(np.int64)
        # leaders outside the frame (outside the study area) are dropped so ids always resolve in-frame;
        # a dense id -> row table (ids are small ints) resolves them without sorting
        if len(self._row_of) <= len(self.ids):
            self._row_of = np.zeros(2 * len(self.ids) + 16, dtype=np.int64)
        row_of = self._row_of
        row_of[int_id] = np.arange(n)
        lead_row = np.minimum(row_of[lead_id], n - 1)   # stale entries are caught by the id check below
        in_frame = (lead_id > 0) & (int_id[lead_row] == lead_id)
        lead_id = np.where(in_frame, lead_id, 0)
        # canonical leader_gap = front-to-front spacing (NGSIM Space_Headway), 0 = no leader; SUMO's gap is
        # leader's back to ego's front minus the ego's minGap
        lead_gap = np.where(in_frame, num[:, 12] + num[:, 8] + length[lead_row], 0.0)
        return lead_id, lead_gap, _followers(int_id, lead_row, in_frame, lead_gap)

    def _location_col(self, n: int) -> np.ndarray:
        if len(self._location) < n:
            self._location = np.full(2 * n, self.location, dtype=object)
        return self._location[:n].copy()


def _followers(int_id: np.ndarray, lead_row: np.ndarray, has_leader: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Follower of each vehicle = the closest vehicle whose leader it is (inverse of the leader relation).

    SUMO's follower query looks back along one lane only; inverting the leader relation keeps leader and
    follower consistent within a frame (if B's follower is A then A's leader is B).
    """
    out = np.zeros(len(int_id), dtype=np.int64)
    has = np.flatnonzero(has_leader)
    if len(has) == 0:
        return out
    by = has[np.lexsort((-gap[has], lead_row[has]))]   # grouped by leader row, the smallest gap last
    rows = lead_row[by]
    last = np.ones(len(by), dtype=bool)
    last[:-1] = rows[1:] != rows[:-1]
    out[rows[last]] = int_id[by[last]]
    return out


def _read_back(file: IO[bytes]) -> str:
    file.seek(0)
    return file.read().decode("utf-8", errors="replace")


def empty_frame() -> dict[str, np.ndarray]:
    from lagat.schema import CANONICAL_DTYPES
    conv = {"string": object, "bool": bool}
    return {c: np.empty(0, dtype=conv.get(CANONICAL_DTYPES[c], CANONICAL_DTYPES[c])) for c in CANONICAL_COLUMNS}


class Simulation:
    """A steppable SUMO simulation of one scenario (one per process) on ``backend`` (``sumo_backend.BACKENDS``)."""

    def __init__(self, cfg: ScenarioConfig, out_dir: Path, stream: bool = True, ssm: bool = True,
                 backend: str = "libsumo") -> None:
        self.cfg = cfg
        self.backend = backend
        self.sumo = api(backend)           # libsumo or traci: refuses a backend that cannot run here
        self.out_dir = Path(out_dir)
        self.stream_enabled = stream
        self.ssm = ssm
        self.net_file = resolve_net(cfg.net)
        try:
            self.lane_map = load_lane_map(self.net_file)
        except NetworkError as exc:        # e.g. --net and --routes swapped, a .nod.xml, a truncated file
            raise SimulationStartError(f"{exc} (--net / the scenario's net must be a SUMO .net.xml)") from exc
        self.routes_file: Path | None = None
        self.stream: FrameStream | None = None
        self.step_index = 0
        self.seed = cfg.seed
        self.teleports = 0
        self.inserted = 0
        self.arrived = 0
        self.inserted_measured = 0
        self._running = False

    @property
    def location(self) -> str:
        return self.cfg.name

    @property
    def n_warmup_steps(self) -> int:
        return int(round(self.cfg.warmup_s / self.cfg.step_s))

    @property
    def n_steps(self) -> int:
        """Measured steps after the warm-up."""
        return int(round(self.cfg.duration_s / self.cfg.step_s))

    def _write_routes(self) -> Path:
        from sim_bridge.scenario import routes_xml
        if self.cfg.routes_file:
            path = Path(self.cfg.routes_file)
            problem = routes_file_problem(path)
            if problem:
                raise SimulationStartError(problem)
            return path
        path = self.out_dir / ROUTES_XML
        atomic_write_text(path, routes_xml(self.cfg))
        return path

    def start(self, seed: int | None = None) -> None:
        self.seed = self.cfg.seed if seed is None else int(seed)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.routes_file = self._write_routes()
        args = command(self.backend, sumo_args(self.cfg, self.net_file, self.routes_file, self.out_dir, self.seed,
                                               self.ssm))
        # a TraCI server inherits this fd 2 for its life: its later messages land here unread (they are in sumo.log)
        with tempfile.TemporaryFile() as captured:
            try:
                with stderr_into(captured.fileno()):
                    start_sumo(self.backend, args)
            except SUMO_ERRORS as exc:
                text = _read_back(captured)
                log = self.out_dir / SUMO_LOG
                with open(log, "a", encoding="utf-8") as f:   # SUMO's --log lacks its start errors
                    f.write(text.rstrip("\n") + "\n" if text else "")
                    if str(exc) not in text:
                        f.write(f"Error: {exc}\n")
                    f.write(f"command: {shlex.join(args)}\n")   # ~1,000 characters: it buried the cause in the line
                raise SimulationStartError(f"SUMO failed to start: {start_error(exc, text)} (SUMO's messages and "
                                           f"its command line are in {log})") from exc
            os.write(2, _read_back(captured).encode())   # its load-time warnings, where they would have gone
        if self.backend != "libsumo":        # collected without close(): its server quits, not at the process's end
            weakref.finalize(self, close_if_current, self.sumo.getConnection("default"))
        self._running = True
        global _ACTIVE, _API
        _ACTIVE, _API = weakref.ref(self), self.sumo
        self.stream = FrameStream(self.lane_map, self.location, f"seed{self.seed}", self.sumo)
        self.step_index = 0

    def advance(self) -> None:
        """One SUMO step without building a frame (warm-up, or SUMO-alone benchmarking)."""
        try:
            self.sumo.simulationStep()
        except SUMO_ERRORS as exc:
            # the time from the step count: a TraCI server that failed is gone, and cannot be asked its clock
            raise SimulationError(f"SUMO error at t={self.step_index * self.cfg.step_s:.1f}s: "
                                  f"{self._reason(exc)}") from exc
        _PENDING_MOVES.clear()
        sim = self.sumo.simulation
        departed = sim.getDepartedIDList()
        self.inserted += len(departed)
        if self.step_index >= self.n_warmup_steps:
            self.inserted_measured += len(departed)
        self.arrived += sim.getArrivedNumber()
        self.teleports += sim.getStartingTeleportNumber()
        if self.stream_enabled and departed:
            self.stream.on_departed(departed)
        self.step_index += 1

    def _reason(self, exc: Exception) -> str:
        """``exc``'s text; where a TraCI server quit ("Connection closed by SUMO."), SUMO's reason from its log too,
        which holds it alone."""
        if not isinstance(exc, traci.FatalTraCIError):
            return str(exc)
        with open(self.out_dir / SUMO_LOG, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 65536))
            tail = f.read().decode("utf-8", errors="replace")
        errors = [ln.removeprefix("Error:").strip() for ln in tail.splitlines() if ln.startswith("Error:")]
        return f"{exc} {errors[-1]}" if errors else str(exc)

    @property
    def superseded(self) -> bool:
        """True once another Simulation of this process started after this one (and so took SUMO over)."""
        return self._running and (_ACTIVE is None or _ACTIVE() is not self)

    def forget(self) -> None:
        """Drop a superseded simulation without closing SUMO: it runs the newer one now."""
        self._running = False

    @property
    def time(self) -> float:
        return self.sumo.simulation.getTime() if self._running else 0.0

    def step(self) -> dict[str, np.ndarray]:
        """Advance one step and return the canonical frame of that step."""
        self.advance()
        if not self.stream_enabled:
            return empty_frame()
        return self.stream.frame(self.step_index, self.time)

    def close(self) -> None:
        if self._running:
            try:
                self._apply_pending_moves()
                self.sumo.close()
            finally:
                self._running = False

    def _apply_pending_moves(self) -> None:
        """One more step when moves are still queued (a run stopped early between a rollout's moves and the next
        step): a queued move must not outlive this simulation (``move_to_xy``). This run's outputs are partial
        anyway; a run that ends normally queues none and takes no extra step."""
        if not _PENDING_MOVES:
            return
        try:
            self.sumo.simulationStep()
        except SUMO_ERRORS:
            pass                            # failed mid-run already; nothing better can be done before close
        _PENDING_MOVES.clear()

    def __enter__(self) -> "Simulation":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: SUMO's outputs in a run folder, each with what SUMO writes last, when it closes the file: the XML outputs' closing
#: tag, and the message log's (``--log``) end-of-simulation line — or, for a sumo server (TraCI) that stopped on an
#: error, its "Quitting (on error)." (libsumo writes the end line then too)
SUMO_OUTPUT_ENDS = {COLLISIONS_XML: (b"</collisions>",), SSM_XML: (b"</SSMLog>",),
                    SUMO_LOG: (b"Simulation ended at time: ", b"Quitting (on error).")}


def cut_short_outputs(out_dir: Path, tail_bytes: int = 4096) -> list[Path]:
    """SUMO's outputs in ``out_dir`` without their last words (``SUMO_OUTPUT_ENDS``) among their last ``tail_bytes``
    once SUMO has closed them. SUMO goes on silently where a write of its outputs fails (a full disk): a cut-short
    ssm.xml read as a whole one with fewer conflicts, a cut-short sumo.log as fewer emergency brakes."""
    cut = []
    for name, ends in SUMO_OUTPUT_ENDS.items():
        path = Path(out_dir) / name
        if path.is_file():
            with open(path, "rb") as f:
                f.seek(max(0, path.stat().st_size - tail_bytes))
                tail = f.read()
            if not any(end in tail for end in ends):
                cut.append(path)
    return cut


def speed_limit(lane_map: LaneMap) -> float:
    return float(lane_map.speed_limit) if math.isfinite(lane_map.speed_limit) else float("nan")
