"""Tiny SUMO networks built inside the closed-loop tests with netconvert (not one of the project's sites)."""
from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np
import sumolib


def _netconvert(folder: Path, stem: str, turnarounds: bool = False) -> Path:
    """``<stem>.net.xml`` from the plain-XML files ``<stem>.nod/.edg[/.con].xml`` in ``folder``, frame kept
    (``turnarounds``: netconvert's default U-turns, as a user's own build would have them)."""
    net = folder / f"{stem}.net.xml"
    con = folder / f"{stem}.con.xml"
    subprocess.run([sumolib.checkBinary("netconvert"), "-n", str(folder / f"{stem}.nod.xml"),
                    "-e", str(folder / f"{stem}.edg.xml"), *(["-x", str(con)] if con.is_file() else []),
                    "-o", str(net), "--no-turnarounds", str(not turnarounds).lower(),
                    "--offset.disable-normalization", "true"],
                   check=True, capture_output=True)
    return net


def build_two_way_net(folder: Path, turnarounds: bool = True) -> Path:
    """A straight two-way road along x, 2 lanes per direction, each direction two 300 m edges (e1 e2 east,
    w1 w2 west) meeting at node b; with ``turnarounds`` netconvert adds U-turns at both dead ends."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "two.nod.xml").write_text(
        '<nodes>\n  <node id="a" x="0" y="0"/> <node id="b" x="300" y="0"/> <node id="c" x="600" y="0"/>\n</nodes>\n')
    (folder / "two.edg.xml").write_text(
        '<edges>\n'
        '  <edge id="e1" from="a" to="b" numLanes="2" speed="27"/> <edge id="e2" from="b" to="c" numLanes="2" speed="27"/>\n'
        '  <edge id="w1" from="c" to="b" numLanes="2" speed="27"/> <edge id="w2" from="b" to="a" numLanes="2" speed="27"/>\n'
        '</edges>\n')
    return _netconvert(folder, "two", turnarounds=turnarounds)


def build_lane_drop_net(folder: Path, length_2lane: float = 300.0, length_1lane: float = 200.0) -> Path:
    """A straight road: 2 lanes for ``length_2lane`` m, then the left lane ends (a lane drop), 1 lane after."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "drop.nod.xml").write_text(
        '<nodes>\n'
        '  <node id="a" x="0" y="0"/>\n'
        f'  <node id="b" x="{length_2lane}" y="0"/>\n'
        f'  <node id="c" x="{length_2lane + length_1lane}" y="0"/>\n'
        '</nodes>\n')
    (folder / "drop.edg.xml").write_text(
        '<edges>\n'
        '  <edge id="e1" from="a" to="b" numLanes="2" speed="25"/>\n'
        '  <edge id="e2" from="b" to="c" numLanes="1" speed="25"/>\n'
        '</edges>\n')
    (folder / "drop.con.xml").write_text(
        '<connections>\n  <connection from="e1" to="e2" fromLane="0" toLane="0"/>\n</connections>\n')
    return _netconvert(folder, "drop")


def write_flow_routes(path: Path, vehs_per_hour: float = 2400.0, end: float = 200.0) -> Path:
    path.write_text(
        '<routes>\n'
        '  <vType id="car" length="4.5" width="1.8" minGap="1.5" accel="2.6" decel="4.5" sigma="0.5" tau="0.8"'
        ' speedFactor="normc(1,0.1,0.7,1.3)" lcAssertive="2"/>\n'
        '  <route id="r" edges="e1 e2"/>\n'
        f'  <flow id="f" type="car" route="r" begin="0" end="{end:g}" vehsPerHour="{vehs_per_hour:g}"'
        ' departLane="random" departSpeed="desired"/>\n'
        '</routes>\n')
    return path


def build_single_lane_net(folder: Path, length: float = 1500.0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "one.nod.xml").write_text(
        f'<nodes>\n  <node id="a" x="0" y="0"/>\n  <node id="b" x="{length}" y="0"/>\n</nodes>\n')
    (folder / "one.edg.xml").write_text(
        '<edges>\n  <edge id="e" from="a" to="b" numLanes="1" speed="30"/>\n</edges>\n')
    return _netconvert(folder, "one")


