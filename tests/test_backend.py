"""SUMO backends: a run through TraCI (a sumo server over a socket) gives libsumo's numbers; --gui needs a display."""
from __future__ import annotations

import dataclasses
import gc
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest

import sim_bridge.envs  # noqa: F401  (registers lagat/MergeZone-v0)
from lagat.predictors import load_predictor
from sim_bridge import run_folder as rf
from sim_bridge.closed_loop import ClosedLoopConfig, ClosedLoopObserver
from sim_bridge.envs.merge_zone import EnvConfigError, MergeZoneEnv
from sim_bridge.gui_paths import PATH_EVERY, PATH_PREFIX
from sim_bridge.record import main as record_main
from sim_bridge.rollout import RolloutConfig, RolloutObserver
from sim_bridge.run import main, run
from sim_bridge.scenario import load_scenario
from sim_bridge.simulation import Simulation, SimulationStartError
from sim_bridge.sumo_backend import BackendError

#: metrics.json keys that time the run (they differ between any two runs)
TIMING = re.compile(r"wall_s|cpu_s|_ms|real_time_factor|after_last_step_s")


def _numbers(folder: Path) -> dict[str, object]:
    """metrics.json flattened to ``a.b.c`` keys, less the timings."""
    def flat(d: object, key: str) -> dict[str, object]:
        if isinstance(d, dict):
            return {k: v for name, sub in d.items() for k, v in flat(sub, f"{key}.{name}").items()}
        return {key: d}
    return {k: v for k, v in flat(json.loads((folder / rf.METRICS_JSON).read_text()), "").items()
            if not TIMING.search(k)}


def _assert_same_run(a: Path, b: Path) -> None:
    """Every table of the two run folders equal (rows in the same order), and every number of metrics.json."""
    tables = sorted(p.name for p in a.glob("*.parquet"))
    assert tables and tables == sorted(p.name for p in b.glob("*.parquet"))
    for name in tables:
        pd.testing.assert_frame_equal(pd.read_parquet(a / name), pd.read_parquet(b / name), check_exact=True)
    assert _numbers(a) == _numbers(b)


def _short():
    return load_scenario("sqm_w2").with_overrides(warmup_s=10.0, duration_s=9.0, seed=1)


def test_traci_gives_the_frames_and_metrics_of_libsumo_with_predictions(tmp_path: Path) -> None:
    """TraCI sends doubles as doubles, and its subscription results are put in libsumo's order (by SUMO id):
    the same trajectories, predictions and metrics bit for bit."""
    for backend in ("libsumo", "traci"):
        observer = ClosedLoopObserver([load_predictor("cv")], ClosedLoopConfig(plots=False))
        run(_short(), tmp_path / backend, [observer], progress=False, backend=backend)
    _assert_same_run(tmp_path / "libsumo", tmp_path / "traci")
    assert "started via libsumo" not in (tmp_path / "traci" / rf.SUMO_LOG).read_text()


def test_the_traci_flag_runs_the_cli_with_the_numbers_of_libsumo(tmp_path: Path) -> None:
    common = ["--scenario", "sqm_w2", "--warmup", "10", "--duration", "9", "--seed", "1", "--no-predict",
              "--no-progress"]
    assert main([*common, "--out", str(tmp_path / "libsumo")]) == 0
    assert main([*common, "--traci", "--out", str(tmp_path / "traci")]) == 0
    _assert_same_run(tmp_path / "libsumo", tmp_path / "traci")


def test_record_through_traci_writes_libsumos_recording(tmp_path: Path, monkeypatch, capsys) -> None:
    args = ["--scenario", "sqm_w2", "--format", "ute", "--warmup", "5", "--duration", "5", "--no-progress"]
    for backend, flag in (("libsumo", []), ("traci", ["--traci"])):
        assert record_main([*args, *flag, "--out", str(tmp_path / backend)]) == 0
    recorded = [(tmp_path / backend / "sqm_w2_seed1.csv").read_bytes() for backend in ("libsumo", "traci")]
    assert recorded[0] == recorded[1] and recorded[0].count(b"\n") > 100
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(SystemExit) as exc:
        record_main([*args, "--gui", "--out", str(tmp_path / "gui")])
    assert exc.value.code == 2 and "--gui: sumo-gui needs a display" in capsys.readouterr().err
    assert not (tmp_path / "gui").exists()


def test_vehicles_a_predictor_drives_move_alike_through_traci(tmp_path: Path) -> None:
    """moveToXY and the other commands of a rollout go to the running simulation's API (``sumo_api``)."""
    for backend in ("libsumo", "traci"):
        ro = RolloutObserver(load_predictor("cv"), RolloutConfig(share=1.0, seed=1, compare=False))
        section = run(_short(), tmp_path / backend, [ro], progress=False, backend=backend)["rollout"]
        assert section["vehicle_steps_driven"] > 0
    _assert_same_run(tmp_path / "libsumo", tmp_path / "traci")


