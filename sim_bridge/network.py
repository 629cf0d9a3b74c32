"""Lane metadata and the canonical frame of a built SUMO network (``LaneMap``).

Everything the rest of the code needs to know about a site comes from the ``.net.xml``, never from per-site
Python: carriageways, the canonical (x, y) transform, lane numbers 1 = leftmost, lane roles.

Annotations read from the plain-XML sources (``<param>`` on edges / lanes, carried into the net by netconvert):
- edge ``lagat.carriageway`` (name), ``lagat.direction`` (1/2, the UTE Direction code), ``lagat.record``
  ("0" = outside the study area: simulated but not streamed or recorded);
- lane ``lagat.role`` in ``ROLES`` and ``lagat.ngsim_lane_id`` (the NGSIM Lane_ID, e.g. US-101 7 = on-ramp).

Unannotated networks (a user's own ``--net``) are inferred:
- carriageways = connected components of normal edges (via lane connections other than U-turns, which
  netconvert adds at a two-way road's dead ends), numbered by size;
- a lane is a ``merge`` lane when it ends without a successor while its edge continues (a lane drop), or
  when all its successors are merge lanes; a lane netconvert flags ``acceleration`` is ``acceleration``;
  where two edges of one carriageway join, the lanes of the narrower one are ``onramp``; where one splits,
  the narrower outgoing edge's lanes are ``offramp`` (a slip road that leaves and joins again: ``onramp``).
- lane numbers are geometric: the lane's lateral offset from the carriageway's left edge divided by the
  median lane width, taken at the lane's end nearer the road (a ramp at an angle is numbered where it joins
  or leaves, next to the lane it meets).

The canonical transform projects onto each carriageway's main travel direction (length-weighted mean of the
directions of its ``main`` lanes, so a ramp at an angle does not tilt it): x from the carriageway's upstream
end, y from the main road's left edge increasing to the right. That is exact for straight (or straightened)
sites. A carriageway whose main lanes drift across that axis by more than half a lane is bent: it gets a
road-following frame (``Carriageway.frame``, a ``RoadFrame`` along its main road's left edge: x = arc length,
y = distance to the right of it), and its lane numbers are read in that frame. Every conversion goes through
``LaneMap.to_canonical`` / ``to_sumo`` / ``heading`` (the frame stream's vectorised gather for straight
carriageways, then ``follow_bends``), so straight sites keep the straight projection bit for bit.
"""
from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from sim_bridge.road_frame import RoadFrame, drop_degenerate, miter_normals

log = logging.getLogger(__name__)

MERGE_ROLES = frozenset({"merge", "acceleration", "onramp", "offramp", "auxiliary", "diverge"})
ROLES = MERGE_ROLES | {"main"}
_JOINT_TOL = 0.25   # m: two edges' left road borders closer than this at a node are one vertex


# columns of LaneMap.lane_table (one row per lane + a sentinel row for unknown lanes)
(LT_CW, LT_LANE, LT_LANE_COUNT, LT_MERGE, LT_RECORD, LT_AX, LT_AY, LT_LX, LT_LY, LT_O_ALONG,
 LT_LEFT_EDGE) = range(11)


class NetworkError(ValueError):
    """The network cannot be read or its lagat annotations are invalid (message names file, edge/lane, key)."""


@dataclass(frozen=True)
class Carriageway:
    """One travel direction of a site, with its canonical frame (the straight projection below, or ``frame``)."""
    index: int
    name: str
    direction: int              # UTE Direction code (1, 2, ...)
    origin: np.ndarray          # SUMO (x, y) of the upstream end's projection origin
    along: np.ndarray           # unit travel direction
    left: np.ndarray            # unit normal pointing to the left of travel
    left_edge: float            # max lateral (· left) of the left road edge
    lane_count: int             # max canonical lane number
    speed_limit: float          # max lane speed (m/s) of recorded lanes
    length: float               # extent along travel (m) of recorded lanes
    frame: RoadFrame | None = None   # a bent carriageway's road-following frame (replaces the projection)


@dataclass(frozen=True)
class LaneInfo:
    lane_id: str
    carriageway: int
    lane: int                   # canonical lane number, 1 = leftmost
    role: str                   # "main" or one of MERGE_ROLES
    record: bool                # inside the study area

    @property
    def is_merge(self) -> bool:
        return self.role in MERGE_ROLES


