"""Predictor-driven rollout on real SUMO runs: the chosen vehicles follow the predictor, events are counted."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lagat.predictors import load_predictor
from sim_bridge import run_folder as rf
from sim_bridge.network import load_lane_map
from sim_bridge.rollout import RolloutConfig, RolloutObserver, chosen
from sim_bridge.ssm_agreement import bbox_contacts
from sim_bridge.run import main, run
from sim_bridge.scenario import ScenarioConfig, config_dict, load_scenario, user_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from loop_nets import build_angled_ramps_net, build_lane_drop_net, write_flow_routes, write_ramps_routes  # noqa: E402


def _drive_with_cv(cfg: ScenarioConfig, out: Path, share: float) -> dict:
    """The rollout section of a run whose chosen vehicles constant velocity drives, as ``--predictors cv
    --drive-predictor cv --drive-share SHARE`` gives it (the closed loop beside it only observes) but without the
    SUMO-driven reference run (a subprocess), which the tests using this do not read."""
    ro = RolloutObserver(load_predictor("cv"), RolloutConfig(share=share, seed=cfg.seed, compare=False))
    return run(cfg, out, [ro], progress=False)["rollout"]


def test_choice_is_seeded_and_close_to_the_share() -> None:
    ids = [f"f.{k}" for k in range(2000)]
    a = [chosen(i, 7, 0.25) for i in ids]
    assert a == [chosen(i, 7, 0.25) for i in ids]
    assert a != [chosen(i, 8, 0.25) for i in ids]
    assert 0.22 < np.mean(a) < 0.28
    assert not any(chosen(i, 7, 0.0) for i in ids) and all(chosen(i, 7, 1.0) for i in ids)


def test_canonical_to_sumo_is_the_inverse_of_the_lane_map_transform(tmp_path: Path) -> None:
    lm = load_lane_map(build_lane_drop_net(tmp_path))
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, -8], [500, 0], size=(50, 2))
    cw = np.zeros(50, dtype=np.int64)
    x, y = lm.to_canonical(xy, cw)
    np.testing.assert_allclose(lm.to_sumo(x, y, cw), xy, atol=1e-9)


def test_a_vehicle_on_an_angled_ramp_or_a_junction_lane_is_on_a_lane_not_off_road(tmp_path: Path) -> None:
    # the angled ramps' y changes by 60 m along them, and the junction lanes onto the off-ramp lie where the
    # off-ramp's x range covers them: a box of x range and median y per edge lane called both off-road
    import sumolib
    from loop_nets import build_angled_ramps_net
    from sim_bridge.rollout import LaneGeometry
    lm = load_lane_map(build_angled_ramps_net(tmp_path))
    geom = LaneGeometry(lm)
    net = sumolib.net.readNet(str(lm.net_file), withInternal=True)
    for lid in ("on_0", "off_0", ":d_1_0", ":d_1_1"):
        lane = net.getLane(lid)
        shp = np.asarray(lane.getShape(), float)[:, :2]
        pts = np.vstack([a + f * (b - a) for a, b in zip(shp[:-1], shp[1:]) for f in (0.25, 0.5, 0.75)])
        x, y = lm.to_canonical(pts, np.zeros(len(pts), dtype=np.int64))
        for xi, yi in zip(x, y):
            assert geom.lane_at(0, float(xi), float(yi))[0] == lm.lanes[lid].lane, (lid, xi, yi)
    x, y = lm.to_canonical(np.array([[200.0, -45.0]]), np.zeros(1, dtype=np.int64))   # beside the on-ramp
    assert geom.lane_at(0, float(x[0]), float(y[0])) == (0, True)
    assert geom.lane_at(0, 150.0, 1.6) == (1, True) and geom.lane_at(0, 600.0, 7.0) == (0, True)   # past lane 3's end


def test_a_front_is_placed_along_the_lane_under_the_centre_not_the_roads_axis(tmp_path: Path) -> None:
    import sumolib
    from sim_bridge.rollout import LaneGeometry, front_positions
    lm = load_lane_map(build_angled_ramps_net(tmp_path))
    net = sumolib.net.readNet(str(lm.net_file))
    (a, b), (c, d) = (np.asarray(net.getLane(lid).getShape(), float)[:2, :2] for lid in ("on_0", "m1_0"))
    centres = np.array([a + 0.5 * (b - a), c + 0.5 * (d - c), [200.0, -45.0]])   # on the ramp, the road, beside
    cw = np.zeros(3, dtype=np.int64)
    x, y = lm.to_canonical(centres, cw)
    front = front_positions(LaneGeometry(lm), lm, x, y, cw, np.full(3, 4.0))
    ramp = (b - a) / np.linalg.norm(b - a)           # about 17 degrees off the road's axis
    np.testing.assert_allclose(front[0], centres[0] + 2.0 * ramp, atol=1e-9)
    np.testing.assert_allclose(front[1], centres[1] + [2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(front[2], centres[2] + 2.0 * ramp, atol=1e-9)   # off-road: the lane nearest across


def test_cv_driven_vehicles_on_an_angled_ramp_neither_brake_nor_reverse(tmp_path: Path) -> None:
    """SUMO takes moveToXY's point as the front bumper and gives the vehicle its lane's heading. A front put
    half a length ahead along the road's axis, not the 17-degree ramp's, put every step's centre 0.09 m short
    of the command: a constant-velocity vehicle on the ramp lost 0.9 m/s each second, stopped and drove backwards."""
    import sumolib
    net = build_angled_ramps_net(tmp_path / "net")
    routes = write_ramps_routes(tmp_path / "r.rou.xml", main_per_hour=0, ramp_per_hour=1200, end=20, lc_assertive=2)
    out = tmp_path / "run"
    _drive_with_cv(user_scenario(str(net), str(routes), duration_s=10.0), out, share=1.0)
    lm = load_lane_map(net)
    ramp = np.asarray(sumolib.net.readNet(str(net)).getLane("on_0").getShape(), float)[:, :2]
    ramp_end = float(lm.to_canonical(ramp, np.zeros(len(ramp), dtype=np.int64))[0].max())
    traj = pd.read_parquet(out / rf.TRAJECTORIES).sort_values(["vehicle_id", "frame"])
    traj["dx"] = traj.groupby("vehicle_id")["x"].diff()
    # every vehicle is chosen; it is moved from its 31st frame on (the first after a full 30-frame history)
    moved = traj[(traj.groupby("vehicle_id").cumcount() >= 30) & (traj["x"] < ramp_end - 5.0)]
    assert moved["vehicle_id"].nunique() >= 2 and len(moved) > 50
    assert (moved["dx"] > 0).all(), moved.loc[moved["dx"] <= 0, ["vehicle_id", "frame", "x", "dx"]].head()
    first = moved.groupby("vehicle_id")["dx"].transform("first")
    assert (moved["dx"] > 0.99 * first).all()        # constant velocity keeps its speed along the ramp


REPEAT_RUNS = """
import sys
from pathlib import Path
from lagat.predictors import load_predictor
from sim_bridge.rollout import RolloutConfig, RolloutObserver
from sim_bridge.run import run
from sim_bridge.scenario import user_scenario


