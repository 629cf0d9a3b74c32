"""Real SUMO runs on the sites: run folder contract, continuous lateral motion, partial runs, user nets."""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import termios
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from lagat.schema import CANONICAL_COLUMNS, to_canonical
from processes import hangup_as_default
from sim_bridge import run_folder as rf
from sim_bridge.calibration import all_met, check_targets
from sim_bridge.run import main, run
from sim_bridge.scenario import ScenarioError, load_scenario

REPO = Path(__file__).resolve().parent.parent


def _short(name: str, duration: float = 60.0, warmup: float = 20.0, seed: int = 3):
    return load_scenario(name).with_overrides(duration_s=duration, warmup_s=warmup, seed=seed)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for name in ("sqm_w2", "sqm_w1", "us101", "i80"):
        folder = tmp_path_factory.mktemp(name)
        run(_short(name), folder, progress=False)
        out[name] = folder
    return out


@pytest.mark.parametrize("name", ["sqm_w2", "sqm_w1", "us101", "i80"])
def test_60s_run_writes_every_metrics_key(runs: dict[str, Path], name: str) -> None:
    folder = runs[name]
    m = json.loads((folder / rf.METRICS_JSON).read_text())
    assert {"scenario", "seed", "partial", "sim", "sumo_ssm"} <= set(m)
    assert m["scenario"] == name and m["seed"] == 3 and m["partial"] is False
    assert set(rf.SIM_KEYS) <= set(m["sim"]) and set(rf.SSM_KEYS) <= set(m["sumo_ssm"])
    assert m["sim"]["steps"] == 600 and m["sim"]["duration_s"] == pytest.approx(60.0)
    assert m["sim"]["vehicles_inserted"] > 50 and m["sim"]["mean_speed_mps"] > 0
    traj = pd.read_parquet(folder / rf.TRAJECTORIES)
    assert len(traj) > 1000 and list(traj.columns) == CANONICAL_COLUMNS
    to_canonical(traj, str(folder))  # dtypes and finite positions
    assert traj["frame"].nunique() == 600
    assert ("Calibration targets" in (folder / rf.SUMMARY_MD).read_text()) == (name.startswith("sqm"))
    prov = json.loads((folder / rf.PROVENANCE_JSON).read_text())   # what produced these numbers
    assert prov["packages"]["torch"] == torch.__version__ and prov["packages"]["eclipse-sumo"]
    net = Path(prov["inputs"]["network"]["path"])
    assert prov["inputs"]["network"]["sha256"] == hashlib.sha256(net.read_bytes()).hexdigest()
    assert prov["inputs"]["scenario"]["path"].endswith(f"{name}.toml") and prov["seed"] == 3
    assert prov["git"] is None or len(prov["git"]["commit"]) == 40
    for f in ("summary.md", "ssm.xml", "conflicts.parquet", "conflicts.csv", "collisions.xml", "vehicle_ids.csv"):
        assert (folder / f).is_file(), f
    conflicts = pd.read_parquet(folder / rf.CONFLICTS)
    assert m["sumo_ssm"]["conflicts"] == int(conflicts["in_window"].sum())
    # the device's per-step output: each conflict's steps hold its logged extremes (the scoring dates by them)
    steps = pd.read_parquet(folder / rf.CONFLICT_STEPS).groupby("conflict")
    if len(conflicts):
        assert sorted(steps.groups) == list(range(len(conflicts)))
        np.testing.assert_allclose(steps["ttc"].min().to_numpy(), conflicts["min_ttc"].to_numpy())
        # (a collision logs maxDRAC 0 over an all-NA DRACSpan)
        np.testing.assert_allclose(steps["drac"].max().fillna(0.0).to_numpy(), conflicts["max_drac"].to_numpy())
    # canonical frame sanity: lanes within lane_count, y within the carriageway, x within the site
    assert (traj["lane"] >= 1).all() and (traj["lane"] <= traj["lane_count"]).all()
    assert traj["y"].between(0, traj["lane_count"].max() * 3.7 + 1).all()
    assert traj["x"].between(-6, 650).all()
    # leader/follower consistency: ids resolve in the same frame, gap front-to-front > leader length
    has = traj[traj["leader_id"] > 0]
    keys = set(zip(traj["frame"], traj["vehicle_id"]))
    assert all(k in keys for k in zip(has["frame"], has["leader_id"]))
    assert (has["leader_gap"] > 0).all() and (traj.loc[traj["leader_id"] == 0, "leader_gap"] == 0).all()


def test_two_way_site_has_one_recording_per_direction(runs: dict[str, Path]) -> None:
    traj = pd.read_parquet(runs["sqm_w1"] / rf.TRAJECTORIES)
    assert set(traj["recording"]) == {"seed3_eb", "seed3_wb"}
    assert traj.groupby("vehicle_id")["recording"].nunique().max() == 1


def test_ngsim_site_lane_ids(runs: dict[str, Path]) -> None:
    traj = pd.read_parquet(runs["us101"] / rf.TRAJECTORIES)
    assert traj["lane_count"].unique().tolist() == [8]
    assert {6, 7}.issubset(set(traj["lane"]))            # auxiliary lane and on-ramp are used
    assert traj.loc[traj["lane"] >= 6, "is_merge_lane"].all() and not traj.loc[traj["lane"] <= 5, "is_merge_lane"].any()


@pytest.mark.parametrize("name", ["sqm_w2", "sqm_w1", "us101", "i80"])
def test_largest_lateral_step_is_well_under_a_lane_width(runs: dict[str, Path], name: str) -> None:
    traj = pd.read_parquet(runs[name] / rf.TRAJECTORIES).sort_values(["vehicle_id", "frame"])
    same = (traj["vehicle_id"].diff() == 0) & (traj["frame"].diff() == 1)
    dy = traj["y"].diff().abs()[same]
    lane_changes = int((traj["lane"].diff().abs()[same] > 0).sum())
    assert lane_changes > 20                   # the check is meaningful: vehicles do change lanes
    # a lane jump would be 3.5 m; lane changes take 3 s (~0.12 m per step); up to ~0.5 m occurs where a
    # vehicle mid-change crosses a junction at a lane drop (SUMO re-places it on the internal lane)
    assert dy.max() < 0.3 * 3.5, f"largest lateral step {dy.max():.2f} m in 0.1 s (lane width 3.5 m)"
    assert dy.quantile(0.999) < 0.2