@dataclass
class LaneMap:
    """Lookup from SUMO lane ids (internal ones included) to canonical lane metadata."""
    net_file: Path
    carriageways: list[Carriageway]
    lanes: dict[str, LaneInfo]
    annotated: bool
    _index: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        ids = list(self.lanes)
        self._index = {lid: i for i, lid in enumerate(ids)}
        self.lane_index_get = self._index.get      # lane id -> row (hot path: one dict lookup per vehicle)
        infos = [self.lanes[i] for i in ids]
        self.lane_carriageway = np.array([i.carriageway for i in infos], dtype=np.int64)
        self.lane_number = np.array([i.lane for i in infos], dtype=np.int64)
        self.lane_is_merge = np.array([i.is_merge for i in infos], dtype=bool)
        self.lane_record = np.array([i.record for i in infos], dtype=bool)
        cw = self.carriageways
        self.cw_origin = np.array([c.origin for c in cw], dtype=float).reshape(-1, 2)
        self.cw_along = np.array([c.along for c in cw], dtype=float).reshape(-1, 2)
        self.cw_left = np.array([c.left for c in cw], dtype=float).reshape(-1, 2)
        self.cw_left_edge = np.array([c.left_edge for c in cw], dtype=float)
        self.cw_lane_count = np.array([c.lane_count for c in cw], dtype=np.int64)
        # per-lane float table with everything the hot path needs, so a frame is one gather + arithmetic
        c = self.lane_carriageway
        table = np.column_stack([
            c, self.lane_number, self.cw_lane_count[c], self.lane_is_merge, self.lane_record,
            self.cw_along[c, 0], self.cw_along[c, 1], self.cw_left[c, 0], self.cw_left[c, 1],
            np.einsum("ij,ij->i", self.cw_origin[c], self.cw_along[c]), self.cw_left_edge[c],
        ]).astype(float)
        self.lane_table = np.vstack([table, np.zeros((1, table.shape[1]))])   # last row: unknown lane
        self.bent = {c.index: c.frame for c in cw if c.frame is not None}     # carriageway -> RoadFrame

    def to_canonical(self, xy: np.ndarray, cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SUMO (x, y) [N,2] on carriageways ``cw`` [N] → canonical (x along travel, y from the left edge)."""
        rel = xy - self.cw_origin[cw]
        x = np.einsum("ij,ij->i", rel, self.cw_along[cw])
        y = self.cw_left_edge[cw] - np.einsum("ij,ij->i", xy, self.cw_left[cw])
        return self.follow_bends(xy, cw, x, y)

    def follow_bends(self, xy: np.ndarray, cw: np.ndarray, x: np.ndarray,
                     y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Canonical (x, y) of the straight projection with the rows on bent carriageways replaced by their
        road-following frame (in place; a no-op on a site without bends)."""
        for frame, rows in self._on_bends(cw):
            x[rows], y[rows] = frame.to_frame(xy[rows])
        return x, y

    def to_sumo(self, x: np.ndarray, y: np.ndarray, cw: np.ndarray) -> np.ndarray:
        """Inverse of ``to_canonical``: canonical (x, y) [N] on carriageways ``cw`` → SUMO (x, y) [N, 2]."""
        xy = (self.cw_origin[cw] + x[:, None] * self.cw_along[cw]
              + (self.cw_left_edge[cw] - y)[:, None] * self.cw_left[cw])
        for frame, rows in self._on_bends(cw):
            xy[rows] = frame.to_xy(x[rows], y[rows])
        return xy

    def heading(self, x: np.ndarray, cw: np.ndarray) -> np.ndarray:
        """Unit travel direction [N, 2] in SUMO coordinates at canonical x on carriageways ``cw``."""
        out = self.cw_along[cw]
        for frame, rows in self._on_bends(cw):
            out[rows] = frame.heading(x[rows])
        return out

    def _on_bends(self, cw: np.ndarray) -> Iterator[tuple[RoadFrame, np.ndarray]]:
        """(frame, row mask) of each bent carriageway that some of the rows of ``cw`` lie on."""
        for c, frame in self.bent.items():
            rows = cw == c
            if rows.any():
                yield frame, rows

    @property
    def speed_limit(self) -> float:
        return max(c.speed_limit for c in self.carriageways)

    @property
    def two_way(self) -> bool:
        return len(self.carriageways) > 1

    def recording_suffix(self, cw_index: int) -> str:
        """'' on a one-way site, '_<carriageway name>' on a two-way one (scenes never mix directions)."""
        return f"_{self.carriageways[cw_index].name}" if self.two_way else ""

    def carriageway_of(self, recording: str) -> Carriageway:
        """The carriageway whose frames a recording (``seed<N>`` + ``recording_suffix``) holds: the one of the
        longest suffix it ends with (a one-way site's only one)."""
        ends = [c for c in self.carriageways if recording.endswith(self.recording_suffix(c.index))]
        if not ends:
            raise KeyError(f"recording {recording!r} names no carriageway of {self.net_file}")
        return max(ends, key=lambda c: len(self.recording_suffix(c.index)))


def _chord(shape: np.ndarray, degenerate: tuple[float, float]) -> np.ndarray:
    """Unit vector from the first to the last point of a centre line [P, 2] (its segments summed), or
    ``degenerate`` where the two coincide: the caller's choice, +x for the frame's axis (where such a lane also
    weighs nothing), zero in ``_through_edge`` (an edge without a course votes for no alignment)."""
    total = np.diff(shape, axis=0).sum(axis=0)
    norm = np.linalg.norm(total)
    return total / norm if norm > 0 else np.array(degenerate, dtype=float)


def _lane_offset(ends: np.ndarray, road_width: float) -> float:
    """Lateral offset of a lane's centre line from the road's left edge, at the end of the lane nearer the road
    (``ends``: canonical y of its two ends; a ramp is numbered where it joins or leaves the road, not half-way
    along its approach)."""
    off_road = np.maximum(0.0, np.maximum(-ends, ends - road_width))
    return float(ends[int(np.argmin(off_road))])


def _main_chain(road: list) -> list:
    """The main road's edges from upstream to downstream: the longest chain of main edges linked by
    through connections (at a fork, the branch with more main lanes)."""
    lanes_of: dict = {}
    for ln in road:
        lanes_of.setdefault(ln.getEdge(), []).append(ln)
    nxt = {e: sorted((o for o, conns in e.getOutgoing().items() if o in lanes_of and _through(conns)),
                     key=lambda o: (-len(lanes_of[o]), -o.getLength(), o.getID())) for e in lanes_of}
    heads = {e for e in lanes_of} - {o for outs in nxt.values() for o in outs}

    def walk(e) -> list:
        chain = [e]
        while nxt[chain[-1]] and nxt[chain[-1]][0] not in chain:
            chain.append(nxt[chain[-1]][0])
        return chain

    starts = sorted(heads or lanes_of, key=lambda e: e.getID())   # a ring road has no head: any edge
    return max((walk(e) for e in starts), key=lambda c: sum(e.getLength() for e in c))


def _left_edge_line(road: list, shapes: dict[str, np.ndarray]) -> np.ndarray:
    """The main road's left edge [P, 2]: along its chain of edges, the left border of each edge's leftmost
    main lane (its centre line offset by half its width)."""
    parts = []
    for e in _main_chain(road):
        lane = max((ln for ln in road if ln.getEdge() is e), key=lambda ln: ln.getIndex())
        shape = drop_degenerate(shapes[lane.getID()])
        part = shape + lane.getWidth() / 2 * miter_normals(shape)
        if parts and np.hypot(*(part[0] - parts[-1][-1])) < _JOINT_TOL:
            # edges meeting without a junction between them: their borders' ends coincide but for netconvert's
            # rounding and the turn between the end segments; a stub segment there (often pointing backwards)
            # would fold the frame, so the two ends become one vertex
            part = np.vstack([(part[0] + parts[-1][-1]) / 2, part[1:]])
            parts[-1] = parts[-1][:-1]
        parts.append(part)
    return np.vstack(parts)


def _through(conns: list) -> list:
    """The connections that are not U-turns (netconvert adds turnarounds, e.g. at a two-way road's dead ends)."""
    return [c for c in conns if c.getDirection() not in ("t", "T")]


def _components(edges: list, edge_index: dict[str, int]) -> list[int]:
    """Connected components of normal edges linked by outgoing connections (union-find)."""
    parent = list(range(len(edges)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, e in enumerate(edges):
        for to_edge, conns in e.getOutgoing().items():
            if not _through(conns):    # a U-turn joins the two directions of a road: not one carriageway
                continue
            j = edge_index.get(to_edge.getID())
            if j is not None:
                parent[find(i)] = find(j)
    return [find(i) for i in range(len(edges))]


def _through_edge(group: list, other_side: list):
    """The road among edges that join (or split) at a node: the one with the most lanes; among equally wide ones,
    the one most nearly in line with the edges on the node's other side (a ramp meets the road at an angle),
    then the longest. By lanes and length alone, a 2-lane on-ramp longer than the road's 2-lane edge upstream
    of the node was taken for the road, and the road's lanes became 'onramp' (is_merge_lane on the main road)."""
    most = max(e.getLaneNumber() for e in group)
    chord = {e: _chord(np.asarray(e.getShape(), dtype=float)[:, :2], (0.0, 0.0)) for e in (*group, *other_side)}
    ref = sum((chord[e] * e.getLaneNumber() for e in other_side), np.zeros(2))
    return max((e for e in group if e.getLaneNumber() == most),
               key=lambda e: (round(float(chord[e] @ ref), 6), e.getLength()))


def _infer_roles(edges: list, cw_of_edge: dict[str, int]) -> dict[str, str]:
    """Roles of lanes in an unannotated network (rules in the module docstring)."""
    roles: dict[str, str] = {}
    for e in edges:
        for lane in e.getLanes():
            if lane.isAccelerationLane():
                roles[lane.getID()] = "acceleration"
    for e in edges:   # lane drops: lane ends while its edge continues (a U-turn is no continuation)
        if not any(_through(conns) for conns in e.getOutgoing().values()):
            continue
        for lane in e.getLanes():
            if not _through(lane.getOutgoing()):
                roles[lane.getID()] = "merge"
    for _ in range(8):  # lanes that only lead into merge lanes are merge lanes too
        changed = False
        for e in edges:
            for lane in e.getLanes():
                outs = [c.getToLane().getID() for c in _through(lane.getOutgoing())]
                if outs and lane.getID() not in roles and all(roles.get(o) == "merge" for o in outs):
                    roles[lane.getID()] = "merge"
                    changed = True
        if not changed:
            break
    for lane_id, role in _ramp_roles(edges, cw_of_edge).items():
        roles.setdefault(lane_id, role)
    return roles


def _ramp_roles(edges: list, cw_of_edge: dict[str, int]) -> dict[str, str]:
    """``onramp`` / ``offramp`` lanes: the narrower edges joining / leaving a carriageway at a node. A slip road
    that leaves the road and joins it again is both; it is an on-ramp, since it ends in a merge (taking the
    first node visited made it follow the node set's memory-address order: another role in each process)."""
    found: dict[str, dict[str, str]] = {"onramp": {}, "offramp": {}}
    nodes = {e.getToNode() for e in edges} | {e.getFromNode() for e in edges}
    for node, cw in ((n, c) for n in nodes for c in set(cw_of_edge.values())):
        # per carriageway: at a node both directions of a road pass, the other direction is no ramp
        inc = [e for e in node.getIncoming() if cw_of_edge.get(e.getID()) == cw]
        out = [e for e in node.getOutgoing() if cw_of_edge.get(e.getID()) == cw]
        for group, role in ((inc, "onramp"), (out, "offramp")):
            if len(group) < 2:
                continue
            widest = _through_edge(group, out if role == "onramp" else inc)
            found[role].update((lane.getID(), role) for e in group if e is not widest for lane in e.getLanes())
    return {**found["offramp"], **found["onramp"]}


def load_lane_map(net_file: str | Path) -> LaneMap:
    """Read a built ``.net.xml`` into a ``LaneMap`` (annotations if present, else inference)."""
    import sumolib  # local import: only sim_bridge touches SUMO tooling

    net_file = Path(net_file)
    if not net_file.is_file():
        raise NetworkError(f"{net_file}: network file not found")
    try:
        net = sumolib.net.readNet(str(net_file), withInternal=True)
    except Exception as exc:  # sumolib raises plain exceptions on malformed XML
        raise NetworkError(f"{net_file}: cannot read network: {exc}") from exc
    edges = [e for e in net.getEdges(withInternal=False) if e.getFunction() == ""]
    if not edges:
        raise NetworkError(f"{net_file}: network has no normal edges")
    annotated = any("lagat.carriageway" in e.getParams() for e in edges)

    # carriageway grouping
    cw_key: dict[str, str] = {}
    if annotated:
        for e in edges:
            name = e.getParams().get("lagat.carriageway")
            if name is None:
                raise NetworkError(f"{net_file}: edge {e.getID()!r} lacks param 'lagat.carriageway' "
                                   "(annotate every edge or none)")
            cw_key[e.getID()] = name
    else:
        comp = _components(edges, {e.getID(): i for i, e in enumerate(edges)})
        sizes: dict[int, float] = {}
        for e, c in zip(edges, comp):
            sizes[c] = sizes.get(c, 0.0) + e.getLength() * e.getLaneNumber()
        order = sorted(sizes, key=lambda c: -sizes[c])
        for e, c in zip(edges, comp):
            cw_key[e.getID()] = f"cw{order.index(c) + 1}"
    names = list(dict.fromkeys(cw_key[e.getID()] for e in edges))
    if annotated:
        def direction_of(name: str) -> int:
            vals = {e.getParams().get("lagat.direction") for e in edges if cw_key[e.getID()] == name}
            vals.discard(None)
            if len(vals) > 1:
                raise NetworkError(f"{net_file}: carriageway {name!r} has conflicting lagat.direction {sorted(vals)}")
            if not vals:
                return names.index(name) + 1
            val = vals.pop()
            if not val.isdigit() or int(val) < 1:
                raise NetworkError(f"{net_file}: carriageway {name!r}: lagat.direction={val!r} is not an int >= 1")
            return int(val)
        names.sort(key=direction_of)
    cw_index = {n: i for i, n in enumerate(names)}
    cw_of_edge = {eid: cw_index[n] for eid, n in cw_key.items()}

    roles = {} if annotated else _infer_roles(edges, cw_of_edge)
    carriageways: list[Carriageway] = []
    lanes: dict[str, LaneInfo] = {}
    for ci, name in enumerate(names):
        cw_edges = [e for e in edges if cw_of_edge[e.getID()] == ci]
        rec = {e.getID(): e.getParams().get("lagat.record", "1") != "0" for e in cw_edges}
        cw_lanes = [ln for e in cw_edges for ln in e.getLanes()]
        shapes = {ln.getID(): np.asarray(ln.getShape(), dtype=float)[:, :2] for ln in cw_lanes}
        role_of = {ln.getID(): ln.getParams().get("lagat.role", roles.get(ln.getID(), "main")) for ln in cw_lanes}
        for lid, role in role_of.items():
            if role not in ROLES:
                raise NetworkError(f"{net_file}: lane {lid!r}: lagat.role={role!r} is not one of {sorted(ROLES)}")
        ref_lanes = [ln for ln in cw_lanes if rec[ln.getEdge().getID()]] or cw_lanes
        # the frame follows the main road: a ramp joining at an angle must not tilt it or move its left edge
        road = [ln for ln in ref_lanes if role_of[ln.getID()] == "main"] or ref_lanes
        mean_dir = sum(_chord(s, (1.0, 0.0)) * float(np.linalg.norm(np.diff(s, axis=0), axis=1).sum())
                       for s in (shapes[ln.getID()] for ln in road))   # weighted by each lane's length
        along = mean_dir / np.linalg.norm(mean_dir)
        left = np.array([-along[1], along[0]])
        pts = np.vstack([shapes[ln.getID()] for ln in ref_lanes])
        proj = pts @ along
        origin = along * proj.min()
        extent = float(proj.max() - proj.min())
        left_edge = max(float((shapes[ln.getID()] @ left).max()) + ln.getWidth() / 2 for ln in road)
        width = float(np.median([ln.getWidth() for ln in cw_lanes]))
        road_width = max(left_edge - float((shapes[ln.getID()] @ left).min()) + ln.getWidth() / 2 for ln in road)
        widest = max(sum(x.getWidth() for x in e.getLanes()) for e in {ln.getEdge() for ln in road})
        # a main road drifting across the axis by more than half a lane is bent: it gets a road-following frame
        frame = _bent_frame(net_file, name, road, shapes, pts, widest) if road_width > widest + width / 2 else None

        def across(points: np.ndarray) -> np.ndarray:
            """Canonical y of SUMO points: distance to the right of the main road's left edge."""
            return left_edge - points @ left if frame is None else frame.to_frame(points)[1]

        if frame is not None:
            extent = float(frame.to_frame(pts)[0].max())
            road_width = max(float(across(shapes[ln.getID()]).max()) + ln.getWidth() / 2 for ln in road)
        numbers: dict[str, int] = {}
        for ln in cw_lanes:
            params = ln.getParams()
            if "lagat.ngsim_lane_id" in params:
                raw = params["lagat.ngsim_lane_id"]
                if not raw.isdigit() or int(raw) < 1:
                    raise NetworkError(f"{net_file}: lane {ln.getID()!r}: lagat.ngsim_lane_id={raw!r} is not an int >= 1")
                numbers[ln.getID()] = int(raw)
            else:
                offset = _lane_offset(across(shapes[ln.getID()][[0, -1]]), road_width) - ln.getWidth() / 2
                numbers[ln.getID()] = max(1, int(round(offset / width)) + 1)
            lanes[ln.getID()] = LaneInfo(ln.getID(), ci, numbers[ln.getID()], role_of[ln.getID()],
                                         rec[ln.getEdge().getID()])
        rec_lanes = [ln for ln in cw_lanes if rec[ln.getEdge().getID()]] or cw_lanes
        direction = int(cw_edges[0].getParams().get("lagat.direction", ci + 1)) if annotated else ci + 1
        carriageways.append(Carriageway(
            index=ci, name=name, direction=direction, origin=origin, along=along, left=left,
            left_edge=left_edge, lane_count=max(numbers.values()),
            speed_limit=max(ln.getSpeed() for ln in rec_lanes), length=extent, frame=frame))

    # internal (junction) lanes inherit the metadata of the lane they come from: SUMO puts a vehicle on the lane
    # of its front, so on a junction lane that moves over into a lane of another number (a lane added or
    # dropped) its centre, half a length behind, is nearer the lane it comes from for most of the way; the
    # later parts of a split junction lane (no normal lane's via) take the lane they lead to
    for e in edges:
        for ln in e.getLanes():
            for conn in ln.getOutgoing():
                via = conn.getViaLaneID()
                if via and via not in lanes:
                    lanes[via] = LaneInfo(via, *_fields_after_id(lanes[ln.getID()]))
    for e in net.getEdges(withInternal=True):
        if e.getFunction() != "internal":
            continue
        for ln in e.getLanes():
            if ln.getID() in lanes:
                continue
            for conn in ln.getOutgoing():
                target = lanes.get(conn.getToLane().getID())
                if target is not None:
                    lanes[ln.getID()] = LaneInfo(ln.getID(), *_fields_after_id(target))
                    break
    return LaneMap(net_file=net_file, carriageways=carriageways, lanes=lanes, annotated=annotated)


def role_notes(lane_map: LaneMap) -> list[str]:
    """Lines for the user about the roles inferred for an unannotated network: where no lane came out as a merge,
    acceleration or ramp lane, every vehicle has ``is_merge_lane`` False and the lane-aware model sees no merging
    edge, which a run's figures do not show; a ramp the rules cannot see (no lane ending while its road goes on,
    no narrower edge joining) is then set with a ``lagat.role`` lane param. Annotated networks: none."""
    if lane_map.annotated or any(info.is_merge for info in lane_map.lanes.values()):
        return []
    return [f"{lane_map.net_file}: no merge, acceleration or ramp lane found (no lane ends while its road goes on, "
            "no narrower edge joins or leaves the road): every lane is 'main' and is_merge_lane is False for every "
            "vehicle; if the network has one, give its lanes a role in the edge file netconvert reads, e.g. "
            '<lane index="0"><param key="lagat.role" value="onramp"/></lane> (README, "Sites and scenarios")']


def _bent_frame(net_file: Path, name: str, road: list, shapes: dict[str, np.ndarray], pts: np.ndarray,
                widest: float) -> RoadFrame:
    """The road-following frame of a bent carriageway, x = 0 at the upstream end of its lanes' points ``pts``;
    warns where the bend is too sharp for it to be one-to-one across the road."""
    frame = RoadFrame(_left_edge_line(road, shapes))
    frame = frame.shifted(float(frame.to_frame(pts)[0].min()))
    if frame.reach < widest:
        warnings.warn(f"{net_file}: carriageway {name!r} bends so sharply that its road-following frame folds "
                      f"{frame.reach:.1f} m right of the left road edge, inside its {widest:.1f} m cross-section: "
                      "x and y of vehicles beyond that are taken from the nearest segment of the road's left "
                      "edge and may jump", stacklevel=3)
    log.info("%s: carriageway %r bends (its main lanes drift across a straight axis): canonical x, y and lane "
             "numbers follow its left road edge", net_file, name)
    return frame


def _fields_after_id(info: LaneInfo) -> tuple[int, int, str, bool]:
    return info.carriageway, info.lane, info.role, info.record