def write_rear_end_routes(path: Path, follower_depart: float = 20.0) -> Path:
    """A slow leader (10 m/s) and a fast follower (25 m/s) that reacts only once a second and brakes late and
    hard: SUMO's SSM device logs a rear-end conflict (min TTC about 1.1 s at t = 33 s)."""
    path.write_text(
        '<routes>\n'
        '  <vType id="slow" length="4.5" width="1.8" minGap="2" maxSpeed="10" sigma="0" accel="2" decel="4.5"/>\n'
        '  <vType id="fast" length="4.5" width="1.8" minGap="0.5" maxSpeed="25" sigma="0" accel="3" decel="9"'
        ' tau="0.3" actionStepLength="1.0"/>\n'
        '  <route id="r" edges="e"/>\n'
        '  <vehicle id="leader" type="slow" route="r" depart="0" departSpeed="max"/>\n'
        f'  <vehicle id="follower" type="fast" route="r" depart="{follower_depart:g}" departSpeed="max"/>\n'
        '</routes>\n')
    return path


def write_blocked_routes(path: Path) -> Path:
    """Both lanes of the lane-drop net blocked by stopped vehicles at 250 m and a flow queueing behind them:
    with a 1 s time-to-teleport SUMO teleports queued vehicles past the blockage, some within one step."""
    path.write_text(
        '<routes>\n'
        '  <vType id="car" length="5" minGap="2" sigma="0"/>\n'
        '  <route id="r" edges="e1 e2"/>\n'
        '  <vehicle id="blocker0" type="car" route="r" depart="0" departSpeed="max">'
        '<stop lane="e1_0" endPos="250" duration="200"/></vehicle>\n'
        '  <vehicle id="blocker1" type="car" route="r" depart="0" departLane="1" departSpeed="max">'
        '<stop lane="e1_1" endPos="250" duration="200"/></vehicle>\n'
        '  <flow id="f" type="car" route="r" begin="1" end="30" period="1.5" departSpeed="max"/>\n'
        '</routes>\n')
    return path


def build_angled_ramps_net(folder: Path) -> Path:
    """A straight 2-lane road along x with a 1-lane on-ramp joining at an angle into a 3-lane section whose
    right lane ends, and a 1-lane off-ramp leaving at an angle further on (ramps 60 m off the road at their far
    ends): the frame must follow the road, not the ramps."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "ramps.nod.xml").write_text(
        '<nodes>\n'
        '  <node id="a" x="0" y="0"/> <node id="b" x="300" y="0"/> <node id="c" x="500" y="0"/>\n'
        '  <node id="d" x="800" y="0"/> <node id="e" x="1100" y="0"/>\n'
        '  <node id="r" x="100" y="-60"/> <node id="s" x="1000" y="-60"/>\n'
        '</nodes>\n')
    (folder / "ramps.edg.xml").write_text(
        '<edges>\n'
        '  <edge id="m1" from="a" to="b" numLanes="2" speed="27.8"/>\n'
        '  <edge id="on" from="r" to="b" numLanes="1" speed="22.2"/>\n'
        '  <edge id="m2" from="b" to="c" numLanes="3" speed="27.8"/>\n'
        '  <edge id="m3" from="c" to="d" numLanes="2" speed="27.8"/>\n'
        '  <edge id="m4" from="d" to="e" numLanes="2" speed="27.8"/>\n'
        '  <edge id="off" from="d" to="s" numLanes="1" speed="22.2"/>\n'
        '</edges>\n')
    (folder / "ramps.con.xml").write_text(
        '<connections>\n'
        '  <connection from="m1" to="m2" fromLane="0" toLane="1"/> <connection from="m1" to="m2" fromLane="1" toLane="2"/>\n'
        '  <connection from="on" to="m2" fromLane="0" toLane="0"/>\n'
        '  <connection from="m2" to="m3" fromLane="1" toLane="0"/> <connection from="m2" to="m3" fromLane="2" toLane="1"/>\n'
        '  <connection from="m3" to="m4" fromLane="0" toLane="0"/> <connection from="m3" to="m4" fromLane="1" toLane="1"/>\n'
        '  <connection from="m3" to="off" fromLane="0" toLane="0"/>\n'
        '</connections>\n')
    return _netconvert(folder, "ramps")


def build_slip_road_net(folder: Path) -> Path:
    """A straight 3-lane road a→b→c→d with a 1-lane slip road ``s`` that leaves it at b and joins it again at
    c (bowed 20 m off the road): at b the narrower outgoing edge, at c the narrower incoming one."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "slip.nod.xml").write_text(
        '<nodes>\n  <node id="a" x="0" y="0"/> <node id="b" x="300" y="0"/> <node id="c" x="600" y="0"/>'
        ' <node id="d" x="900" y="0"/>\n</nodes>\n')
    (folder / "slip.edg.xml").write_text(
        '<edges>\n'
        '  <edge id="e1" from="a" to="b" numLanes="3" speed="27"/> <edge id="e2" from="b" to="c" numLanes="3" speed="27"/>\n'
        '  <edge id="s" from="b" to="c" numLanes="1" speed="20" shape="300,0 350,-20 550,-20 600,0"/>\n'
        '  <edge id="e3" from="c" to="d" numLanes="3" speed="27"/>\n'
        '</edges>\n')
    return _netconvert(folder, "slip")