class StopAt40:
    def on_start(self, meta): pass
    def on_step(self, frame, step):
        if step == 40:
            raise RuntimeError("stop")
    def on_end(self): return {}


net, routes, out = sys.argv[1:4]
cfg = user_scenario(net, routes, duration_s=5.0)
for k, stop in enumerate((False, False, True, False)):
    ro = RolloutObserver(load_predictor("cv"), RolloutConfig(share=1.0, compare=False))
    try:
        run(cfg, Path(out) / f"run{k}", [ro, *([StopAt40()] if stop else [])], progress=False)
    except RuntimeError:
        pass
    print(k, ro.counts["vehicle_steps_driven"], flush=True)
"""


def _runs_in_one_process(script: str, tmp_path: Path) -> subprocess.CompletedProcess:
    """``script`` (argv: net, routes, out folder) on the angled-ramps net in a subprocess, so that a libsumo crash
    fails the calling test, not the session; asserts it exited 0."""
    net = build_angled_ramps_net(tmp_path / "net")
    routes = write_ramps_routes(tmp_path / "r.rou.xml", main_per_hour=0, ramp_per_hour=1200, end=20, lc_assertive=2)
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", script, str(net), str(routes), str(tmp_path / "runs")],
                          capture_output=True, text=True, cwd=root, env=env, timeout=300)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    return proc


def test_driven_rollouts_run_one_after_another_in_one_process(tmp_path: Path) -> None:
    """libsumo keeps a queued moveToXY past close and applies it in the next simulation's first step to the old,
    freed vehicle when one of the same id exists there (here the ramp flow's first vehicle, driven at the end of
    each run): a segfault. Neither a run that ends (run 0) nor one stopped by an error just after the rollout's
    moves (run 2) may leave a move queued. In a subprocess, so that a crash fails this test, not the session."""
    proc = _runs_in_one_process(REPEAT_RUNS, tmp_path)
    driven = [int(line.split()[1]) for line in proc.stdout.splitlines()]
    assert len(driven) == 4 and all(n > 0 for n in driven), proc.stdout


INTERRUPTED_MOVE = """
import sys
from pathlib import Path
import libsumo
from lagat.predictors import load_predictor
from sim_bridge.rollout import RolloutConfig, RolloutObserver
from sim_bridge.run import run
from sim_bridge.scenario import user_scenario