def test_sumo_quitting_mid_run_through_traci_is_a_partial_run_with_sumos_reason(tmp_path: Path) -> None:
    """The TraCI server quits on a route whose edges do not connect: TraCI says only "Connection closed by SUMO."
    (and the server can no longer be asked its clock); the reason is SUMO's, from its log."""
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=3.0, warmup_s=0.0, seed=3)
    cfg = dataclasses.replace(cfg, flows=(dataclasses.replace(cfg.flows[0], route=("w2_a", "w2_c")), *cfg.flows[1:]))
    m = run(cfg, tmp_path, progress=False, backend="traci")
    assert m["partial"] is True and m["partial_reason"].startswith("SUMO error at measured step 4: SUMO error at "
                                                                   "t=0.4s: Connection closed by SUMO.")
    assert "No connection between edge 'w2_a' and edge 'w2_c'" in m["partial_reason"]


def test_sumo_refusing_to_start_through_traci_is_started_once(tmp_path: Path) -> None:
    """A SUMO that quits before it listens (an option it cannot parse) is SUMO's reason, once: on TraCI's default
    port choice it was started 61 times, one port after another (62 s, its reason 61 times in the line)."""
    cfg = load_scenario("sqm_w2")
    cfg = dataclasses.replace(cfg, sumo=dataclasses.replace(cfg.sumo, extra_args=("--no-such-option", "1")))
    with pytest.raises(SimulationStartError, match="^SUMO failed to start: On processing option '--no-such-option'") \
            as exc:
        Simulation(cfg, tmp_path, backend="traci").start()
    assert str(exc.value).count("Could not parse commandline options") == 1