def test_same_seed_same_numbers_other_seed_differs(tmp_path: Path) -> None:
    a = run(_short("sqm_w2", 20.0, 10.0, seed=7), tmp_path / "a", progress=False)
    b = run(_short("sqm_w2", 20.0, 10.0, seed=7), tmp_path / "b", progress=False)
    run(_short("sqm_w2", 20.0, 10.0, seed=8), tmp_path / "c", progress=False)
    ta, tb, tc = (pd.read_parquet(tmp_path / k / rf.TRAJECTORIES) for k in "abc")
    pd.testing.assert_frame_equal(ta, tb)
    assert a["sim"]["vehicles_inserted"] == b["sim"]["vehicles_inserted"] and a["sumo_ssm"] == b["sumo_ssm"]
    assert len(ta) != len(tc) or not np.allclose(ta["x"], tc["x"])


class _StopAt:
    """Observer that interrupts the run at a given step, like Ctrl-C."""

    def __init__(self, k: int, exc: type[BaseException] = KeyboardInterrupt) -> None:
        self.k, self.exc, self.steps, self.ended = k, exc, 0, False

    def on_start(self, meta) -> None:
        self.meta = meta

    def on_step(self, frame, step: int) -> None:
        self.steps = step + 1
        if step == self.k:
            raise self.exc("stop")

    def on_end(self) -> dict:
        self.ended = True
        return {"observer": {"steps_seen": self.steps, "partial": self.meta.partial}}


def test_interrupted_run_leaves_partial_folder(tmp_path: Path) -> None:
    obs = _StopAt(150)
    m = run(_short("sqm_w2", 60.0, 10.0), tmp_path, observers=[obs], progress=False)
    assert m["partial"] is True and "interrupted" in m["partial_reason"]
    saved = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    assert saved["partial"] is True and saved["observer"] == {"steps_seen": 151, "partial": True}
    assert saved["sim"]["steps"] == 150 and set(rf.SIM_KEYS) <= set(saved["sim"])
    traj = pd.read_parquet(tmp_path / rf.TRAJECTORIES)
    assert traj["frame"].nunique() == 151    # the interrupted step's frame was recorded before the observer ran
    assert "PARTIAL RUN" in (tmp_path / rf.SUMMARY_MD).read_text()


def test_the_bar_is_drawn_on_a_terminal_only_and_the_summary_always(tmp_path: Path, capfd) -> None:
    """The step bar was written wherever stderr went (a batch log got carriage-return garbage), unlike
    lagat.evaluate's; now on a terminal only (here the CLI's stderr a pseudo-terminal). The summary is printed
    either way."""
    from processes import read_rest
    run(_short("sqm_w2", 2.0, 0.0), tmp_path / "log")
    out, err = capfd.readouterr()                       # pytest's capture: files, not a terminal
    assert "\r" not in err and "seed 3:" not in err and "sqm_w2" in out
    leader, follower = os.openpty()
    termios.tcsetwinsize(follower, (24, 80))            # a new one is 0 columns wide: no bar fits
    try:
        proc = subprocess.run([sys.executable, "-m", "sim_bridge.run", "--scenario", "sqm_w2", "--no-predict",
                               "--duration", "2", "--warmup", "0", "--out", str(tmp_path / "tty")], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=follower, text=True, timeout=120)
        os.close(follower)
        seen = read_rest(leader).decode(errors="replace")
    finally:
        os.close(leader)
    assert proc.returncode == 0 and "sqm_w2 seed 1: 100%" in seen and "run folder:" in proc.stdout


def test_interrupt_during_warmup_skips_observer_end(tmp_path: Path) -> None:
    class _Bomb:
        def __init__(self) -> None:
            self.calls = 0

        def on_start(self, meta) -> None:
            raise KeyboardInterrupt   # like Ctrl-C right when the measured window begins

        def on_step(self, frame, step: int) -> None:
            self.calls += 1

        def on_end(self) -> dict:
            raise AssertionError("on_end without on_start")
    m = run(_short("sqm_w2", 20.0, 5.0), tmp_path, observers=[_Bomb()], progress=False)
    assert m["partial"] is True and "observer_errors" not in m and m["sim"]["steps"] == 0
    assert (tmp_path / rf.TRAJECTORIES).is_file()


def test_observer_error_leaves_partial_folder_and_reraises(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="stop"):
        run(_short("sqm_w2", 30.0, 5.0), tmp_path, observers=[_StopAt(40, RuntimeError)], progress=False)
    saved = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    assert saved["partial"] is True and "RuntimeError" in saved["partial_reason"]


def test_an_observer_failing_at_the_end_is_the_partial_reason(tmp_path: Path) -> None:
    class _FailsAtEnd(_StopAt):
        def on_end(self) -> dict:
            raise ValueError("zero-dimensional arrays cannot be concatenated")
    m = run(_short("sqm_w2", 5.0, 5.0), tmp_path, observers=[_FailsAtEnd(10**9)], progress=False)
    assert m["partial"] is True and m["partial_reason"] == (
        "observer _FailsAtEnd: zero-dimensional arrays cannot be concatenated (its results are missing)")
    assert m["partial_reason"] in (tmp_path / rf.SUMMARY_MD).read_text()


def test_ctrl_c_while_an_observer_ends_still_writes_the_partial_metrics(tmp_path: Path) -> None:
    """E.g. Ctrl-C while the closed loop waits for its prediction worker's last answers."""
    class _InterruptedAtEnd(_StopAt):
        def on_end(self) -> dict:
            raise KeyboardInterrupt
    m = run(_short("sqm_w2", 5.0, 5.0), tmp_path, observers=[_InterruptedAtEnd(10**9)], progress=False)
    saved = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    assert saved == m and m["partial"] is True
    assert m["partial_reason"] == "observer _InterruptedAtEnd: KeyboardInterrupt (its results are missing)"


def test_sumo_error_mid_run_leaves_partial_folder(tmp_path: Path) -> None:
    class _BadCommand(_StopAt):
        def on_step(self, frame, step: int) -> None:
            import libsumo
            if step == 30:
                libsumo.vehicle.remove("no-such-vehicle")  # SUMO raises TraCIException
    with pytest.raises(Exception, match="no-such-vehicle"):
        run(_short("sqm_w2", 30.0, 5.0), tmp_path, observers=[_BadCommand(10**9)], progress=False)
    saved = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    assert saved["partial"] is True and saved["sim"]["steps"] == 30


def test_a_cut_short_sumo_log_is_named_as_other_cut_short_outputs(tmp_path: Path) -> None:
    """sumo.log (the emergency brakes are counted from it) without the end-of-simulation line SUMO writes when it
    closes it (a full disk, SUMO killed) is cut short, as an ssm.xml without its closing tag; it was counted
    silently, the count low. A run's whole log (also after a SUMO error mid-run, test below) has that line."""
    from sim_bridge.simulation import SUMO_LOG, cut_short_outputs
    m = run(_short("sqm_w2", 5.0, 5.0), tmp_path, progress=False)
    assert m["partial"] is False and cut_short_outputs(tmp_path) == []
    log = tmp_path / SUMO_LOG
    whole = log.read_bytes()
    log.write_bytes(whole[:whole.rindex(b"Simulation ended at time: ")])
    assert cut_short_outputs(tmp_path) == [log]