def build_added_lane_net(folder: Path) -> Path:
    """A straight 2-lane edge e1 into a 3-lane edge e2 whose new lane is on the right: e1's right lane continues
    straight into e2_1 and also drifts over into the added lane e2_0 (3.2 m across the junction), which leads
    to a 1-lane off-ramp; e2's other lanes continue on the 2-lane e3. Flows along e1 e2 off and e1 e2 e3."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "add.nod.xml").write_text(
        '<nodes>\n  <node id="a" x="0" y="0"/> <node id="b" x="300" y="0"/> <node id="c" x="600" y="0"/>\n'
        '  <node id="d" x="900" y="0"/> <node id="o" x="800" y="-60"/>\n</nodes>\n')
    (folder / "add.edg.xml").write_text(
        '<edges>\n'
        '  <edge id="e1" from="a" to="b" numLanes="2" speed="27"/> <edge id="e2" from="b" to="c" numLanes="3" speed="27"/>\n'
        '  <edge id="e3" from="c" to="d" numLanes="2" speed="27"/> <edge id="off" from="c" to="o" numLanes="1" speed="20"/>\n'
        '</edges>\n')
    (folder / "add.con.xml").write_text(
        '<connections>\n'
        '  <connection from="e1" to="e2" fromLane="0" toLane="0"/> <connection from="e1" to="e2" fromLane="0" toLane="1"/>\n'
        '  <connection from="e1" to="e2" fromLane="1" toLane="2"/>\n'
        '  <connection from="e2" to="e3" fromLane="1" toLane="0"/> <connection from="e2" to="e3" fromLane="2" toLane="1"/>\n'
        '  <connection from="e2" to="off" fromLane="0" toLane="0"/>\n'
        '</connections>\n')
    (folder / "add.rou.xml").write_text(
        '<routes>\n'
        '  <vType id="car" length="4.5" width="1.8" minGap="1.5" sigma="0.5"/>\n'
        '  <route id="off" edges="e1 e2 off"/> <route id="on" edges="e1 e2 e3"/>\n'
        '  <flow id="off" type="car" route="off" begin="0" end="40" vehsPerHour="1200" departLane="random"'
        ' departSpeed="desired"/>\n'
        '  <flow id="on" type="car" route="on" begin="0" end="40" vehsPerHour="600" departLane="random"'
        ' departSpeed="desired"/>\n'
        '</routes>\n')
    return _netconvert(folder, "add")


def build_wide_ramp_net(folder: Path) -> Path:
    """A 2-lane road along x whose edge ``up`` (200 m) meets a 2-lane on-ramp ``ramp`` (about 320 m, at an angle
    of about 22 degrees: longer than the road's edge) at node b; the 4-lane ``acc`` after it loses the ramp's
    two lanes at c, and the road goes on as the 2-lane ``down``."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "wide.nod.xml").write_text(
        '<nodes>\n  <node id="a" x="200" y="0"/> <node id="b" x="400" y="0"/> <node id="c" x="650" y="0"/>\n'
        '  <node id="d" x="1100" y="0"/> <node id="r" x="100" y="-120"/>\n</nodes>\n')
    (folder / "wide.edg.xml").write_text(
        '<edges>\n'
        '  <edge id="up" from="a" to="b" numLanes="2" speed="27.8"/> <edge id="ramp" from="r" to="b" numLanes="2" speed="22.2"/>\n'
        '  <edge id="acc" from="b" to="c" numLanes="4" speed="27.8"/> <edge id="down" from="c" to="d" numLanes="2" speed="27.8"/>\n'
        '</edges>\n')
    (folder / "wide.con.xml").write_text(
        '<connections>\n'
        '  <connection from="up" to="acc" fromLane="0" toLane="2"/> <connection from="up" to="acc" fromLane="1" toLane="3"/>\n'
        '  <connection from="ramp" to="acc" fromLane="0" toLane="0"/> <connection from="ramp" to="acc" fromLane="1" toLane="1"/>\n'
        '  <connection from="acc" to="down" fromLane="2" toLane="0"/> <connection from="acc" to="down" fromLane="3" toLane="1"/>\n'
        '</connections>\n')
    return _netconvert(folder, "wide")