def test_gui_without_a_display_is_refused_in_one_line_before_anything_starts(tmp_path: Path, monkeypatch,
                                                                            capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["--scenario", "sqm_w2", "--gui", "--no-predict", "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--gui" in err and "DISPLAY" in err
    assert not out.exists()
    with pytest.raises(BackendError, match="DISPLAY"):          # from Python too, before SUMO starts
        Simulation(_short(), out, backend="gui")
    with pytest.raises(BackendError, match="'trac'.*libsumo, traci, gui"):
        run(_short(), out, backend="trac")
    assert not out.exists()


def test_traci_and_gui_flags_exclude_each_other(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["--scenario", "sqm_w2", "--traci", "--gui"])
    assert "not allowed with argument" in capsys.readouterr().err


def _episode(backend: str) -> tuple[list[np.ndarray], list[dict]]:
    """Observations and infos of 40 agent steps of the env on ``backend`` (cv forecasts, fixed actions)."""
    env = gym.make("lagat/MergeZone-v0", predictor="cv", warmup_s=10.0, duration_s=8.0, sumo_backend=backend)
    try:
        obs, info = env.reset(seed=4)
        observations, infos = [obs], [info]
        for k in range(40):
            obs, reward, terminated, truncated, info = env.step(np.array([0.5 if k % 7 else -1.0], np.float32))
            observations.append(obs)
            infos.append({**info, "reward": reward})
            if terminated or truncated:
                break
        return observations, infos
    finally:
        env.close()


def test_the_env_on_traci_gives_libsumos_episode() -> None:
    a, b = _episode("libsumo"), _episode("traci")
    assert len(a[0]) == len(b[0]) > 1
    for x, y in zip(a[0], b[0]):
        np.testing.assert_array_equal(x, y)
    assert a[1] == b[1]


def test_the_env_refuses_a_bad_backend_naming_the_key(monkeypatch) -> None:
    with pytest.raises(EnvConfigError, match="config key 'sumo_backend': SUMO backend 'TraCI'"):
        MergeZoneEnv(sumo_backend="TraCI")
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(EnvConfigError, match="config key 'sumo_backend': sumo-gui needs a display"):
        MergeZoneEnv(sumo_backend="gui")


def _sumo_servers(parent: int | None = None) -> list[int]:
    """The ``sumo`` processes ``parent`` (default: this process) started (TraCI servers) and that have not ended."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            name, rest = stat.read_text().rsplit(")", 1)
        except OSError:                    # ended meanwhile
            continue
        state, ppid = rest.split()[:2]
        if name.endswith("(sumo") and int(ppid) == (parent or os.getpid()) and state != "Z":
            found.append(int(stat.parent.name))
    return found


def _interrupt_when_a_server_starts() -> None:
    """Ctrl-C (SIGINT to this process, as a notebook's interrupt sends it) once a sumo server of ours runs: before
    TraCI has connected (it loads the net first, and TraCI waits 1 s after its first try)."""
    deadline = time.time() + 30
    while not _sumo_servers() and time.time() < deadline:
        time.sleep(0.005)
    os.kill(os.getpid(), signal.SIGINT)


def test_an_interrupt_before_traci_connects_ends_the_sumo_server(tmp_path: Path) -> None:
    """traci.start left the server it started listening for ever (past this process's exit, deaf to SIGTERM)."""
    presser = threading.Thread(target=_interrupt_when_a_server_starts)
    presser.start()
    with pytest.raises(KeyboardInterrupt):
        Simulation(_short(), tmp_path, ssm=False, backend="traci").start()
    presser.join()
    assert _sumo_servers() == []


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_terminals_signal_while_the_traci_server_loads_is_an_interrupted_run(tmp_path: Path, signum: int) -> None:
    """Ctrl-C (SIGINT to the run's process group, as a terminal or a sweep's stop sends it) before the server
    listened killed the server too: exit 1, "SUMO failed to start: Could not connect", no partial folder."""
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.run", "--scenario", "sqm_w2", "--no-predict", "--traci",
                             "--warmup", "1", "--duration", "600", "--no-progress", "--out", str(tmp_path)],
                            cwd=Path(__file__).resolve().parent.parent, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 60
        while not _sumo_servers(proc.pid) and time.time() < deadline:
            time.sleep(0.005)
        os.killpg(proc.pid, signum)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signum, err.decode()[-2000:]
    m = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    assert m["partial"] is True and m["partial_reason"].startswith("interrupted")


def test_a_traci_start_prints_nothing_on_stdout(tmp_path: Path, capsys) -> None:
    """traci.init's " Retrying in 1 seconds" at every start: the one line a gym env's every reset printed (and the
    second it waited to try again, ~1 s of each reset's 1.1 s on sqm_w2, is now 0.02 s)."""
    with Simulation(_short(), tmp_path, ssm=False, backend="traci") as sim:
        sim.start()
        sim.advance()
    assert capsys.readouterr().out == ""


def test_an_env_on_traci_collected_without_close_ends_its_sumo_server() -> None:
    env = gym.make("lagat/MergeZone-v0", sumo_backend="traci", predictor="none", warmup_s=1.0, duration_s=2.0)
    env.reset(seed=1)
    assert len(_sumo_servers()) == 1
    del env
    gc.collect()
    assert _sumo_servers() == []


class _PathProbe:
    """At measured step ``at``: the polygons SUMO holds, and the centre of each vehicle they are drawn for."""

    def __init__(self, loop: ClosedLoopObserver, at: int) -> None:
        self.loop, self.at, self.seen = loop, at, None

    def on_start(self, meta) -> None:
        from sim_bridge.simulation import sumo_api
        self.sumo = sumo_api()

    def on_step(self, frame, step: int) -> None:
        if step != self.at:
            return
        v, shapes = self.sumo.vehicle, {p: self.sumo.polygon.getShape(p) for p in self.sumo.polygon.getIDList()}
        centres = {}
        for pid in shapes:
            sid = pid.removeprefix(PATH_PREFIX)
            (x, y), ang, half = v.getPosition(sid), np.radians(v.getAngle(sid)), v.getLength(sid) / 2
            centres[pid] = (x - np.sin(ang) * half, y - np.cos(ang) * half)
        self.seen = (set(self.loop.paths.drawn), shapes, centres)

    def on_end(self) -> dict:
        return {}


def test_gui_paths_are_polygons_from_each_vehicle_and_change_no_number(tmp_path: Path) -> None:
    """What --gui draws, through TraCI without the GUI: one 5 s polyline per predicted vehicle, starting at its
    centre; the run's numbers are those of a run that draws none."""
    loop = ClosedLoopObserver([load_predictor("cv")], ClosedLoopConfig(plots=False, draw_paths=True))
    probe = _PathProbe(loop, at=40)
    run(_short(), tmp_path / "drawn", [loop, probe], progress=False, backend="traci")
    drawn, shapes, centres = probe.seen
    assert drawn and set(shapes) == drawn
    for pid, shape in shapes.items():
        assert len(shape) == 1 + 50 // PATH_EVERY
        np.testing.assert_allclose(shape[0], centres[pid], atol=1e-6)
        assert np.hypot(*np.subtract(shape[-1], shape[0])) > 10      # 5 s ahead at highway speed
    plain = ClosedLoopObserver([load_predictor("cv")], ClosedLoopConfig(plots=False))
    run(_short(), tmp_path / "plain", [plain], progress=False, backend="traci")
    _assert_same_run(tmp_path / "plain", tmp_path / "drawn")


def test_gui_draws_the_paths_and_the_other_backends_do_not() -> None:
    from sim_bridge.run import build_observers, build_parser
    for flag, drawn in (("--gui", True), ("--traci", False), (None, False)):
        args = build_parser().parse_args(["--scenario", "sqm_w2", "--predictors", "cv", *([flag] if flag else [])])
        assert build_observers(args, _short())[0].config.draw_paths is drawn