real, calls, arm = libsumo.vehicle.moveToXY, [0], [12]


def interrupted_move(*args, **kw):   # a second Ctrl-C landing just after libsumo queued the move
    real(*args, **kw)
    calls[0] += 1
    if calls[0] == arm[0]:
        raise KeyboardInterrupt


libsumo.vehicle.moveToXY = staticmethod(interrupted_move)
net, routes, out = sys.argv[1:4]
cfg = user_scenario(net, routes, duration_s=5.0)
for k in range(2):
    ro = RolloutObserver(load_predictor("cv"), RolloutConfig(share=1.0, compare=False))
    m = run(cfg, Path(out) / f"run{k}", [ro], progress=False)
    print(k, m["partial"], ro.counts["vehicle_steps_driven"], flush=True)
"""


def test_a_move_interrupted_right_after_libsumo_queued_it_does_not_crash_the_next_run(tmp_path: Path) -> None:
    """``move_to_xy`` remembers the id before libsumo queues the move: a KeyboardInterrupt (a second Ctrl-C)
    between the two left the move queued but unremembered, so ``Simulation.close`` took no extra step and the
    next simulation of the process applied it to the freed vehicle: a segfault. In a subprocess (a crash fails
    this test, not the session)."""
    proc = _runs_in_one_process(INTERRUPTED_MOVE, tmp_path)
    runs = [line.split() for line in proc.stdout.splitlines()]
    assert [r[1] for r in runs] == ["True", "False"] and int(runs[1][2]) > 0, proc.stdout


def test_cv_driven_rollout_feeds_errors_back_and_is_compared_with_sumo(tmp_path: Path) -> None:
    net = build_lane_drop_net(tmp_path / "net")
    routes = write_flow_routes(tmp_path / "r.rou.xml", vehs_per_hour=3000, end=80)
    out = tmp_path / "run"
    rc = main(["--net", str(net), "--routes", str(routes), "--duration", "40", "--warmup", "5", "--out", str(out),
               "--predictors", "cv", "--drive-predictor", "cv", "--drive-share", "0.5", "--no-progress",
               "--no-plots"])
    assert rc == 0
    m = json.loads((out / rf.METRICS_JSON).read_text())
    ro = m["rollout"]
    assert ro["vehicles_driven"] > 5 and ro["vehicle_steps_driven"] > 500
    ref = ro["sumo_driven"]
    assert "error" not in ref and (out / "sumo_driven" / rf.METRICS_JSON).is_file()
    assert ro["collisions_involving_driven"] <= len(pd.read_csv(out / "collisions.csv"))
    # constant velocity neither brakes nor changes lane: on a lane drop it produces collisions or vehicles
    # held at the end of the dropped lane, which SUMO's own drivers avoid
    assert ro["collisions_involving_driven"] + ro["lane_invalid"] + ro["off_road"] > 0
    assert m["sim"]["collisions"] >= ref["collisions"]
    # a driven vehicle that collides is handed back to SUMO (never left overlapping under predictor control)
    coll = pd.read_csv(out / "collisions.csv")
    ids_all = pd.read_csv(out / rf.VEHICLE_IDS)
    driven_sumo = {s for s in ids_all["sumo_id"] if chosen(s, 1, 0.5)}
    collided = set(coll["collider"]) | set(coll["victim"])
    n_collided = len(driven_sumo & collided)
    assert ro["released_after_collision"] <= n_collided
    assert (ro["released_after_collision"] > 0) == (ro["collisions_involving_driven"] > 0)
    assert ro["contact_pairs_bbox"] >= ro["contact_pairs_bbox_involving_driven"] >= 0
    assert ref["contact_pairs_bbox"] >= 0
    # the driven vehicles really moved as predicted: (nearly) constant speed, unlike SUMO's dawdling drivers
    traj = pd.read_parquet(out / rf.TRAJECTORIES).sort_values(["vehicle_id", "frame"])
    ids = pd.read_csv(out / rf.VEHICLE_IDS)
    driven = set(ids.loc[[chosen(s, 1, 0.5) for s in ids["sumo_id"]], "vehicle_id"])
    md = (out / rf.SUMMARY_MD).read_text()
    assert driven and "## Predictor-driven rollout" in md
    assert "device conflicts: logged rows (TTC < thr) | mean speed (m/s) |" in md   # rows, not encounters; units
    assert ro["vehicles_chosen"] == len(driven & set(traj["vehicle_id"]))   # chosen among the measured vehicles
    acc = traj.groupby("vehicle_id")["x"].diff().diff().abs() / 0.01          # |second difference| / dt²
    is_driven = traj["vehicle_id"].isin(driven)
    assert acc[is_driven].median() < 0.5 * acc[~is_driven].median()


def test_driven_vehicles_are_handed_back_when_they_leave_and_counted_only_while_driven(tmp_path: Path) -> None:
    out = tmp_path / "run"        # sqm_w1's exit edges lie outside the study area (not in the frames)
    ro = _drive_with_cv(load_scenario("sqm_w1").with_overrides(duration_s=30.0, warmup_s=30.0), out, share=0.5)
    released = sum(ro[k] for k in ("released_after_collision", "released_stuck", "released_left_area"))
    assert ro["released_left_area"] > 0 and released <= ro["vehicles_driven"]
    assert ro["collisions_involving_driven"] <= len(pd.read_csv(out / "collisions.csv"))


def test_contacts_just_after_a_collision_hand_back_count_as_the_driven_vehicles(tmp_path: Path) -> None:
    """SUMO reports a collision at a gap below minGap and the driven vehicle is handed back then; its boxes touch
    the other's a few tenths of a second later. The SUMO-driven reference has no contact at all here."""
    out = tmp_path / "run"
    assert main(["--scenario", "sqm_w2", "--duration", "30", "--warmup", "20", "--drive-share", "0.1", "--predictors",
                 "cv", "--drive-predictor", "cv", "--out", str(out), "--no-progress", "--no-plots", "--pipeline",
                 "off"]) == 0
    ro = json.loads((out / rf.METRICS_JSON).read_text())["rollout"]
    assert ro["sumo_driven"]["contact_pairs_bbox"] == 0 and ro["released_after_collision"] > 0
    assert ro["contact_pairs_bbox"] > 0 and ro["contact_pairs_bbox_involving_driven"] >= ro["contact_pairs_bbox"] - 1