def write_ramps_routes(path: Path, main_per_hour: float = 600.0, ramp_per_hour: float = 100.0,
                       end: float = 60.0, lc_assertive: float | None = None) -> Path:
    """Flows along the angled-ramps net's road (m1 m2 m3 m4; none at ``main_per_hour`` 0) and from its on-ramp
    (on m2 m3 m4; its first vehicle departs at t = 0)."""
    lc = f' lcAssertive="{lc_assertive:g}"' if lc_assertive is not None else ""
    main = (f'  <flow id="main" type="car" route="main" begin="0" end="{end:g}" vehsPerHour="{main_per_hour:g}"'
            ' departLane="random" departSpeed="desired"/>\n') if main_per_hour else ""
    path.write_text(
        '<routes>\n'
        f'  <vType id="car" length="4.5" width="1.8" minGap="1.5" sigma="0.5"{lc}/>\n'
        '  <route id="main" edges="m1 m2 m3 m4"/> <route id="ramp" edges="on m2 m3 m4"/>\n' + main +
        f'  <flow id="ramp" type="car" route="ramp" begin="0" end="{end:g}" vehsPerHour="{ramp_per_hour:g}"'
        ' departSpeed="desired"/>\n'
        '</routes>\n')
    return path


def bent_road_points(bend_deg: float, radius: float = 600.0, lead: float = 200.0, tail: float = 200.0,
                     step_deg: float = 2.0) -> list[tuple[float, float, float]]:
    """Centre line ``(arc length, x, y)`` of a road: ``lead`` m along +x, an arc of ``bend_deg`` degrees
    (positive = to the left) of ``radius``, then ``tail`` m straight; a point every ``step_deg`` on the arc."""
    side = math.copysign(1.0, bend_deg)
    steps = max(1, int(math.ceil(abs(bend_deg) / step_deg)))
    pts = [(0.0, 0.0, 0.0)]
    for k in range(steps + 1):
        a = math.radians(abs(bend_deg)) * k / steps
        pts.append((lead + radius * a, lead + radius * math.sin(a), side * radius * (1 - math.cos(a))))
    a = math.radians(abs(bend_deg))
    s, x, y = pts[-1]
    pts.append((s + tail, x + tail * math.cos(a), y + side * tail * math.sin(a)))
    return pts