def test_a_fatal_sumo_error_mid_run_is_a_sumo_error_of_a_partial_run(tmp_path: Path) -> None:
    """A route whose edges do not connect fails only when its first vehicle is due, as libsumo's
    FatalTraCIError (not a TraCIException): a SUMO error of a partial run, not an observer's traceback."""
    import dataclasses
    cfg = _short("sqm_w2", 3.0, 0.0)
    flow = dataclasses.replace(cfg.flows[0], route=("w2_a", "w2_c"))
    cfg = dataclasses.replace(cfg, flows=(flow, *cfg.flows[1:]))
    m = run(cfg, tmp_path, progress=False)
    assert m["partial"] is True and m["partial_reason"].startswith("SUMO error at measured step ")
    assert ": SUMO error at t=" in m["partial_reason"]
    assert "No connection between edge 'w2_a' and edge 'w2_c'" in m["partial_reason"]
    from sim_bridge.simulation import cut_short_outputs
    assert cut_short_outputs(tmp_path) == []          # SUMO closed its outputs, sumo.log with its last line


def test_a_file_that_is_no_sumo_network_is_an_error_line_not_a_traceback(tmp_path: Path, capsys) -> None:
    """--net and --routes swapped, or the plain-XML nodes given: exit 1 with the file named."""
    nodes = Path(rf.__file__).parents[1] / "sumo_nets" / "sqm_w2" / "sqm_w2.nod.xml"
    routes = tmp_path / "r.rou.xml"
    routes.write_text("<routes/>\n")
    assert main(["--net", str(nodes), "--routes", str(routes), "--duration", "5", "--no-predict", "--no-progress",
                 "--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "sqm_w2.nod.xml: network has no normal edges" in err and "Traceback" not in err


def test_a_scenario_naming_an_unknown_site_is_an_error_line_not_a_traceback(tmp_path: Path, capsys) -> None:
    scenario = tmp_path / "mine.toml"
    text = (REPO / "scenarios" / "sqm_w2.toml").read_text()
    assert '\nnet = "sqm_w2"\n' in text
    scenario.write_text(text.replace('\nnet = "sqm_w2"\n', '\nnet = "sqm_w9"\n'))
    assert main(["--scenario", str(scenario), "--duration", "5", "--no-predict", "--no-progress",
                 "--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "error: unknown site 'sqm_w9'; valid sites: " in err and "Traceback" not in err
    from sim_bridge.record import main as record_main      # the recorder, also on its --skip-if-current path
    for skip in ([], ["--skip-if-current"]):
        assert record_main(["--scenario", str(scenario), "--duration", "5", "--no-progress", "--format", "ute",
                            "--out", str(tmp_path / "rec"), *skip]) == 1
        assert "error: unknown site 'sqm_w9'" in capsys.readouterr().err


def test_a_reused_out_folder_keeps_no_output_of_the_run_before(tmp_path: Path, capsys) -> None:
    """With no vehicle SUMO writes no ssm.xml: the old run's must not be read as this run's conflicts. That the
    earlier run is replaced is said (it went without a word)."""
    run(_short("sqm_w2", 20.0, 10.0), tmp_path, progress=False)
    assert (tmp_path / rf.SSM_XML).is_file() and "earlier run" not in capsys.readouterr().err
    stale = [tmp_path / "time_space_lane1.png", tmp_path / "conflict_leads.png", tmp_path / rf.CONFLICT_PAIRS,
             tmp_path / rf.SUMO_DRIVEN_DIR / rf.METRICS_JSON]
    for p in stale:
        p.parent.mkdir(exist_ok=True)
        p.write_text("old run")
    (tmp_path / "notes.txt").write_text("the user's")
    m = run(_short("sqm_w2", 20.0, 10.0).with_demand_scale(0.0), tmp_path, progress=False)
    assert m["sim"]["vehicles_inserted"] == 0 and m["sumo_ssm"]["conflicts"] == 0
    assert f"note: {tmp_path} held an earlier run; its files are replaced by this run's\n" in capsys.readouterr().err
    assert not (tmp_path / rf.SSM_XML).exists() and not any(p.exists() for p in stale)
    assert not (tmp_path / rf.SUMO_DRIVEN_DIR).exists() and (tmp_path / "notes.txt").read_text() == "the user's"


def test_runs_started_in_the_same_second_get_a_default_folder_each(tmp_path: Path) -> None:
    """The default folder was named to the second: two runs of one scenario and seed started together (one per
    predictor, from a script) got the same folder."""
    first, second = (rf.default_run_dir("sqm_w2", 1, root=tmp_path) for _ in range(2))
    assert first != second and first.is_dir() and second.is_dir()   # made, so a third run cannot take them either


def test_clearing_a_run_folder_keeps_the_runs_inputs_and_unknown_files(tmp_path: Path) -> None:
    for name in (rf.ROUTES_XML, rf.METRICS_JSON, f".{rf.METRICS_JSON}.abc.tmp", "my.net.xml", "notes.md"):
        (tmp_path / name).write_text("x")
    removed = rf.clear_run_outputs(tmp_path, keep=[tmp_path / rf.ROUTES_XML, None])
    assert sorted(p.name for p in removed) == sorted([rf.METRICS_JSON, f".{rf.METRICS_JSON}.abc.tmp"])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([rf.ROUTES_XML, "my.net.xml", "notes.md"])


BAD_TAU_ROUTES = """<routes><vType id="car" tau="-1"/><vehicle id="v" type="car" depart="0"><route edges="e"/></vehicle>
</routes>"""


def test_sumo_refusing_to_start_is_an_error_with_its_reason_and_no_metrics(tmp_path: Path, capsys) -> None:
    """SUMO prints the cause ("tau … must be greater than 0") to stderr only; libsumo's exception lacks it."""
    from loop_nets import build_single_lane_net
    net, routes, out = build_single_lane_net(tmp_path / "net"), tmp_path / "bad.rou.xml", tmp_path / "run"
    routes.write_text(BAD_TAU_ROUTES)
    rc = main(["--net", str(net), "--routes", str(routes), "--duration", "10", "--out", str(out), "--no-predict"])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("error: SUMO failed to start: Invalid Car-Following-Model Attribute tau")
    assert "PARTIAL" not in err and not (out / rf.METRICS_JSON).exists() and not (out / rf.TRAJECTORIES).exists()
    assert "Attribute tau" in (out / rf.SUMO_LOG).read_text() and (out / rf.CONFIG_JSON).is_file()


@pytest.mark.parametrize("param", ['key="has.ssm.device" value="false"', 'key="device.ssm.measures" value="DRAC"'])
def test_a_routes_file_setting_the_ssm_device_itself_is_refused(tmp_path: Path, capsys, monkeypatch, param) -> None:
    """A routes file from elsewhere whose vType sets the SSM device: it won over the run's options for its vehicles,
    silently (the rear-end run's 2 conflicts became 1; TTC went uncounted), and in a recording (device off)
    has.ssm.device true wrote ssm_follower.xml into the working directory. Now refused, naming file, vType, key."""
    from loop_nets import build_single_lane_net, write_rear_end_routes
    from sim_bridge.record import main as record_main
    net, routes = build_single_lane_net(tmp_path / "net"), write_rear_end_routes(tmp_path / "own.rou.xml")
    routes.write_text(routes.read_text().replace('actionStepLength="1.0"/>', f'actionStepLength="1.0"><param {param}/></vType>'))
    key = re.search(r'key="([^"]+)"', param)[1]
    line = f"error: {routes}: vType 'fast' param '{key}' sets SUMO's SSM device itself (1 such param(s))"
    assert main(["--net", str(net), "--routes", str(routes), "--duration", "40", "--out", str(tmp_path / "run"),
                 "--no-predict", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith(line) and err.count("\n") == 1, err
    routes.write_text(routes.read_text().replace('value="false"', 'value="true"'))
    monkeypatch.chdir(tmp_path)
    assert record_main(["--net", str(net), "--routes", str(routes), "--duration", "40", "--format", "ute",
                        "--out", str(tmp_path / "rec"), "--no-progress"]) == 1
    assert capsys.readouterr().err.startswith(line) and not list(tmp_path.glob("ssm_*.xml"))


@pytest.mark.parametrize("what", ["sumocfg", "net"])
def test_a_sumocfg_or_a_network_given_as_the_routes_file_is_refused(tmp_path: Path, capsys, what: str) -> None:
    """SUMO read either as a routes file without a word: the run measured an empty road, exit 0."""
    from loop_nets import build_single_lane_net
    net = build_single_lane_net(tmp_path / "net")
    routes = net if what == "net" else tmp_path / "x.sumocfg"
    if what == "sumocfg":
        routes.write_text('<configuration><time><begin value="10"/><step-length value="0.5"/></time></configuration>')
    rc = main(["--net", str(net), "--routes", str(routes), "--duration", "5", "--out", str(tmp_path / "run"),
               "--no-predict", "--no-progress"])
    err = capsys.readouterr().err
    words = "a SUMO configuration (.sumocfg)" if what == "sumocfg" else "a SUMO network (.net.xml)"
    assert rc == 1 and err == f"error: {routes}: {words}, not a routes file (.rou.xml: <routes> of vehicles, flows)\n"


def test_a_sumo_start_error_line_is_short_with_the_command_in_sumo_log(tmp_path: Path, capsys) -> None:
    """A routes file with a typo'd edge: the error line held SUMO's whole command (~1,000 characters), burying the
    cause; now the line is SUMO's message and where its messages and the command line are, the command in sumo.log."""
    from loop_nets import build_single_lane_net
    net, routes, out = build_single_lane_net(tmp_path / "net"), tmp_path / "typo.rou.xml", tmp_path / "run"
    routes.write_text('<routes><vType id="car"/><route id="r" edges="e_typo"/>'
                      '<flow id="f" type="car" route="r" begin="0" end="10" vehsPerHour="600"/></routes>')
    rc = main(["--net", str(net), "--routes", str(routes), "--duration", "10", "--out", str(out), "--no-predict"])
    err = capsys.readouterr().err
    assert rc == 1 and err == (f"error: SUMO failed to start: The edge 'e_typo' within the route 'r' is not known.; The "
                               f"route can not be build. (SUMO's messages and its command line are in "
                               f"{out / rf.SUMO_LOG})\n"), err
    log = (out / rf.SUMO_LOG).read_text().splitlines()
    assert log[0] == "Error: The edge 'e_typo' within the route 'r' is not known."
    assert log[-1].startswith(f"command: sumo -n {net} -r {routes} --begin 0 --end 10 ")


NODES = """<nodes><node id="a" x="0" y="0"/><node id="b" x="200" y="0"/><node id="c" x="400" y="0"/></nodes>"""
EDGES = """<edges><edge id="A" from="a" to="b" numLanes="3" speed="25"/><edge id="B" from="b" to="c" numLanes="2" speed="25"/></edges>"""
CONS = """<connections><connection from="A" to="B" fromLane="1" toLane="0"/><connection from="A" to="B" fromLane="2" toLane="1"/></connections>"""
ROUTES = """<routes><vType id="car" sigma="0.5"/><flow id="f" type="car" begin="0" end="3600" vehsPerHour="3000"
 from="A" to="B" departLane="random" departSpeed="max"/></routes>"""


def test_user_net_and_routes_via_cli(tmp_path: Path) -> None:
    for name, text in (("u.nod.xml", NODES), ("u.edg.xml", EDGES), ("u.con.xml", CONS), ("u.rou.xml", ROUTES)):
        (tmp_path / name).write_text(text)
    subprocess.run(["netconvert", "-n", "u.nod.xml", "-e", "u.edg.xml", "-x", "u.con.xml",
                    "--offset.disable-normalization", "-o", "u.net.xml"], cwd=tmp_path, check=True,
                   capture_output=True)
    out = tmp_path / "run"
    rc = main(["--net", str(tmp_path / "u.net.xml"), "--routes", str(tmp_path / "u.rou.xml"),
               "--duration", "40", "--seed", "2", "--out", str(out), "--no-progress", "--no-predict"])
    assert rc == 0
    m = json.loads((out / rf.METRICS_JSON).read_text())
    assert m["scenario"] == "u" and m["sim"]["steps"] == 400
    traj = pd.read_parquet(out / rf.TRAJECTORIES)
    assert set(traj["lane"]) == {1, 2, 3} and traj["lane_count"].unique().tolist() == [3]
    # the inferred merge lane (SUMO A_0, ends at the lane drop) is canonical lane 3
    assert traj.loc[traj["is_merge_lane"], "lane"].unique().tolist() == [3]
    assert traj["location"].unique().tolist() == ["u"] and traj["recording"].unique().tolist() == ["seed2"]


@pytest.mark.parametrize("bend", [20, -40])
def test_frames_on_a_bent_road_follow_the_road(tmp_path: Path, bend: int) -> None:
    """60 s on a 2-lane road with a 20° left / 40° right arc of 600 m radius and an on-ramp joining on it
    (was: lanes up to 16 / 34, x and y of one straight axis): lanes 1..3, x grows along every path as SUMO's
    odometer does (within 1.5 %: x is the arc length of the left road edge, so on the arc a lane y m to its
    side runs y / 600 shorter or longer), y moves less than half a metre per step off the ramp outside lane
    changes, canonical → SUMO → canonical is exact, and the recorded Global_X / Global_Y are SUMO's fronts."""
    import libsumo
    from loop_nets import build_bent_net, write_bent_routes
    from lagat.formats import FEET
    from sim_bridge.record import ngsim_table
    from sim_bridge.scenario import user_scenario
    from sim_bridge.simulation import Simulation
    net = build_bent_net(tmp_path, bend)
    cfg = user_scenario(str(net), str(write_bent_routes(tmp_path / "r.rou.xml")), duration_s=60)
    parts = []
    with Simulation(cfg, tmp_path / "run", ssm=False) as sim:
        sim.start()
        v = libsumo.vehicle
        ramp = {"on_0", *(link[4] for link in libsumo.lane.getLinks("on_0"))}   # the ramp and its junction lane
        for _ in range(sim.n_steps):
            f = sim.step()
            sumo_id = {i: s for s, i in sim.stream.ids.items()}
            probe = [(v.getDistance(sumo_id[i]), v.getLaneID(sumo_id[i]) in ramp,
                      v.getLateralLanePosition(sumo_id[i]) != 0, *v.getPosition(sumo_id[i])) for i in f["vehicle_id"]]
            parts.append(pd.DataFrame(f).join(pd.DataFrame(probe, columns=["dist", "ramp", "changing", "fx", "fy"])))
        lm = sim.lane_map
    df = pd.concat(parts).sort_values(["vehicle_id", "frame"], kind="stable").reset_index(drop=True)
    assert set(df["lane"]) == {1, 2, 3} and set(df["lane_count"]) == {3}
    step = (df["vehicle_id"].diff() == 0) & (df["frame"].diff() == 1)
    assert (df["x"].diff()[step] > 0).all()
    road = step & ~df["ramp"] & ~df["ramp"].shift(fill_value=False)
    steady = road & ~df["changing"] & ~df["changing"].shift(fill_value=False)
    dy = df["y"].diff().abs()
    # a lane change spreads over 3 s; as on a straight road, its start at low speed turns the heading (and so
    # the centre, taken from the front and the heading) by up to ~15°
    assert dy[steady].max() < 0.5 and dy[road].max() < 1.0
    on_road = df[~df["ramp"]].groupby("vehicle_id")
    ratio = (on_road["x"].last() - on_road["x"].first()) / (on_road["dist"].last() - on_road["dist"].first())
    assert len(ratio) > 30 and (ratio - 1).abs().max() < 0.015
    cw = np.zeros(len(df), dtype=np.int64)
    x, y = lm.to_canonical(lm.to_sumo(df["x"].to_numpy(), df["y"].to_numpy(), cw), cw)
    assert np.abs(x - df["x"]).max() < 0.01 and np.abs(y - df["y"]).max() < 0.01
    table = ngsim_table(df, lm, cw=cw)
    off = np.hypot(table["Global_X"] * FEET - df["fx"], table["Global_Y"] * FEET - df["fy"])
    # the front is taken along the road (x + length / 2): SUMO's front within centimetres while a vehicle
    # follows its lane, less closely mid lane change or at a junction, where SUMO's lane shapes kink
    calm = ~df["ramp"] & ~df["changing"]
    assert off[calm].quantile(0.99) < 0.1 and off[~df["ramp"]].max() < 0.6


def test_cli_unknown_scenario_lists_valid_names() -> None:
    proc = subprocess.run([sys.executable, "-m", "sim_bridge.run", "--scenario", "nope"], cwd=REPO,
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "valid scenarios:" in proc.stderr and "sqm_w2" in proc.stderr


def test_a_run_without_prediction_never_loads_torch(tmp_path: Path) -> None:
    """Its provenance imported torch only to record torch's SIMD level: every ``--no-predict`` run (a sweep's, a
    rollout's SUMO-driven reference, the signal tests') spent seconds loading a library it never used. There the
    level is null now; the CPU is still recorded. In a subprocess: this one loaded torch long ago."""
    out = tmp_path / "run"
    code = ("import sys\nfrom sim_bridge.run import main\n"
            f"rc = main(['--scenario', 'sqm_w2', '--no-predict', '--duration', '1', '--warmup', '0', '--no-progress', "
            f"'--out', {str(out)!r}])\nprint('torch loaded:', 'torch' in sys.modules, 'exit', rc)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.stdout.splitlines()[-1] == "torch loaded: False exit 0", (proc.stdout, proc.stderr[-2000:])
    cpu = json.loads((out / rf.PROVENANCE_JSON).read_text())["cpu"]
    assert cpu["model"] and cpu["torch_capability"] is None


def test_cli_help_names_every_kind_of_predictors_value(capsys) -> None:
    """The README's --predictors takes LABEL=CHECKPOINT and LABEL=module.path:attribute too (env_bench's help
    says "as in sim_bridge.run"); the run's own --help named only model names and model=checkpoint."""
    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert stop.value.code == 0 and "LABEL=CHECKPOINT" in text and "LABEL=module.path:attribute" in text


@pytest.mark.parametrize("flag, value", [("--duration", "nan"), ("--duration", "inf"), ("--duration", "0"),
                                         ("--warmup", "nan"), ("--warmup", "-1")])
def test_cli_refuses_a_duration_or_warmup_that_is_not_a_finite_number(flag: str, value: str, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["--scenario", "sqm_w2", flag, value, "--no-predict"])
    key = {"--duration": "duration_s", "--warmup": "warmup_s"}[flag]
    assert stop.value.code == 2 and f"error: {key} ({flag}): bad value {float(value)} (must be" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["0.01", "0.05"])
def test_cli_refuses_a_duration_shorter_than_one_step(value: str, capsys) -> None:
    """It rounded to 0 measured steps: a run that measured nothing, exit 0, without a word."""
    with pytest.raises(SystemExit) as stop:
        main(["--scenario", "sqm_w2", "--duration", value, "--no-predict"])
    assert stop.value.code == 2
    assert capsys.readouterr().err == (f"error: duration_s (--duration): {value} is shorter than one 0.1 s step: "
                                       "nothing would be measured\n")


def test_cli_refuses_a_duration_whose_run_folder_cannot_fit_on_the_disk(tmp_path: Path, capsys) -> None:
    """--duration 1e12 (31,700 simulated years: ~14,000 TB at the least a run folder takes per hour) was taken and
    ran for ever (with --no-progress without a word) until the disk was full; refused before --out is made."""
    out = tmp_path / "new" / "run"
    with pytest.raises(SystemExit) as stop:
        main(["--scenario", "sqm_w2", "--duration", "1e12", "--no-predict", "--no-progress", "--out", str(out)])
    assert stop.value.code == 2 and re.fullmatch(
        rf"error: --duration 1e\+12 s: the run folder would take at least [\d,]+ TB \(50 MB per simulated hour, "
        rf"free-flowing sqm_w2; up to 600 MB, congested sqm_w1\), more than the .* free for {re.escape(str(out))}: "
        r"give a shorter --duration, or an --out on a disk with room\n", capsys.readouterr().err)
    assert not (tmp_path / "new").exists()


def test_a_duration_the_disk_may_not_hold_is_a_note_and_one_it_holds_none(tmp_path: Path) -> None:
    """Between the least and the most a run folder takes per simulated hour (free-flowing sqm_w2 to congested
    sqm_w1) the run goes ahead with a note; a legitimate long study on a disk that holds it is not refused."""
    from sim_bridge.run import BYTES_PER_HOUR, check_room
    free = shutil.disk_usage(tmp_path).free
    between = 3600.0 * free / (BYTES_PER_HOUR[0] + BYTES_PER_HOUR[1]) * 2
    note = check_room(_short("sqm_w2", duration=between), tmp_path)
    assert note.startswith(f"--duration {between:g} s: the run folder may take up to ") and str(tmp_path) in note
    assert check_room(_short("sqm_w2", duration=0.5 * 3600.0 * free / BYTES_PER_HOUR[1]), tmp_path) is None


@pytest.mark.parametrize("value", ["-1", "2147483648"])
def test_cli_refuses_a_seed_sumo_cannot_take(value: str, capsys) -> None:
    """Held to the scenario file's range: SUMO's --seed is a 32-bit int (it refused 2147483648 after the run folder
    was made) and a negative one ran where the file would have refused it."""
    with pytest.raises(SystemExit) as stop:
        main(["--scenario", "sqm_w2", "--seed", value, "--no-predict"])
    assert stop.value.code == 2 and f"error: seed (--seed): bad value {value} (must be within [0, 2147483647])" in \
        capsys.readouterr().err


@pytest.mark.parametrize("overrides, message", [
    ({"duration_s": math.nan}, r"duration_s \(--duration\): bad value nan \(must be finite\)"),
    ({"duration_s": 0.0}, r"duration_s \(--duration\): bad value 0.0 \(must be > 0\)"),
    ({"warmup_s": -3.0}, r"warmup_s \(--warmup\): bad value -3.0 \(must be >= 0\)"),
    ({"seed": -1}, r"seed \(--seed\): bad value -1 \(must be within \[0, 2147483647\]\)"),
    ({"seed": 1.5}, r"seed \(--seed\): expected an integer, got 1.5")])
def test_overrides_from_python_get_the_checks_of_the_cli(overrides: dict, message: str) -> None:
    """The checks were the CLI's alone: from a script a NaN duration ended in a traceback, a negative seed or
    warm-up ran. numpy numbers (a seed from np.arange) are taken as plain ones."""
    with pytest.raises(ScenarioError, match=message):
        load_scenario("sqm_w2").with_overrides(**overrides)
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=np.float32(2.5), seed=np.int64(3))
    assert (cfg.duration_s, cfg.seed) == (2.5, 3) and type(cfg.seed) is int and type(cfg.duration_s) is float


PREDICTION_ONLY = [["--checkpoint", "results/reference/lagat_finetuned.pt"], ["--predictors", "cv"],
                   ["--predict-every", "2"], ["--conflict-every", "20"], ["--threads", "2"], ["--no-plots"],
                   ["--pipeline"], ["--tick-group", "4"], ["--compile"], ["--jit"], ["--drive-share", "0"],
                   ["--drive-predictor", "cv"]]


def test_cli_refuses_compile_with_jit(tmp_path: Path, capsys) -> None:
    """``--compile`` and ``--jit`` prepare the models two ways that exclude each other: a usage error, before SUMO
    starts."""
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        main(["--scenario", "sqm_w2", "--compile", "--jit", "--duration", "1", "--out", str(out)])
    assert stop.value.code == 2 and "argument --jit: not allowed with argument --compile" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("flags", [*PREDICTION_ONLY, ["--conflict-every", "10"]], ids=lambda f: " ".join(f))
def test_cli_refuses_a_prediction_flag_with_no_predict(tmp_path: Path, flags: list[str], capsys) -> None:
    """Each flag only acts on prediction; with --no-predict it was silently ignored (one typed out with its
    default value too). Refused before SUMO starts (the short run keeps the unfixed code's run brief)."""
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        main(["--scenario", "sqm_w2", "--no-predict", *flags, "--duration", "1", "--warmup", "0", "--no-progress",
              "--out", str(out)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and f"error: {flags[0]} acts only with prediction on; not with --no-predict" in err
    assert not out.exists()


def test_every_prediction_only_flag_is_tested() -> None:
    from sim_bridge.run import PREDICTION_FLAGS
    assert sorted(f[0] for f in PREDICTION_ONLY) == sorted(f"--{d.replace('_', '-')}" for d in PREDICTION_FLAGS)


# ------------------------------------------------------------------ calibration targets (full runs, slow)
@pytest.mark.slow
def test_sqm_w2_calibration_targets(tmp_path: Path) -> None:
    """Issue 2: free flow (mean speed >= 70 % of the limit), >= 10 device conflicts with TTC < 1.5 s,
    collisions + teleports <= 1 % of vehicles."""
    cfg = load_scenario("sqm_w2")
    checks = check_targets(run(cfg, tmp_path, progress=False), cfg.targets)
    assert len(checks) == 3 and all_met(checks), [c.text() for c in checks]


@pytest.mark.slow
def test_sqm_w1_calibration_targets(tmp_path: Path) -> None:
    """Issue 2: free flow turning to congestion (last third's mean speed < 50 % of the first third's)."""
    cfg = load_scenario("sqm_w1")
    checks = check_targets(run(cfg, tmp_path, progress=False), cfg.targets)
    assert len(checks) == 3 and all_met(checks), [c.text() for c in checks]


@pytest.mark.slow
def test_long_recording_run_does_not_stall(tmp_path: Path) -> None:
    """--duration beyond the dataset (1800 s of sqm_w2): demand keeps coming until the end."""
    run(load_scenario("sqm_w2").with_overrides(duration_s=1800.0), tmp_path, progress=False, ssm=False)
    traj = pd.read_parquet(tmp_path / rf.TRAJECTORIES, columns=["t", "vehicle_id"])
    first_seen = traj.groupby("vehicle_id")["t"].min()
    t0 = traj["t"].min()
    per_third = np.histogram(first_seen, bins=[t0, t0 + 600, t0 + 1200, t0 + 1800.01])[0]
    assert per_third.min() > 0.8 * per_third.max(), per_third


class _CtrlCAt:
    """An observer that presses Ctrl-C (SIGINT to this process) in the middle of one step."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_start(self, meta) -> None:
        pass

    def on_step(self, frame, step: int) -> None:
        if step == self.step:
            os.kill(os.getpid(), signal.SIGINT)

    def on_end(self) -> dict:
        return {}


def test_ctrl_c_mid_step_takes_effect_between_steps(tmp_path: Path) -> None:
    """The step in progress completes: trajectories, step count and observers agree in the partial folder."""
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=20.0, warmup_s=5.0, seed=2)
    m = run(cfg, tmp_path, [_CtrlCAt(49)], progress=False)
    assert m["partial"] is True and "interrupted" in m["partial_reason"] and m["sim"]["steps"] == 50
    assert pd.read_parquet(tmp_path / rf.TRAJECTORIES)["frame"].nunique() == 50


@pytest.mark.parametrize("blocked", [False, True], ids=["plain", "sigint_blocked_by_parent"])
def test_real_sigint_leaves_partial_folder(tmp_path: Path, blocked: bool) -> None:
    """Ctrl-C on the CLI (SIGINT to the process) mid-run: exit 130, partial folder with readable files — also
    when the parent blocked SIGINT (a Ray worker does; its children inherit the mask)."""
    import time
    out = tmp_path / "run"
    block = (lambda: signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})) if blocked else None
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.run", "--scenario", "sqm_w2", "--no-predict",
                             "--warmup", "5", "--duration", "3600", "--seed", "2", "--out", str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=block)
    deadline = time.time() + 60
    while not (out / "routes.rou.xml").is_file() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)                       # well inside the 3600 s measured window (over a minute of wall time)
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60 if blocked else 120)
    finally:
        proc.kill()                       # a run that never saw the SIGINT would go on for the whole hour
    assert proc.returncode == 130, err.decode()[-2000:]
    m = json.loads((out / rf.METRICS_JSON).read_text())
    assert m["partial"] is True and 0 < m["sim"]["steps"] < 36000
    traj = pd.read_parquet(out / rf.TRAJECTORIES)
    assert traj["frame"].nunique() == m["sim"]["steps"]
    assert "PARTIAL RUN" in (out / rf.SUMMARY_MD).read_text()


def _start_long_run(out: Path, seed: int = 2) -> subprocess.Popen:
    """A CLI run of an hour's measured window into ``out``, returned once SUMO has started (its routes written)."""
    import time
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.run", "--scenario", "sqm_w2", "--no-predict",
                             "--warmup", "5", "--duration", "3600", "--seed", str(seed), "--out", str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not (out / "routes.rou.xml").is_file() and time.time() < deadline:
        time.sleep(0.2)
    return proc


def test_a_second_run_into_the_folder_a_run_is_writing_is_refused(tmp_path: Path, capsys) -> None:
    """Two runs into one --out at once: the second cleared the first one's files while its SUMO wrote them, and
    both exited 0 naming the folder, which held a mix of the two. Now the second is refused, touching nothing."""
    out = tmp_path / "run"
    proc = _start_long_run(out, seed=1)
    try:
        with pytest.raises(SystemExit) as stop:
            main(["--scenario", "sqm_w2", "--no-predict", "--duration", "5", "--seed", "2", "--out", str(out)])
        assert stop.value.code == 2
        assert capsys.readouterr().err == (f"error: {out}: another run is writing into this folder now; give this "
                                           "one another --out, or wait until that one has finished\n")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err.decode()[-2000:]
    assert json.loads((out / rf.METRICS_JSON).read_text())["seed"] == 1
    assert json.loads((out / rf.CONFIG_JSON).read_text())["seed"] == 1


def test_sigterm_leaves_a_partial_folder_as_ctrl_c_does(tmp_path: Path) -> None:
    """The SIGTERM of `kill`, `timeout` or a batch scheduler mid-run: exit 143, a partial folder with readable files.
    Its default action ended the process at once: no metrics.json, the trajectories in an unreadable temp file."""
    import time
    out = tmp_path / "run"
    proc = _start_long_run(out)
    time.sleep(2.0)                       # well inside the 3600 s measured window
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143, err.decode()[-2000:]
    m = json.loads((out / rf.METRICS_JSON).read_text())
    assert m["partial"] is True and m["partial_reason"].startswith("interrupted (SIGTERM) at measured step ")
    assert pd.read_parquet(out / rf.TRAJECTORIES)["frame"].nunique() == m["sim"]["steps"] > 0
    assert f"PARTIAL: {m['partial_reason']}" in err.decode()


def test_a_junction_lane_into_an_added_lane_keeps_the_number_of_the_lane_it_comes_from(tmp_path: Path) -> None:
    """A 2-lane edge into a 3-lane one, e1's right lane (2) drifting 3.2 m over into the added lane (3) across the
    junction: on the junction lane the frame reads 2, then 3 on e2_0, one jump of one lane. That is the nearer
    reading: SUMO puts a vehicle on the lane of its front, and its centre, half a length behind, is still nearer
    lane 2's centre line for most of the steps its front is on the junction lane (the junction lane crosses the
    lane boundary half-way), so numbering it by the lane it leads to would jump early (sqm_w1's and us101's lane
    additions, the same geometry, read the same: 77-100 % of such steps nearer the lane they come from)."""
    import libsumo
    from loop_nets import build_added_lane_net
    from sim_bridge.scenario import user_scenario
    from sim_bridge.simulation import Simulation
    net = build_added_lane_net(tmp_path)
    cfg = user_scenario(str(net), str(tmp_path / "add.rou.xml"), duration_s=50)
    parts = []
    with Simulation(cfg, tmp_path / "run", ssm=False) as sim:
        sim.start()
        assert sim.lane_map.lanes[":b_0_0"].lane == 2 and sim.lane_map.lanes["e2_0"].lane == 3
        for _ in range(sim.n_steps):
            f = sim.step()
            sumo_id = {i: s for s, i in sim.stream.ids.items()}
            lanes = [libsumo.vehicle.getLaneID(sumo_id[i]) for i in f["vehicle_id"]]
            parts.append(pd.DataFrame({k: f[k] for k in ("vehicle_id", "frame", "lane", "y")}).assign(sumo=lanes))
    df = pd.concat(parts).sort_values(["vehicle_id", "frame"], kind="stable")
    drift = df[df["sumo"] == ":b_0_0"]
    assert len(drift) > 20 and set(drift["lane"]) == {2}
    assert ((drift["y"] - 4.8).abs() < (drift["y"] - 8.0).abs()).mean() > 0.6   # e1_0 / e2_0 centre lines
    path = df[df["vehicle_id"].isin(drift["vehicle_id"]) & df["sumo"].isin(["e1_0", ":b_0_0", "e2_0"])]
    through = path.groupby("vehicle_id")["lane"]
    assert (through.first() == 2).all() and (through.last() == 3).all()
    assert (through.agg(lambda s: s.diff().abs().sum()) == 1).all()


def test_a_user_net_read_without_any_merge_or_ramp_lane_says_so(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A user's net whose ramp the inference cannot see ran without a word, every vehicle is_merge_lane False; the
    run now notes that no merge / ramp lane was found and how to set one. A net with one says nothing."""
    from loop_nets import build_angled_ramps_net, build_single_lane_net, write_ramps_routes, write_rear_end_routes
    plain = build_single_lane_net(tmp_path / "plain")
    args = ["--duration", "1", "--no-predict", "--no-progress"]
    assert main(["--net", str(plain), "--routes", str(write_rear_end_routes(tmp_path / "p.rou.xml")),
                 "--out", str(tmp_path / "a"), *args]) == 0
    err = capsys.readouterr().err
    assert "note: " in err and "no merge, acceleration or ramp lane found" in err and "lagat.role" in err, err
    ramps = build_angled_ramps_net(tmp_path / "ramps")
    assert main(["--net", str(ramps), "--routes", str(write_ramps_routes(tmp_path / "r.rou.xml")),
                 "--out", str(tmp_path / "b"), *args]) == 0
    assert "no merge" not in capsys.readouterr().err


def test_cli_with_more_threads_lets_idle_openmp_threads_sleep(tmp_path: Path) -> None:
    """--threads 2: torch's libgomp pool spun at every wait (GOMP_SPINCOUNT 300000), and the spinning threads took
    the cores SUMO and the other pool needed (206 s for a 32 s run). Each libgomp prints its settings as it loads:
    libsumo's own copy at import (no pool of ours), torch's last."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMP_", "GOMP_"))}
    proc = subprocess.run([sys.executable, "-m", "sim_bridge.run", "--scenario", "sqm_w2", "--predictors", "cv",
                           "--threads", "2", "--warmup", "0", "--duration", "1", "--no-plots", "--no-progress",
                           "--out", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True,
                          env={**env, "OMP_DISPLAY_ENV": "VERBOSE"}, timeout=120)
    assert proc.returncode == 0, proc.stderr
    spins = [line.split("=")[1].strip() for line in proc.stderr.splitlines() if "GOMP_SPINCOUNT" in line]
    assert len(spins) == 2 and spins[-1] == "'0'", spins



def _drain(terminal: int) -> None:
    """Read what a run wrote to its pseudo-terminal so far: a full one would block its writes."""
    import contextlib
    import select
    with contextlib.suppress(OSError):
        while select.select([terminal], [], [], 0)[0] and os.read(terminal, 65536):
            pass


def _run_on_a_terminal(out: Path) -> tuple[subprocess.Popen, int]:
    """A long CLI run (``_start_long_run``'s) with a pseudo-terminal as its controlling terminal and its stdin,
    stdout and stderr, as from an interactive shell; returned with the terminal's master end once SUMO started."""
    import fcntl
    import pty
    import termios
    import time
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.run", "--scenario", "sqm_w2", "--no-predict",
                             "--warmup", "5", "--duration", "3600", "--seed", "2", "--out", str(out)], cwd=REPO,
                            stdin=slave, stdout=slave, stderr=slave, start_new_session=True,
                            preexec_fn=lambda: (hangup_as_default(), fcntl.ioctl(0, termios.TIOCSCTTY, 0)))
    os.close(slave)
    deadline = time.time() + 60
    while not (out / "routes.rou.xml").is_file() and time.time() < deadline:
        _drain(master)
        time.sleep(0.2)
    return proc, master


@pytest.mark.parametrize("how", ["kill", "terminal closed"])
def test_sighup_leaves_a_partial_folder_as_sigterm_does(tmp_path: Path, how: str) -> None:
    """A SIGHUP (``kill -HUP``, or the terminal closing: its master end closed, so that the run's later writes to
    it fail) ended a lone run at once: no metrics.json, the trajectories in an unreadable temp file. Now it stops
    as for SIGTERM (a partial folder, exit 129), and the lines it can no longer print (its progress bar, summary,
    'run folder:') do not fail it."""
    import time
    out = tmp_path / "run"
    proc, master = _run_on_a_terminal(out)
    try:
        deadline = time.time() + 2.0                         # well inside the 3600 s measured window
        while time.time() < deadline:
            _drain(master)
            time.sleep(0.1)
        if how == "kill":
            os.kill(proc.pid, signal.SIGHUP)
            deadline = time.time() + 120
            while proc.poll() is None and time.time() < deadline:
                _drain(master)
                time.sleep(0.1)
        os.close(master)                                     # a hang-up of the terminal: SIGHUP to the run
        proc.wait(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGHUP
    m = json.loads((out / rf.METRICS_JSON).read_text())
    assert m["partial"] is True and m["partial_reason"].startswith("interrupted (SIGHUP) at measured step ")
    assert pd.read_parquet(out / rf.TRAJECTORIES)["frame"].nunique() == m["sim"]["steps"] > 0
    assert "PARTIAL RUN" in (out / rf.SUMMARY_MD).read_text()


def test_a_sighup_ignored_by_nohup_stays_ignored(tmp_path: Path) -> None:
    """Under ``nohup`` (SIGHUP ignored) a run goes on through a SIGHUP; a SIGTERM still stops it."""
    import time
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.run", "--scenario", "sqm_w2", "--no-predict",
                             "--warmup", "5", "--duration", "3600", "--out", str(out)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    try:
        deadline = time.time() + 60
        while not (out / "routes.rou.xml").is_file() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(1.0)
        os.kill(proc.pid, signal.SIGHUP)
        time.sleep(1.5)
        assert proc.poll() is None
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143, err.decode()[-2000:]


@pytest.mark.parametrize("signum, code, name", [(signal.SIGINT, 130, "Ctrl-C"), (signal.SIGTERM, 143, "SIGTERM")])
def test_a_stop_while_the_cli_loads_its_predictors_is_one_line(tmp_path: Path, signum: int, code: int,
                                                               name: str) -> None:
    """The seconds before the run starts (torch, PyG, the checkpoints; the worker spawned beside them): a Ctrl-C
    there, sent to the whole process group as a terminal sends it, was a KeyboardInterrupt traceback, a SIGTERM a
    silent end by the signal. Now either is one line and 128 + the signal, with no folder made and no worker left."""
    import time
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.run", "--scenario", "sqm_w2", "--predictors", "lagat",
                             "--out", str(out), "--no-progress"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(0.8)              # importing torch (~1.5 s alone) for the checkpoints
    os.killpg(proc.pid, signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code and err == f"interrupted ({name}): before the simulation started; nothing was run\n", err
    assert not out.exists()
    deadline = time.monotonic() + 10      # no live process left in the group (multiprocessing's resource tracker
    while True:                           # may linger as a zombie until init reaps it)
        states = subprocess.run(["ps", "-o", "stat=", "-g", str(proc.pid)], capture_output=True, text=True).stdout
        if all(st.startswith("Z") for st in states.split()) or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert all(st.startswith("Z") for st in states.split()), states