def test_a_reference_run_without_vehicles_keeps_the_summary(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["--scenario", "sqm_w2", "--duration", "1", "--warmup", "0", "--demand-scale", "0.001",
                 "--drive-share", "1", "--predictors", "cv", "--drive-predictor", "cv", "--out", str(out),
                 "--no-progress", "--no-plots", "--pipeline", "off"]) == 0
    text = (out / rf.SUMMARY_MD).read_text()
    assert "## Predictor-driven rollout" in text and "summary of" not in text


def test_the_sumo_driven_reference_has_the_runs_demand_and_driver_settings(tmp_path: Path) -> None:
    out = tmp_path / "run"
    rc = main(["--scenario", "sqm_w2", "--duration", "5", "--warmup", "10", "--demand-scale", "0.5", "--set",
               "car_normal.tau=0.8", "--predictors", "cv", "--drive-predictor", "cv", "--drive-share", "0.2",
               "--out", str(out), "--no-progress", "--no-plots"])
    assert rc == 0
    mine, theirs = (json.loads((d / rf.CONFIG_JSON).read_text()) for d in (out, out / "sumo_driven"))
    assert (mine["flows"], mine["vtypes"]) == (theirs["flows"], theirs["vtypes"])
    assert mine["flows"] != json.loads(json.dumps(rf.jsonable(config_dict(load_scenario("sqm_w2")))))["flows"]  # scaled