def build_bent_net(folder: Path, bend_deg: float, radius: float = 600.0) -> Path:
    """A 2-lane road bending ``bend_deg`` degrees (``bent_road_points``) with a 1-lane on-ramp joining from
    the right on the arc (30 % along it) into a 3-lane section whose right lane ends at 80 % of the arc:
    edges m1 (2 lanes) → m2 (3) → m3 (2), on → m2; a straight projection drifts across it."""
    folder.mkdir(parents=True, exist_ok=True)
    pts = bent_road_points(bend_deg, radius)
    arc = radius * math.radians(abs(bend_deg))

    def at(s: float) -> tuple[float, float]:
        return (float(np.interp(s, [p[0] for p in pts], [p[1] for p in pts])),
                float(np.interp(s, [p[0] for p in pts], [p[2] for p in pts])))

    def shape(s0: float, s1: float) -> str:
        inner = [at(s0), *((x, y) for s, x, y in pts if s0 < s < s1), at(s1)]
        return " ".join(f"{x:.3f},{y:.3f}" for x, y in inner)

    s_b, s_c, s_d = 200.0 + 0.3 * arc, 200.0 + 0.8 * arc, pts[-1][0]
    (bx, by), (ux, uy) = at(s_b - 60.0), np.subtract(at(s_b - 59.0), at(s_b - 60.0))
    ramp = (bx + 30.0 * uy, by - 30.0 * ux)   # 30 m to the right of the road, 60 m before the merge
    nodes = {"a": at(0.0), "b": at(s_b), "c": at(s_c), "d": at(s_d), "r": ramp}
    (folder / "bent.nod.xml").write_text(
        "<nodes>\n" + "".join(f'  <node id="{k}" x="{x:.3f}" y="{y:.3f}"/>\n' for k, (x, y) in nodes.items())
        + "</nodes>\n")
    (folder / "bent.edg.xml").write_text(
        '<edges>\n'
        f'  <edge id="m1" from="a" to="b" numLanes="2" speed="27.8" shape="{shape(0.0, s_b)}"/>\n'
        '  <edge id="on" from="r" to="b" numLanes="1" speed="22.2"/>\n'
        f'  <edge id="m2" from="b" to="c" numLanes="3" speed="27.8" shape="{shape(s_b, s_c)}"/>\n'
        f'  <edge id="m3" from="c" to="d" numLanes="2" speed="27.8" shape="{shape(s_c, s_d)}"/>\n'
        '</edges>\n')
    (folder / "bent.con.xml").write_text(
        '<connections>\n'
        '  <connection from="m1" to="m2" fromLane="0" toLane="1"/> <connection from="m1" to="m2" fromLane="1" toLane="2"/>\n'
        '  <connection from="on" to="m2" fromLane="0" toLane="0"/>\n'
        '  <connection from="m2" to="m3" fromLane="1" toLane="0"/> <connection from="m2" to="m3" fromLane="2" toLane="1"/>\n'
        '</connections>\n')
    return _netconvert(folder, "bent")


def write_bent_routes(path: Path, main_per_hour: float = 1800.0, ramp_per_hour: float = 500.0,
                      end: float = 60.0) -> Path:
    """Flows along the bent net's road (m1 m2 m3) and from its on-ramp (on m2 m3)."""
    path.write_text(
        '<routes>\n'
        '  <vType id="car" length="4.5" width="1.8" minGap="1.5" sigma="0.5" lcAssertive="2"/>\n'
        '  <route id="main" edges="m1 m2 m3"/> <route id="ramp" edges="on m2 m3"/>\n'
        f'  <flow id="main" type="car" route="main" begin="0" end="{end:g}" vehsPerHour="{main_per_hour:g}"'
        ' departLane="random" departSpeed="desired"/>\n'
        f'  <flow id="ramp" type="car" route="ramp" begin="0" end="{end:g}" vehsPerHour="{ramp_per_hour:g}"'
        ' departSpeed="desired"/>\n'
        '</routes>\n')
    return path
