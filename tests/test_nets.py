"""Every site net builds with netconvert (cached, rebuilt on change); lane metadata comes from the net."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.network import NetworkError, load_lane_map
from sumo_nets.build import SITES, SOURCE_DIR, NetBuildError, build_net


@pytest.mark.parametrize("site", SITES)
def test_every_site_builds(site: str) -> None:
    net = build_net(site)
    assert net.is_file() and net.stat().st_size > 1000
    lm = load_lane_map(net)
    assert lm.annotated
    for cw in lm.carriageways:
        nums = sorted({i.lane for i in lm.lanes.values() if i.carriageway == cw.index})
        assert nums[0] == 1 and cw.lane_count == nums[-1]


def test_build_is_cached_and_rebuilt_on_source_change(tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(SOURCE_DIR / "sqm_w2", src / "sqm_w2")
    out = tmp_path / "build"
    first = build_net("sqm_w2", source_dir=src, build_dir=out)
    mtime = first.stat().st_mtime_ns
    assert build_net("sqm_w2", source_dir=src, build_dir=out) == first
    assert first.stat().st_mtime_ns == mtime  # cache hit: not rebuilt
    edg = src / "sqm_w2" / "sqm_w2.edg.xml"
    edg.write_text(edg.read_text().replace('speed="22.22"', 'speed="20.00"', 1))
    second = build_net("sqm_w2", source_dir=src, build_dir=out)
    assert second != first and second.is_file() and not first.exists()
    assert 'speed="20.00"' in second.read_text()
    # the stale build is removed only for this site, not for a site whose name extends it ("sqm_w2-hov")
    for f in (src / "sqm_w2").iterdir():
        (src / "sqm_w2-hov").mkdir(exist_ok=True)
        shutil.copy(f, src / "sqm_w2-hov" / f.name.replace("sqm_w2", "sqm_w2-hov"))
    other = build_net("sqm_w2-hov", source_dir=src, build_dir=out)
    edg.write_text(edg.read_text().replace('speed="20.00"', 'speed="21.00"', 1))
    build_net("sqm_w2", source_dir=src, build_dir=out)
    assert other.is_file()


def test_a_damaged_cached_build_is_built_again(tmp_path: Path, capsys) -> None:
    """A cached net cut short (a copy of the checkout) was served as it was: every run of the site stopped with
    "cannot read network … --net / the scenario's net must be a SUMO .net.xml"."""
    from xml.etree import ElementTree
    out = tmp_path / "build"
    net = build_net("sqm_w2", build_dir=out)
    whole = net.read_bytes()
    net.write_bytes(whole[: len(whole) // 2])
    capsys.readouterr()
    assert build_net("sqm_w2", build_dir=out) == net
    assert f"warning: {net}: damaged built net (" in capsys.readouterr().err
    ElementTree.parse(net)                                  # whole again
    assert len(net.read_bytes()) == len(whole) and load_lane_map(net).carriageways


def test_a_built_net_is_readable_by_every_user(tmp_path: Path) -> None:
    """Built nets are written through mkstemp, whose 0600 kept a shared checkout's cache from its other users
    (the other files of a run are 0644, ``lagat.atomic``)."""
    assert build_net("sqm_w2", build_dir=tmp_path).stat().st_mode & 0o777 == 0o644


def test_unknown_site_lists_valid_ones() -> None:
    with pytest.raises(NetBuildError, match="valid sites: .*sqm_w2"):
        build_net("no_such_site")


def test_an_unwritable_build_cache_falls_back_to_the_user_cache(tmp_path: Path, monkeypatch) -> None:
    """A read-only checkout (sumo_nets/_build/ cannot be made): the net is built into the user's cache,
    named ``_build`` like the package's (sim_bridge.record recognises a site's net by that folder), and reused."""
    import sumo_nets.build as nb
    (tmp_path / "ro").write_text("a file, so no folder can be made under it")
    monkeypatch.setattr(nb, "BUILD_DIR", tmp_path / "ro" / "_build")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    net = build_net("sqm_w2")
    assert net.parent == tmp_path / "cache" / "lagat-merge-testbed" / "_build" and net.is_file()
    mtime = net.stat().st_mtime_ns
    assert build_net("sqm_w2") == net and net.stat().st_mtime_ns == mtime   # cache hit there
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "ro"))              # nowhere to write
    with pytest.raises(NetBuildError, match=r"cannot write the built net of site 'sqm_w2': .*ro/_build"):
        build_net("sqm_w2", force=True)


def test_sqm_w2_lane_metadata_and_frame() -> None:
    lm = load_lane_map(build_net("sqm_w2"))
    assert len(lm.carriageways) == 1 and lm.carriageways[0].lane_count == 5
    assert abs(lm.carriageways[0].length - 386.0) < 1.0
    # SUMO index 0 is the rightmost lane: canonical lane 5 on the 5-lane edge, and it is a merge lane
    assert lm.lanes["w2_a_0"].lane == 5 and lm.lanes["w2_a_0"].is_merge
    assert lm.lanes["w2_a_4"].lane == 1 and not lm.lanes["w2_a_4"].is_merge
    assert lm.lanes["w2_b_0"].lane == 4 and lm.lanes["w2_b_0"].is_merge
    assert not any(lm.lanes[f"w2_c_{i}"].is_merge for i in range(3))
    # canonical transform: SUMO (x, y=-1.75) is the centre of the leftmost lane -> y = 1.75 from the left edge
    x, y = lm.to_canonical(np.array([[100.0, -1.75], [100.0, -15.75]]), np.array([0, 0]))
    assert np.allclose(x, 100.0) and np.allclose(y, [1.75, 15.75])


def test_sqm_w1_two_carriageways_with_own_frames() -> None:
    lm = load_lane_map(build_net("sqm_w1"))
    names = [c.name for c in lm.carriageways]
    assert names == ["eb", "wb"] and [c.direction for c in lm.carriageways] == [1, 2]
    assert all(c.lane_count == 5 for c in lm.carriageways)
    # westbound travels -x: a point near the east end (x=420) is near its upstream end
    x, y = lm.to_canonical(np.array([[420.0, 2.75]]), np.array([1]))
    assert abs(x[0] - 7.0) < 1e-6 and abs(y[0] - 1.75) < 1e-6
    assert lm.lanes["wb_a_0"].is_merge and lm.lanes["eb_c_0"].role == "diverge"
    assert not lm.lanes["wb_exit_0"].record  # the bottleneck outside the study area is not recorded
    assert lm.recording_suffix(1) == "_wb"


def test_a_recording_names_its_carriageway() -> None:
    """The time–space figure marks the end of its recording's road: each direction's own (one-way: the only)."""
    two_way, one_way = load_lane_map(build_net("sqm_w1")), load_lane_map(build_net("sqm_w2"))
    assert [two_way.carriageway_of(f"seed3{s}").name for s in ("_eb", "_wb")] == ["eb", "wb"]
    assert one_way.carriageway_of("seed3") is one_way.carriageways[0]
    with pytest.raises(KeyError, match="recording 'seed3'"):
        two_way.carriageway_of("seed3")


def test_ngsim_lane_ids_from_metadata() -> None:
    us = load_lane_map(build_net("us101"))
    assert us.lanes["u_m2_0"].lane == 6 and us.lanes["u_m2_0"].role == "auxiliary"
    assert us.lanes["u_on_0"].lane == 7 and us.lanes["u_off_0"].lane == 8
    assert [us.lanes[f"u_m1_{i}"].lane for i in range(5)] == [5, 4, 3, 2, 1]
    i80 = load_lane_map(build_net("i80"))
    assert i80.lanes["i_m2_0"].lane == 7 and i80.lanes["i_m2_0"].is_merge
    assert i80.lanes["i_m2_6"].lane == 1 and i80.carriageways[0].lane_count == 7


def test_a_centre_line_without_a_course_takes_the_callers_direction() -> None:
    """One chord for both uses: a zero-length (or closed) centre line has no direction, so the frame's axis
    takes +x (such a lane weighs nothing there) and ``_through_edge`` zero (it votes for no alignment)."""
    from sim_bridge.network import _chord
    for shape in ([[3.0, 4.0], [3.0, 4.0]], [[0.0, 0.0], [5.0, 1.0], [0.0, 0.0]]):
        assert _chord(np.array(shape), (1.0, 0.0)).tolist() == [1.0, 0.0]
        assert _chord(np.array(shape), (0.0, 0.0)).tolist() == [0.0, 0.0]
    assert _chord(np.array([[1.0, 1.0], [4.0, 3.0], [4.0, 5.0]]), (0.0, 0.0)) == pytest.approx([0.6, 0.8])


def _strip_annotations(src: Path, dst: Path, site: str) -> Path:
    dst.mkdir(parents=True)
    for f in (src / site).iterdir():
        text = f.read_text()
        text = re.sub(r'\s*<param key="lagat\.[^"]+" value="[^"]*"/>', "", text)
        text = re.sub(r'\s*<lane index="\d+">\s*</lane>', "", text)
        (dst / f.name).write_text(text)
    return dst


def test_unannotated_net_is_inferred(tmp_path: Path) -> None:
    for site in ("sqm_w2", "us101"):
        _strip_annotations(SOURCE_DIR, tmp_path / "src" / site, site)
    w2 = load_lane_map(build_net("sqm_w2", source_dir=tmp_path / "src", build_dir=tmp_path / "b"))
    assert not w2.annotated and len(w2.carriageways) == 1
    assert w2.lanes["w2_a_0"].role == "merge" and w2.lanes["w2_a_1"].role == "merge"  # ends / leads into an end
    assert w2.lanes["w2_b_0"].role == "merge" and not w2.lanes["w2_a_2"].is_merge
    assert w2.lanes["w2_a_0"].lane == 5 and w2.lanes["w2_c_2"].lane == 1
    us = load_lane_map(build_net("us101", source_dir=tmp_path / "src", build_dir=tmp_path / "b"))
    assert us.lanes["u_on_0"].role == "onramp" and us.lanes["u_off_0"].role == "offramp"


def test_bad_annotation_names_lane(tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(SOURCE_DIR / "sqm_w2", src / "sqm_w2")
    edg = src / "sqm_w2" / "sqm_w2.edg.xml"
    edg.write_text(edg.read_text().replace('value="merge"', 'value="mrege"', 1))
    with pytest.raises(NetworkError, match=r"w2_a_0.*lagat.role='mrege'"):
        load_lane_map(build_net("sqm_w2", source_dir=src, build_dir=tmp_path / "b"))


def test_builds_without_the_venv_on_path(tmp_path: Path, monkeypatch) -> None:
    """A venv's python run without activating the venv has no venv/bin on PATH: the eclipse-sumo package's
    netconvert is used."""
    src = tmp_path / "src"
    shutil.copytree(SOURCE_DIR / "sqm_w2", src / "sqm_w2")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    net = build_net("sqm_w2", source_dir=src, build_dir=tmp_path / "build")
    assert net.is_file() and load_lane_map(net).annotated


def test_ramps_at_an_angle_neither_tilt_the_frame_nor_stretch_the_lane_numbers(tmp_path: Path) -> None:
    """A user's network whose ramps meet the road at an angle: the frame follows the main road, every edge's
    lanes are numbered 1..n from the left, and a ramp takes the number of the place where it joins or leaves."""
    from loop_nets import build_angled_ramps_net
    lm = load_lane_map(build_angled_ramps_net(tmp_path))
    (cw,) = lm.carriageways
    assert np.allclose(cw.along, [1.0, 0.0], atol=1e-9) and cw.lane_count == 3
    lanes = {k: (v.lane, v.role) for k, v in lm.lanes.items() if not k.startswith(":")}
    assert lanes == {"m1_1": (1, "main"), "m1_0": (2, "main"), "m2_2": (1, "main"), "m2_1": (2, "main"),
                     "m2_0": (3, "merge"), "m3_1": (1, "main"), "m3_0": (2, "main"), "m4_1": (1, "main"),
                     "m4_0": (2, "main"), "on_0": (3, "merge"), "off_0": (3, "offramp")}
    x, y = lm.to_canonical(np.array([[0.0, -1.6], [1100.0, -1.6]]), np.zeros(2, dtype=np.int64))
    assert np.allclose(y, y[0]) and np.allclose(x, [0.0, 1100.0])     # a lane's centre line keeps its y


def test_an_on_ramp_as_wide_as_the_road_and_longer_is_not_taken_for_the_road(tmp_path: Path) -> None:
    """Where two edges of equal lane count join, the road is the one in line with the edge after the node, not
    the longer one: a 2-lane on-ramp longer than the road's 2-lane edge made the road's lanes 'onramp' (every
    main-road vehicle upstream of the merge had is_merge_lane), while the ramp is the merging traffic."""
    from loop_nets import build_wide_ramp_net
    lm = load_lane_map(build_wide_ramp_net(tmp_path))
    roles = {k: (v.lane, v.role) for k, v in lm.lanes.items() if not k.startswith(":")}
    assert roles == {"up_1": (1, "main"), "up_0": (2, "main"), "ramp_1": (3, "merge"), "ramp_0": (4, "merge"),
                     "acc_3": (1, "main"), "acc_2": (2, "main"), "acc_1": (3, "merge"), "acc_0": (4, "merge"),
                     "down_1": (1, "main"), "down_0": (2, "main")}
    (cw,) = lm.carriageways
    assert np.allclose(cw.along, [1.0, 0.0], atol=1e-9) and cw.lane_count == 4


def test_two_way_user_net_with_netconverts_u_turns_is_two_carriageways(tmp_path: Path) -> None:
    """netconvert's default turnarounds at a two-way road's dead ends link the directions: they are not one
    carriageway (was: one, so the westbound x ran backwards), and a lane without a U-turn is no lane drop."""
    from loop_nets import build_two_way_net
    lm = load_lane_map(build_two_way_net(tmp_path, turnarounds=True))
    assert len(lm.carriageways) == 2
    east, west = (lm.carriageways[lm.lanes[e].carriageway] for e in ("e1_0", "w1_0"))
    assert np.allclose(east.along, [1.0, 0.0]) and np.allclose(west.along, [-1.0, 0.0])
    assert {k: v.lane for k, v in lm.lanes.items() if not k.startswith(":")} == {
        "e1_1": 1, "e1_0": 2, "e2_1": 1, "e2_0": 2, "w1_1": 1, "w1_0": 2, "w2_1": 1, "w2_0": 2}
    assert not any(lm.lanes[f"{e}_0"].role == "merge" for e in ("e2", "w2"))
    x, _ = lm.to_canonical(np.array([[500.0, 1.6], [100.0, 1.6]]), np.full(2, west.index))
    assert x[1] - x[0] == pytest.approx(400.0)     # along the westbound travel


def test_a_slip_road_leaving_and_joining_the_road_is_an_on_ramp_in_every_read(tmp_path: Path) -> None:
    """A slip road is a narrower outgoing edge at one node and a narrower incoming one at the next: it took the
    role of whichever node a set of node objects gave first (memory-address order), so reads of one network
    gave 'onramp' or 'offramp' at random (the gym env starts an ego only on an on-ramp). It ends in a merge."""
    from loop_nets import build_slip_road_net
    net = build_slip_road_net(tmp_path)
    assert {load_lane_map(net).lanes["s_0"].role for _ in range(12)} == {"onramp"}


@pytest.mark.parametrize("turnarounds", [False, True])
def test_the_other_direction_at_a_shared_node_is_no_ramp(tmp_path: Path, turnarounds: bool) -> None:
    """Both directions of a two-way road pass node b: an edge of the other carriageway there is neither an
    on-ramp nor an off-ramp (was: the westbound lanes were all 'onramp' / 'offramp', so is_merge_lane)."""
    from loop_nets import build_two_way_net
    lm = load_lane_map(build_two_way_net(tmp_path, turnarounds=turnarounds))
    assert {v.role for k, v in lm.lanes.items() if not k.startswith(":")} == {"main"}


def _bent_single_edge_net(folder: Path, bend_deg: int = 30) -> Path:
    """One 2-lane edge: 200 m straight, then an arc of ``bend_deg`` degrees of 600 m radius (a point every 3°)."""
    import math
    from loop_nets import _netconvert
    folder.mkdir(parents=True, exist_ok=True)
    pts = [(200 + 600 * math.sin(math.radians(a)), 600 * (1 - math.cos(math.radians(a))))
           for a in range(0, bend_deg + 1, 3)]
    (folder / "bend.nod.xml").write_text(
        f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{pts[-1][0]:.2f}" y="{pts[-1][1]:.2f}"/></nodes>')
    shape = " ".join(f"{x:.2f},{y:.2f}" for x, y in [(0, 0), *pts])
    (folder / "bend.edg.xml").write_text(
        f'<edges><edge id="e" from="a" to="b" numLanes="2" speed="27" shape="{shape}"/></edges>')
    return _netconvert(folder, "bend")


def _lane_shape(lm, lane_id: str) -> np.ndarray:
    import sumolib
    return np.array(sumolib.net.readNet(str(lm.net_file)).getLane(lane_id).getShape())[:, :2]


def test_a_bent_user_road_gets_a_road_following_frame_without_a_warning(tmp_path: Path, caplog) -> None:
    """A 2-lane road bending 30 degrees drifts 46 m across a straight axis (was: a lane's centre line drifted
    that far in y, and loading warned that the frame is a projection): x follows the road, each lane's centre
    line keeps its y, and loading says so at info level only; straight nets keep the straight projection."""
    import logging
    import warnings
    from loop_nets import build_angled_ramps_net
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with caplog.at_level(logging.INFO, logger="sim_bridge.network"):
            lm = load_lane_map(_bent_single_edge_net(tmp_path))
        assert "carriageway 'cw1' bends" in caplog.text
        for straight in (load_lane_map(build_angled_ramps_net(tmp_path / "ramps")), load_lane_map(build_net("sqm_w1"))):
            assert straight.bent == {} and all(c.frame is None for c in straight.carriageways)
    (cw,) = lm.carriageways
    assert cw.frame is not None and cw.lane_count == 2
    assert cw.length == pytest.approx(200 + 600 * np.radians(30), rel=2e-3)
    assert {k: v.lane for k, v in lm.lanes.items() if not k.startswith(":")} == {"e_1": 1, "e_0": 2}
    for lane, y_centre in (("e_1", 1.6), ("e_0", 4.8)):
        shape = _lane_shape(lm, lane)
        x, y = lm.to_canonical(shape, np.zeros(len(shape), dtype=np.int64))
        assert np.all(np.diff(x) > 0) and np.allclose(y, y_centre, atol=0.02)


@pytest.mark.parametrize("bend", [20, -40])
def test_lanes_of_a_bent_road_with_an_on_ramp_are_numbered_across_the_road(tmp_path: Path, bend: int) -> None:
    """A 2-lane road with a 20° left / 40° right arc of 600 m radius and an on-ramp joining on the arc (was:
    lanes 14-16 on the merge section of the 20° road; 34 for both lanes of the 40° road's approach): every
    cross-section is numbered 1..n from the left, the ramp takes the number of the lane it joins, and
    canonical → SUMO → canonical is exact across the road."""
    from loop_nets import build_bent_net
    lm = load_lane_map(build_bent_net(tmp_path, bend))
    (cw,) = lm.carriageways
    assert cw.frame is not None and cw.lane_count == 3
    lanes = {k: (v.lane, v.role) for k, v in lm.lanes.items() if not k.startswith(":")}
    assert lanes == {"m1_1": (1, "main"), "m1_0": (2, "main"), "m2_2": (1, "main"), "m2_1": (2, "main"),
                     "m2_0": (3, "merge"), "m3_1": (1, "main"), "m3_0": (2, "main"), "on_0": (3, "merge")}
    x, y = (a.ravel() for a in np.meshgrid(np.linspace(-20, cw.length + 20, 400), np.linspace(-2, 12, 15)))
    cws = np.zeros(len(x), dtype=np.int64)
    x2, y2 = lm.to_canonical(lm.to_sumo(x, y, cws), cws)
    assert np.abs(x2 - x).max() < 0.01 and np.abs(y2 - y).max() < 0.01


def test_shipped_sites_keep_their_straight_frame() -> None:
    """The four sites are straight: no road-following frame, and the projection's values stay as pinned."""
    pinned = {"sqm_w2": [((0, 0), (1, 0), 0.0, 386.0)], "us101": [((0, 0), (1, 0), 0.0, 640.0)],
              "i80": [((0, 0), (1, 0), 0.0, 503.0)],
              "sqm_w1": [((0, 0), (1, 0), -1.0, 427.0), ((427, 0), (-1, 0), -1.0, 423.0)]}
    for site, cws in pinned.items():
        lm = load_lane_map(build_net(site))
        assert lm.bent == {}
        for c, (origin, along, left_edge, length) in zip(lm.carriageways, cws, strict=True):
            assert c.frame is None and np.array_equal(c.origin, origin) and np.array_equal(c.along, along)
            assert (c.left_edge, c.length) == (left_edge, length)
    lm = load_lane_map(build_net("sqm_w1"))
    x, y = lm.to_canonical(np.array([[100.0, -2.75], [300.0, 2.75]]), np.array([0, 1]))
    assert x.tolist() == [100.0, 127.0] and y.tolist() == [1.75, 1.75]


def test_a_bend_sharper_than_the_road_is_wide_warns_that_its_frame_folds(tmp_path: Path) -> None:
    """A 2-lane road turning right on a 5 m radius: the road-following frame is one-to-one only 4.9 m to the
    right of the left edge, inside the 6.4 m road, so loading warns; the lanes are still numbered 1, 2."""
    import math
    from loop_nets import _netconvert
    pts = [(100 + 5 * math.sin(math.radians(a)), -5 * (1 - math.cos(math.radians(a)))) for a in range(0, 91, 10)]
    end = (pts[-1][0], pts[-1][1] - 100)
    (tmp_path / "hp.nod.xml").write_text(
        f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{end[0]:.2f}" y="{end[1]:.2f}"/></nodes>')
    shape = " ".join(f"{x:.2f},{y:.2f}" for x, y in [(0, 0), *pts, end])
    (tmp_path / "hp.edg.xml").write_text(
        f'<edges><edge id="e" from="a" to="b" numLanes="2" speed="15" shape="{shape}"/></edges>')
    with pytest.warns(UserWarning, match=r"carriageway 'cw1' bends so sharply .* folds 4\.9 m right of the left"):
        lm = load_lane_map(_netconvert(tmp_path, "hp"))
    assert {k: v.lane for k, v in lm.lanes.items() if not k.startswith(":")} == {"e_1": 1, "e_0": 2}



@pytest.mark.parametrize("heading", [0, 180])
def test_a_bent_road_of_two_edges_meeting_without_a_junction_gap_keeps_its_frame(tmp_path: Path, heading: int) -> None:
    """An S-curve (30° left then 30° right, 400 m radius; eastward / westward) split into two edges at the
    inflection: the two edges' left borders meet within millimetres there (was: that stub segment pointed
    backwards, so loading warned that the frame folds 0.0 m right of the left edge and the lanes' y swung
    between -4.8 and 4.8 m along the first edge); each lane keeps its y and x grows along it. A straight run
    split by a vertex on the line (spread 0) does not make loading divide by zero either."""
    import math
    import warnings
    from loop_nets import _netconvert
    h, pts = math.radians(heading), [(0.0, 0.0), (100 * math.cos(math.radians(heading)), 0.0)]
    pts.insert(1, (pts[1][0] / 2, 0.0))                      # a collinear vertex on the straight approach
    for turn in (1, -1):                                     # left arc, then right arc, a point every 2°
        x0, y0 = pts[-1]
        cx, cy = x0 - turn * 400 * math.sin(h), y0 + turn * 400 * math.cos(h)
        for k in range(1, 16):
            a = h + turn * math.radians(2 * k)
            pts.append((cx + turn * 400 * math.sin(a), cy - turn * 400 * math.cos(a)))
        h += turn * math.radians(30)
        if turn == 1:
            mid = len(pts) - 1
    pts.append((pts[-1][0] + 100 * math.cos(h), pts[-1][1] + 100 * math.sin(h)))
    fmt = lambda ps: " ".join(f"{x:.3f},{y:.3f}" for x, y in ps)   # noqa: E731
    (tmp_path / "s.nod.xml").write_text("<nodes>" + "".join(
        f'<node id="{k}" x="{pts[i][0]:.3f}" y="{pts[i][1]:.3f}"/>' for k, i in (("a", 0), ("b", mid), ("c", -1)))
        + "</nodes>")
    (tmp_path / "s.edg.xml").write_text(
        f'<edges><edge id="m1" from="a" to="b" numLanes="2" speed="27" shape="{fmt(pts[:mid + 1])}"/>'
        f'<edge id="m2" from="b" to="c" numLanes="2" speed="27" shape="{fmt(pts[mid:])}"/></edges>')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lm = load_lane_map(_netconvert(tmp_path, "s"))
    (cw,) = lm.carriageways
    assert cw.frame is not None and cw.frame.reach > 300
    assert {k: v.lane for k, v in lm.lanes.items() if not k.startswith(":")} == {
        "m1_1": 1, "m1_0": 2, "m2_1": 1, "m2_0": 2}
    for lane, y_centre in (("m1_1", 1.6), ("m1_0", 4.8), ("m2_1", 1.6), ("m2_0", 4.8)):
        shape = _lane_shape(lm, lane)
        x, y = lm.to_canonical(shape, np.zeros(len(shape), dtype=np.int64))
        assert np.all(np.diff(x) > 0) and np.allclose(y, y_centre, atol=0.03)


@pytest.mark.parametrize("heading", [0, 30])
@pytest.mark.parametrize("spike, kept", [((60, 55), (55,)), ((60, 50), ()), ((50,), ())],
                         ids=["out_and_back", "back_to_a_vertex", "repeated_point"])
def test_a_reference_line_turning_back_onto_itself_is_followed_without_the_spike(heading: int, spike: tuple,
                                                                                   kept: tuple) -> None:
    """A road frame's line along x bending 20° right at x = 100 m, with a vertex where it reverses exactly (10 m
    out to x = 60 m and back to 55 m, or back to its vertex at 50 m) or a point repeated (dropped before too),
    on a road along x or at 30° (was: miter normals 0 / 0 = NaN at the spike, or finite nonsense where rounding
    keeps 1 + cos off 0, so NaN or wrong positions): the frame is that of the line without the spike (the point
    it came back to is a vertex on its course), to rounding, and to_xy inverts to_frame."""
    import warnings
    from sim_bridge.road_frame import RoadFrame
    h, bend = np.radians(heading), np.radians(-20)
    turn = np.array([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])     # row vectors: p @ turn rotates by h
    tail = [[100.0, 0.0], [100 + 100 * np.cos(bend), 100 * np.sin(bend)]]

    def line(*xs: float) -> np.ndarray:
        return np.array([[0.0, 0.0], [50.0, 0.0], *([x, 0.0] for x in xs), *tail]) @ turn

    x, y = (a.ravel() for a in np.meshgrid(np.linspace(-10, 190, 101), np.linspace(-3, 9, 7)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")                                     # no division by zero
        frame, want = RoadFrame(line(*spike)), RoadFrame(line(*kept))
        xy = frame.to_xy(x, y)
        got = frame.to_frame(xy)
    assert np.isfinite(frame.normal).all() and frame.reach > 200
    np.testing.assert_allclose(frame.points, want.points, atol=1e-9)
    np.testing.assert_allclose(xy, want.to_xy(x, y), atol=1e-9)
    np.testing.assert_allclose(got, (x, y), atol=1e-9)
