"""Recording round-trip: NGSIM .txt and UTE CSV written from a real SUMO run parse back with the right
units, rates and values (with pandas, and through lagat.readers)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lagat.formats import FEET, NGSIM_TIME_HEADWAY_STOPPED, NGSIM_TXT_COLUMNS, UTE_FPS, UTE_WRITE_COLUMNS
from lagat.readers import LANE_ROLES, read_trajectories, site_key
from sim_bridge import run_folder as rf
from sim_bridge.network import load_lane_map
from sim_bridge.record import main as record_main
from sim_bridge.record import recording_files
from sim_bridge.run import run
from sim_bridge.scenario import load_scenario
from sim_bridge.simulation import resolve_net


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[pd.DataFrame, list[Path], list[Path]]]:
    out = {}
    for name in ("sqm_w2", "sqm_w1"):
        folder = tmp_path_factory.mktemp(name)
        cfg = load_scenario(name).with_overrides(duration_s=30.0, warmup_s=20.0, seed=5)
        run(cfg, folder / "run", progress=False, ssm=False)
        traj = pd.read_parquet(folder / "run" / rf.TRAJECTORIES)
        lm = load_lane_map(resolve_net(cfg.net))
        ngsim = recording_files(traj, lm, name, 5, "ngsim", folder / "rec")
        ute = recording_files(traj, lm, name, 5, "ute", folder / "rec")
        out[name] = (traj, ngsim, ute)
    return out


def _read_ngsim(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, sep=r"\s+", header=None, names=NGSIM_TXT_COLUMNS)


def test_ngsim_txt_layout_units_and_rate(recorded) -> None:
    traj, files, _ = recorded["sqm_w2"]
    assert [f.name for f in files] == ["sqm_w2_seed5.txt"]
    first = files[0].read_text().splitlines()[0]
    assert len(first.split()) == 18 and "," not in first   # whitespace layout, no header
    ng = _read_ngsim(files[0])
    assert ng["Frame_ID"].min() == 1
    steps = ng.groupby("Vehicle_ID")["Frame_ID"].diff().dropna()
    assert (steps == 1).all()                                            # 10 Hz, no gaps
    assert (ng["Global_Time"] - 100 * ng["Frame_ID"]).nunique() == 1     # ms, one recording
    assert (ng.groupby("Vehicle_ID")["Frame_ID"].transform("size") == ng["Total_Frames"]).all()
    # values back in SI match the canonical trajectories (front centre -> centre, feet -> m)
    t = traj.assign(Frame_ID=traj["frame"] - traj["frame"].min() + 1)
    m = ng.merge(t, left_on=["Vehicle_ID", "Frame_ID"], right_on=["vehicle_id", "Frame_ID"])
    assert len(m) == len(traj) == len(ng)
    np.testing.assert_allclose(m["Local_Y"] * FEET - m["v_Length"] * FEET / 2, m["x"], atol=0.05)
    np.testing.assert_allclose(m["Local_X"] * FEET, m["y"], atol=0.002)
    np.testing.assert_allclose(m["v_Vel"] * FEET, m["v"], atol=0.005)
    np.testing.assert_allclose(m["v_Length"] * FEET, m["length"], atol=0.03)
    np.testing.assert_allclose(m["Space_Headway"] * FEET, m["leader_gap"], atol=0.005)
    assert (m["Lane_ID"] == m["lane"]).all() and (m["Preceding"] == m["leader_id"]).all()
    assert (m["Following"] == m["follower_id"]).all() and (m["v_Class"] == m["vclass"]).all()
    none = m["Preceding"] == 0
    assert (m.loc[none, "Space_Headway"] == 0).all()
    assert (m.loc[none, "Time_Headway"] == 0).all()               # as the real files have it
    stopped = ~none & (m["v"] <= 0)
    assert (m.loc[stopped, "Time_Headway"] == NGSIM_TIME_HEADWAY_STOPPED).all()
    lead = m[~none & (m["v"] > 1)]
    np.testing.assert_allclose(lead["Time_Headway"], lead["leader_gap"] / lead["v"], atol=0.01)


def test_ute_csv_layout_units_and_rate(recorded) -> None:
    traj, _, files = recorded["sqm_w2"]
    ute = pd.read_csv(files[0])
    assert list(ute.columns) == UTE_WRITE_COLUMNS
    dt = ute.sort_values(["VehicleID", "Frame"]).groupby("VehicleID")["Time(s)"].diff().dropna()
    np.testing.assert_allclose(dt, 1 / UTE_FPS, atol=1e-6)                   # 24 fps
    np.testing.assert_allclose(ute["Time(s)"] * UTE_FPS, ute["Frame"], atol=1e-6)
    # every 0.5 s the 24 fps and 10 Hz grids coincide: values there are the simulated ones (metres)
    t0 = traj["t"].min()
    trj = traj.assign(Frame=np.round((traj["t"] - t0) * UTE_FPS).astype(int))
    on_grid = trj[np.isclose(((trj["t"] - t0) * UTE_FPS) % 1.0, 0, atol=1e-6)]
    m = ute.merge(on_grid, left_on=["VehicleID", "Frame"], right_on=["vehicle_id", "Frame"])
    assert len(m) > 100
    np.testing.assert_allclose(m["x-axis position(m)"], m["x"], atol=1e-4)   # written to 0.1 mm
    np.testing.assert_allclose(m["y-axis position(m)"], m["y"], atol=1e-4)
    np.testing.assert_allclose(m["Speed(m/s)"], m["v"], atol=1e-4)
    assert (m["LaneID"] == m["lane"]).all() and (m["LeaderID"] == m["leader_id"]).all()
    # in between, positions are interpolated: no track moves more than v_max/24 per frame along x
    dx = ute.sort_values(["VehicleID", "Frame"]).groupby("VehicleID")["x-axis position(m)"].diff().dropna()
    assert dx.max() < traj["v"].max() / UTE_FPS + 0.05


def test_two_way_recording_splits_directions(recorded) -> None:
    traj, ngsim, ute_files = recorded["sqm_w1"]
    assert sorted(f.name for f in ngsim) == ["sqm_w1_seed5_eb.txt", "sqm_w1_seed5_wb.txt"]
    ids = [set(_read_ngsim(f)["Vehicle_ID"]) for f in ngsim]
    assert not ids[0] & ids[1]
    ute = pd.read_csv(ute_files[0])
    assert set(ute["Direction"]) == {1, 2}
    for f in ngsim:   # each direction starts at x ~ 0 at its own upstream end
        assert (_read_ngsim(f)["Local_Y"] * FEET).min() < 10.0


def test_recordings_read_back_through_lagat_readers(recorded) -> None:
    readers = pytest.importorskip("lagat.readers")
    traj, ngsim, ute_files = recorded["sqm_w2"]
    df, _ = readers.read_trajectories(ngsim[0], format="ngsim_txt", x_offset=False)
    assert len(df) == len(traj)
    t = traj.assign(frame=traj["frame"] - traj["frame"].min() + 1)
    m = df.merge(t, on=["vehicle_id", "frame"], suffixes=("", "_sim"))
    assert len(m) == len(traj)
    for col, tol in (("x", 0.05), ("y", 0.002), ("v", 0.005), ("leader_gap", 0.005)):
        np.testing.assert_allclose(m[col], m[f"{col}_sim"], atol=tol, err_msg=col)
    assert (m["lane"] == m["lane_sim"]).all() and (m["leader_id"] == m["leader_id_sim"]).all()
    du, _ = readers.read_trajectories(ute_files[0], format="ute", x_offset=False)
    assert du["vehicle_id"].nunique() == traj["vehicle_id"].nunique()
    assert abs(du["x"].mean() - traj["x"].mean()) < 2.0


def test_quiet_recording_reads_with_the_networks_lane_count(tmp_path: Path) -> None:
    """sqm_w2 seed 6, 8 s after 30 s: no vehicle on lane 5. Its recordings (both layouts) read with the network's
    lane_count, as the closed loop's features; it was the highest lane used (4: lane 1 -> 0.25, not 0.2)."""
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=8.0, warmup_s=30.0, seed=6)
    run(cfg, tmp_path / "run", progress=False, ssm=False)
    traj = pd.read_parquet(tmp_path / "run" / rf.TRAJECTORIES)
    assert traj["lane"].max() == 4 and set(traj["lane_count"]) == {5}     # what makes the case: lane 5 empty
    lm = load_lane_map(resolve_net(cfg.net))
    for fmt in ("ngsim", "ute"):
        (path,) = recording_files(traj, lm, "sqm_w2", 6, fmt, tmp_path / "rec")
        table, _ = read_trajectories(path)
        assert set(table["lane_count"]) == {5}, fmt