def test_the_sumo_driven_reference_of_a_scenario_with_a_routes_file_and_a_site_name_runs(tmp_path: Path) -> None:
    """``net = "sqm_w2"`` is a site name: the reference once got it as ``--net sqm_w2`` ("file not found")."""
    from sim_bridge.scenario import routes_xml
    routes, scenario, out = tmp_path / "w2.rou.xml", tmp_path / "my_w2.toml", tmp_path / "run"
    routes.write_text(routes_xml(load_scenario("sqm_w2")))
    scenario.write_text(f'name = "my_w2"\nnet = "sqm_w2"\nduration_s = 30.0\nwarmup_s = 10.0\n'
                        f'routes_file = "{routes}"\n')
    rc = main(["--scenario", str(scenario), "--duration", "5", "--predictors", "cv", "--drive-predictor", "cv",
               "--drive-share", "0.2", "--out", str(out), "--no-progress", "--no-plots"])
    ref = json.loads((out / rf.METRICS_JSON).read_text())["rollout"]["sumo_driven"]
    assert rc == 0 and "error" not in ref and ref["command"].split().count(str(scenario)) == 1
    assert json.loads((out / "sumo_driven" / rf.CONFIG_JSON).read_text())["source"] == str(scenario)


def test_bbox_contacts_finds_overlapping_boxes_only() -> None:
    frames = np.arange(30)
    rows = []
    for f in frames:    # vehicle 2 runs into vehicle 1 from behind; vehicle 3 drives beside 1, a lane away
        rows += [(1, f, 100.0 + f * 0.5, 1.75), (2, f, 80.0 + f * 1.5, 1.75), (3, f, 100.0 + f * 0.5, 5.25)]
    t = pd.DataFrame(rows, columns=["vehicle_id", "frame", "x", "y"])
    t["recording"], t["length"], t["width"] = "r", 4.5, 1.8
    c = bbox_contacts(t)
    assert c[["a", "b"]].values.tolist() == [[1, 2]]
    # boxes overlap once 80 + 1.5 f > 100 + 0.5 f - 4.5, i.e. from frame 16
    assert c["time"].iloc[0] == pytest.approx(1.6)


def test_drive_share_needs_a_predictor(tmp_path: Path) -> None:
    net = build_lane_drop_net(tmp_path / "net")
    routes = write_flow_routes(tmp_path / "r.rou.xml")
    with pytest.raises(SystemExit) as exc:
        main(["--net", str(net), "--routes", str(routes), "--no-predict", "--drive-share", "0.2",
              "--out", str(tmp_path / "run")])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        main(["--net", str(net), "--routes", str(routes), "--drive-share", "1.5", "--out", str(tmp_path / "r2")])