@pytest.mark.parametrize("name", ["us101", "i80", "sqm_w1", "sqm_w2"])
def test_site_table_lane_counts_are_the_networks(name: str) -> None:
    """The readers' site table gives recordings of our sites the lane count the closed loop takes from the net."""
    lm = load_lane_map(resolve_net(load_scenario(name).net))
    assert {c.lane_count for c in lm.carriageways} == {LANE_ROLES[site_key(name)].lane_count}


def test_record_cli_end_to_end(tmp_path: Path) -> None:
    rc = record_main(["--scenario", "i80", "--format", "ngsim", "--duration", "15", "--warmup", "10",
                      "--seed", "4", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    ng = _read_ngsim(tmp_path / "i80_seed4.txt")
    assert set(ng["Lane_ID"]) <= set(range(1, 8)) and 7 in set(ng["Lane_ID"])   # on-ramp is NGSIM lane 7
    assert ng["Frame_ID"].max() == 150
    rc = record_main(["--from-run", str(tmp_path / "i80_seed4_run"), "--format", "ute", "--out", str(tmp_path)])
    assert rc == 0 and (tmp_path / "i80_seed4.csv").is_file()


def test_help_names_out_as_the_recordings_required_folder(capsys: pytest.CaptureFixture) -> None:
    """--out is required (a recording has no default folder) and names where the recording goes; --help said
    "run folder (default results/<scenario>/<time>-seed<seed>/)", sim_bridge.run's text."""
    with pytest.raises(SystemExit) as stop:
        record_main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert stop.value.code == 0 and "[--out OUT]" not in text and "--out OUT" in text
    assert "default results/" not in text and "recording" in text.split("--out OUT", 2)[2]


def test_from_run_of_a_damaged_run_folder_is_an_error_line_naming_the_file(tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture) -> None:
    """A run folder copied incompletely: its trajectories.parquet, config.json or metrics.json cut short, or
    metrics.json missing, were ArrowInvalid / JSONDecodeError / FileNotFoundError tracebacks."""
    import shutil
    run(load_scenario("sqm_w2").with_overrides(duration_s=3.0, warmup_s=3.0), tmp_path / "run", progress=False,
        ssm=False)
    for name, cut in ((rf.TRAJECTORIES, True), (rf.CONFIG_JSON, True), (rf.METRICS_JSON, True),
                      (rf.METRICS_JSON, False)):
        damaged = tmp_path / "damaged"
        shutil.rmtree(damaged, ignore_errors=True)
        shutil.copytree(tmp_path / "run", damaged)
        data = (damaged / name).read_bytes()
        if cut:
            (damaged / name).write_bytes(data[: len(data) // 2])
        else:
            (damaged / name).unlink()
        with pytest.raises(SystemExit) as exc:
            record_main(["--from-run", str(damaged), "--format", "ute", "--out", str(tmp_path / "rec")])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and err.startswith(f"error: {damaged / name}: ") and err.count("\n") == 1, err
        assert not (tmp_path / "rec").exists()


def test_from_run_whose_config_names_a_path_is_refused_naming_file_and_key(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture) -> None:
    """A run folder from someone else: config.json's name builds the recording's file names, so "../x" wrote
    ../x_seed1.csv outside --out; a missing name or a seed "1" were KeyError / no error."""
    import json
    import shutil
    run(load_scenario("sqm_w2").with_overrides(duration_s=1.0, warmup_s=1.0), tmp_path / "run", progress=False,
        ssm=False)
    cfg = json.loads((tmp_path / "run" / rf.CONFIG_JSON).read_text())
    for change, words in (({"name": "../x"}, "key 'name': bad value '../x' (must be a folder name"),
                          ({"name": None}, "key 'name': expected a non-empty string, got None"),
                          ({"seed": "1"}, "key 'seed': expected an integer, got '1'")):
        shutil.rmtree(tmp_path / "copy", ignore_errors=True)
        shutil.copytree(tmp_path / "run", tmp_path / "copy")
        (tmp_path / "copy" / rf.CONFIG_JSON).write_text(json.dumps({**cfg, **change}))
        with pytest.raises(SystemExit) as exc:
            record_main(["--from-run", str(tmp_path / "copy"), "--format", "ute", "--out", str(tmp_path / "rec" / "o")])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and err.startswith(f"error: {tmp_path / 'copy' / rf.CONFIG_JSON}: {words}"), err
        assert err.count("\n") == 1, err
        assert not (tmp_path / "rec").exists()


def test_skip_if_current_records_only_what_changed(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Re-recording is skipped while the run's settings are the scenario's; an edited scenario is recorded again."""
    scenario = tmp_path / "site.toml"
    scenario.write_text((Path(rf.__file__).parent.parent / "scenarios" / "sqm_w2.toml").read_text())
    args = ["--scenario", str(scenario), "--format", "ute", "--duration", "5", "--warmup", "5", "--seed", "2",
            "--out", str(tmp_path / "rec"), "--no-progress", "--skip-if-current"]
    csv = tmp_path / "rec" / "sqm_w2_seed2.csv"   # named after the scenario's own name
    assert record_main(args) == 0 and csv.is_file()
    first = csv.stat().st_mtime_ns
    capsys.readouterr()
    assert record_main(args) == 0 and "up to date" in capsys.readouterr().out
    assert csv.stat().st_mtime_ns == first
    # a comment or a calibration target does not change what SUMO simulates; the demand does
    scenario.write_text(scenario.read_text() + "\n# a comment\n")
    assert record_main(args) == 0 and "up to date" in capsys.readouterr().out
    scenario.write_text(scenario.read_text().replace("vehs_per_hour = 6000.0", "vehs_per_hour = 5000.0"))
    assert record_main(args) == 0 and "up to date" not in capsys.readouterr().out
    assert csv.stat().st_mtime_ns != first


@pytest.mark.parametrize("edit", ["network", "routes"])
def test_skip_if_current_records_again_after_an_input_was_edited(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                                edit: str) -> None:
    """The run's settings can be the same while a file under them changed at the same path: a user's --net file
    is compared by content (our sites by their built net's name, which holds the digest of their sources), and so
    is a --routes file (was: "up to date", the old traffic kept under the same name)."""
    from loop_nets import build_lane_drop_net, write_flow_routes
    net = build_lane_drop_net(tmp_path / "net")
    routes = write_flow_routes(tmp_path / "r.rou.xml", end=30.0)
    args = ["--net", str(net), "--routes", str(routes), "--format", "ute", "--duration", "10", "--warmup", "5",
            "--out", str(tmp_path / "rec"), "--no-progress", "--skip-if-current"]
    assert record_main(args) == 0
    capsys.readouterr()
    assert record_main(args) == 0 and "up to date" in capsys.readouterr().out
    if edit == "network":
        build_lane_drop_net(tmp_path / "net", length_2lane=250.0)      # the same file, another road
    else:
        write_flow_routes(routes, vehs_per_hour=1200.0, end=30.0)      # the same file, another demand
    assert record_main(args) == 0 and "up to date" not in capsys.readouterr().out
    assert record_main(args) == 0 and "up to date" in capsys.readouterr().out


def test_two_way_ngsim_files_share_the_runs_frame_clock(tmp_path: Path) -> None:
    """A user's two-way net whose second direction has no vehicle in the first seconds: Frame_ID 1 of both
    direction files is the run's first recorded frame (was: each file's own first frame, 15 s apart here)."""
    from loop_nets import build_two_way_net
    lm = load_lane_map(build_two_way_net(tmp_path / "net"))
    rows = []
    for rec, vid, f0 in (("seed1_cw1", 1, 1), ("seed1_cw2", 2, 151)):   # cw2's first vehicle at t = 15.1 s
        for f in range(f0, f0 + 20):
            rows.append(dict(location="two", recording=rec, vehicle_id=vid, frame=f, t=f / 10, x=20.0 * f / 10,
                             y=1.6, v=20.0, a=0.0, lane=1, lane_count=2, length=4.5, width=1.8, leader_id=0,
                             follower_id=0, leader_gap=0.0, vclass=2, is_merge_lane=False))
    traj = pd.DataFrame(rows)
    files = recording_files(traj, lm, "two", 1, "ngsim", tmp_path / "rec")
    first = {f.stem: int(_read_ngsim(f)["Frame_ID"].min()) for f in files}
    assert first == {"two_seed1_cw1": 1, "two_seed1_cw2": 151}


def test_from_run_of_a_relative_user_net_works_from_another_directory(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """``--net two/two.net.xml`` (relative) recorded, then ``--from-run`` from elsewhere (was: SimulationError
    traceback 'network file not found: two/two.net.xml', the run's config.json holding the relative path)."""
    from loop_nets import build_two_way_net, write_flow_routes
    build_two_way_net(tmp_path / "two")
    write_flow_routes(tmp_path / "two" / "two.rou.xml", end=10.0)
    monkeypatch.chdir(tmp_path)
    assert record_main(["--net", "two/two.net.xml", "--routes", "two/two.rou.xml", "--duration", "5",
                        "--format", "ngsim", "--out", "rec", "--no-progress"]) == 0
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert record_main(["--from-run", str(tmp_path / "rec" / "two_seed1_run"), "--format", "ute",
                        "--out", str(tmp_path / "rec")]) == 0
    assert (tmp_path / "rec" / "two_seed1.csv").is_file()


@pytest.mark.parametrize("skip", [[], ["--skip-if-current"]])
def test_a_second_net_of_the_same_stem_is_refused_naming_both(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                              skip: list[str]) -> None:
    """Two ``drop.net.xml`` of different folders recorded into one --out: both are named ``drop_seed1`` (the file's
    stem), and the second replaced the first's recording and run silently. Now it is refused, naming both nets;
    the same net (edited in place: test_skip_if_current_records_again_after_an_input_was_edited) records again."""
    from loop_nets import build_lane_drop_net, write_flow_routes
    first, second = build_lane_drop_net(tmp_path / "a"), build_lane_drop_net(tmp_path / "b", length_2lane=250.0)
    routes = write_flow_routes(tmp_path / "r.rou.xml", end=30.0)
    out = tmp_path / "rec"
    args = ["--routes", str(routes), "--format", "ute", "--duration", "5", "--warmup", "5", "--no-progress", *skip]
    assert record_main(["--net", str(first), "--out", str(out), *args]) == 0
    kept = (out / "drop_seed1.csv").read_bytes()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        record_main(["--net", str(second), "--out", str(out), *args])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1
    assert f"recorded from {first.resolve()}, another network than {second.resolve()}" in err
    assert "the --net file's stem" in err and "another --out" in err
    assert (out / "drop_seed1.csv").read_bytes() == kept
    assert record_main(["--net", str(second), "--out", str(tmp_path / "rec_b"), *args]) == 0   # its own --out
    with pytest.raises(SystemExit):                        # nor does --from-run of it overwrite the first
        record_main(["--from-run", str(tmp_path / "rec_b" / "drop_seed1_run"), "--format", "ute", "--out", str(out)])
    assert (out / "drop_seed1.csv").read_bytes() == kept


def test_each_format_needs_only_its_columns_of_the_trajectories(recorded, tmp_path: Path) -> None:
    """``record`` reads only ``RECORD_COLUMNS[format]`` of trajectories.parquet (was: all 18): the files written
    from those columns alone are the bytes of those written from the whole table, on a one-way and a two-way site."""
    from sim_bridge.record import RECORD_COLUMNS
    for name in ("sqm_w2", "sqm_w1"):
        traj, ngsim, ute = recorded[name]
        path = tmp_path / f"{name}.parquet"
        traj.to_parquet(path, index=False)
        lm = load_lane_map(resolve_net(load_scenario(name).net))
        for fmt, files in (("ngsim", ngsim), ("ute", ute)):
            cols = RECORD_COLUMNS[fmt]
            assert len(cols) < len(traj.columns) and "location" not in cols
            again = recording_files(rf.read_trajectories(path, cols), lm, name, 5, fmt, tmp_path / fmt)
            assert [p.name for p in again] == [p.name for p in files]
            assert all(a.read_bytes() == b.read_bytes() for a, b in zip(again, files)), (name, fmt)


def test_from_run_whose_trajectories_lack_a_column_names_file_and_column(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture) -> None:
    """A run folder whose trajectories.parquet lacks a column the format needs: one line naming the file and the
    column, exit 2 (was: a KeyError traceback from deep in the NGSIM table)."""
    import pyarrow.parquet as pq
    from loop_nets import build_lane_drop_net, write_flow_routes
    net = build_lane_drop_net(tmp_path / "net")
    routes = write_flow_routes(tmp_path / "r.rou.xml", end=10.0)
    assert record_main(["--net", str(net), "--routes", str(routes), "--duration", "5", "--format", "ngsim",
                        "--out", str(tmp_path / "rec"), "--no-progress"]) == 0
    run_dir = tmp_path / "rec" / f"{net.name.split('.')[0]}_seed1_run"
    path = run_dir / rf.TRAJECTORIES
    pq.write_table(pq.read_table(path).drop_columns(["vclass"]), path)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        record_main(["--from-run", str(run_dir), "--format", "ngsim", "--out", str(tmp_path / "again")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith(f"error: {path}: missing column(s) ['vclass']")
    assert len(err.strip().splitlines()) == 1


def test_sigterm_mid_recording_keeps_the_partial_recording_and_exits_143(tmp_path: Path) -> None:
    """A SIGTERM to record mid-run stopped the run as Ctrl-C does (its partial recording written and marked), but
    record exited 1 for it, as for a SUMO error; now 143 (Ctrl-C: 130), as sim_bridge.run."""
    import os
    import signal
    import subprocess
    import sys
    import time
    out = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.record", "--scenario", "sqm_w2", "--format", "ute",
                             "--warmup", "5", "--duration", "3600", "--no-progress", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 60
        while not (out / "sqm_w2_seed1_run" / rf.ROUTES_XML).is_file() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(2.0)                                     # well inside the hour's measured window
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143, err.decode()[-2000:]
    assert "PARTIAL recording (interrupted (SIGTERM) at measured step " in err.decode()
    csv = out / "sqm_w2_seed1.csv"
    assert len(pd.read_csv(csv)) > 0 and (out / "sqm_w2_seed1.csv.PARTIAL").read_text().startswith("interrupted")
