"""Sweeps: real SUMO runs in subprocesses, one made to fail, resume, and the Ray backend on a local Ray."""
from __future__ import annotations

import importlib.util
import json
import shutil
import signal
from pathlib import Path

import pandas as pd
import pytest

from processes import hangup_as_default
from sim_bridge import pool
from sim_bridge.scenario import SCENARIO_DIR
from sim_bridge.sweep import (RunSpec, SweepSpecError, _base_row, load_spec, main, plot_table, predictor_tag,
                              scenario_tag)

REPO = Path(__file__).resolve().parent.parent

SPEC = """
[sweep]
name = "t"
duration = 4
extra_args = ["--warmup", "4", "--no-progress"]
[grid]
scenario = ["sqm_w2"]
seed = [1, 2]
predictor = ["none"]
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


def _failing_scenario(tmp_path: Path) -> Path:
    """A scenario file that loads but whose run fails: SUMO refuses its routes file (a vType with tau -1)."""
    from loop_nets import build_single_lane_net
    (tmp_path / "bad.rou.xml").write_text('<routes><vType id="car" tau="-1"/>'
                                          '<vehicle id="v" type="car" depart="0"><route edges="e"/></vehicle></routes>')
    scenario = tmp_path / "bad.toml"
    scenario.write_text(f'net = "{build_single_lane_net(tmp_path)}"\nduration_s = 10.0\n'
                        f'routes_file = "{tmp_path / "bad.rou.xml"}"\n')
    return scenario


def test_grid_expansion_and_names(tmp_path: Path) -> None:
    spec = load_spec(_write(tmp_path, SPEC.replace('"sqm_w2"', '"sqm_w2", "sqm_w1"')
                            .replace('predictor = ["none"]', 'predictor = ["none", "cv"]\n'
                                     '[grid.driver]\n"car_assertive.tau" = [0.5, 0.8]')))
    assert len(spec.runs) == 2 * 2 * 2 * 2
    assert len({r.run_id for r in spec.runs}) == len(spec.runs)
    cv = next(r for r in spec.runs if r.predictor == "cv")
    cmd = cv.command(tmp_path)
    assert "--predictors" in cmd and "--set" in cmd and "--no-predict" not in cmd


@pytest.mark.parametrize("text, key", [
    ('[grid]\nscenario = ["sqm_w2"]\nseeds = [1]', "seeds"),
    ('[grid]\nscenario = ["sqm_w2"]\nseed = ["one"]', "grid.seed"),
    ('[sweep]\nname = "x"', "grid.scenario"),
    ('[grid]\nscenario = ["sqm_w2"]\n[grid.driver]\n"car_normal.tau" = ["fast"]', "grid.driver.car_normal.tau"),
    ('[sweep]\nduration = [20, 60]\n[grid]\nscenario = ["sqm_w2"]', "sweep.duration"),   # not cut to 20 s
    # the sweep folder is results/sweeps/<name>: these put it elsewhere (an absolute path, above results/sweeps)
    ('[sweep]\nname = "/tmp/x"\n[grid]\nscenario = ["sqm_w2"]', "spec.toml: key 'sweep.name': bad value '/tmp/x' [(]must be a folder name"),
    ('[sweep]\nname = "../../x"\n[grid]\nscenario = ["sqm_w2"]', "key 'sweep.name': bad value '../../x' [(]must"),
    ('[sweep]\nname = 5\n[grid]\nscenario = ["sqm_w2"]', "key 'sweep.name': expected a non-empty string, got 5"),
    ('[grid]\nscenario = ["sqm_w2"]\nseed = [1, 1]', "share the run folder"),              # one folder, two writers
    ('[grid]\nscenario = ["sqm_w2"]\ndemand_scale = [1.0, 1.0000004]', "share the run folder"),
    ('sweep = 3\n[grid]\nscenario = ["sqm_w2"]', "'sweep' must be a table"),          # was a TypeError
    ('grid = "x"', "'grid' must be a table"),                                         # was "unknown key 'x'"
    ('[grid]\nscenario = ["sqm_w2"]\ndriver = 3', "grid.driver' must be a table"),     # was an AttributeError
    ('[grid]\nscenario = []', "grid.scenario' is an empty list"),                     # was a KeyError 'run_id'
    # the runs' own scenario check, listing the valid names as --scenario does: were failed rows after the others ran
    ('[grid]\nscenario = ["sqm_w2", "no_such_site"]',
     "grid.scenario': unknown scenario 'no_such_site'; valid scenarios: i80, sqm_w1, sqm_w2, us101"),
    ('[grid]\nscenario = ["no/such.toml"]', "grid.scenario': unknown scenario 'no/such.toml'"),
    ('[grid]\nscenario = ["sqm_w2"]\nseed = []', "grid.seed' is an empty list"),
    ('[grid]\nscenario = ["sqm_w2"]\n[grid.driver]\n"car_normal.tau" = []', "grid.driver.car_normal.tau' is an empty"),
    # the "none" point runs with --no-predict, which refuses these: were failed rows after the other points ran
    ('[sweep]\nextra_args = ["--predict-every", "10"]\n[grid]\nscenario = ["sqm_w2"]\npredictor = ["none", "cv"]',
     "sweep.extra_args': --predict-every acts only with prediction on"),
    ('[sweep]\nextra_args = ["--conflict=5"]\n[grid]\nscenario = ["sqm_w2"]', "--conflict-every acts"),   # abbreviated
    # flags the sweep sets for each run: added after them, these won silently (one --out for every run, outside the
    # sweep folder; --seed 9 run in folders named seed0)
    ('[sweep]\nextra_args = ["--out", "/tmp/x"]\n[grid]\nscenario = ["sqm_w2"]',
     "spec.toml: key 'sweep.extra_args': --out is set by the sweep [(]--out[)] for each run; give it there"),
    ('[sweep]\nextra_args = ["--see=9"]\n[grid]\nscenario = ["sqm_w2"]', "'sweep.extra_args': --seed is set by grid.seed"),
    ('[sweep]\nextra_args = ["--se=9"]\n[grid]\nscenario = ["sqm_w2"]',       # was the run's usage text, exit 2
     "spec.toml: key 'sweep.extra_args': ambiguous option: --se=9 could match --seed, --set$"),
    ('[sweep]\nextra_args = ["--scenario", "sqm_w1"]\n[grid]\nscenario = ["sqm_w2"]', "--scenario is set by grid.scenario"),
    ('[sweep]\nextra_args = ["--set", "car.tau=1"]\n[grid]\nscenario = ["sqm_w2"]', "--set is set by grid.driver"),
    ('[sweep]\nextra_args = ["--duration", "5"]\n[grid]\nscenario = ["sqm_w2"]', "--duration is set by sweep.duration"),
    ('[sweep]\nextra_args = ["--predictors", "ca"]\n[grid]\nscenario = ["sqm_w2"]\npredictor = ["cv"]',
     "--predictors is set by grid.predictor"),
    # a sumo-gui window per run (with DISPLAY unset every run failed alike, as rows after the others started)
    ('[sweep]\nextra_args = ["--gui"]\n[grid]\nscenario = ["sqm_w2"]', "'sweep.extra_args': --gui opens a sumo-gui window per run"),
    ('[sweep]\nextra_args = ["--predict-every", "abc"]\n[grid]\nscenario = ["sqm_w2"]\npredictor = ["cv"]',
     "sweep.extra_args': argument --predict-every: invalid int value"),
    # the runs' own predictor check (sim_bridge.run.predictor_spec): were failed rows after the other points ran
    ('[grid]\nscenario = ["sqm_w2"]\npredictor = ["cv", "nosuch"]', "grid.predictor': value 'nosuch': unknown"),
    ('[grid]\nscenario = ["sqm_w2"]\npredictor = ["lagat=no/such.pt,cv"]',
     "grid.predictor': value 'lagat=no/such.pt,cv': predictor 'lagat': checkpoint no/such.pt not found"),
    ('[grid]\nscenario = ["sqm_w2"]\npredictor = ["mine=no_such_module_q:P"]',
     "grid.predictor': value 'mine=no_such_module_q:P': predictor 'mine' [(]no_such_module_q:P[)]: cannot import no_such_module_q"),
    ('[sweep]\nextra_args = ["--checkpoint", "no/such.pt"]\n[grid]\nscenario = ["sqm_w2"]\npredictor = ["cv"]',
     "sweep.extra_args': --checkpoint no/such.pt: file not found"),
    # the runs' own checks of their settings (ScenarioConfig.with_overrides & co.): loaded, and every run failed
    ('[sweep]\nduration = -5\n[grid]\nscenario = ["sqm_w2"]',
     "spec.toml: key 'sweep.duration': duration_s [(]--duration[)]: bad value -5.0 [(]must be > 0[)]"),
    ('[sweep]\nduration = 0.01\n[grid]\nscenario = ["sqm_w2"]', "'sweep.duration': duration_s [(]--duration[)]: 0.01 is shorter than one 0.1 s step"),
    ('[grid]\nscenario = ["sqm_w2"]\nseed = [1, -1]',
     "spec.toml: key 'grid.seed': seed [(]--seed[)]: bad value -1 [(]must be within [[]0, 2147483647[]][)]"),
    ('[sweep]\nbase_seed = -3\n[grid]\nscenario = ["sqm_w2"]', "'sweep.base_seed': seed [(]--seed[)]: bad value -3"),
    ('[sweep]\nextra_args = ["--warmup", "-3"]\n[grid]\nscenario = ["sqm_w2"]',
     "'sweep.extra_args': warmup_s [(]--warmup[)]: bad value -3.0"),
    ('[grid]\nscenario = ["sqm_w2"]\ndemand_scale = [1.0, -1.0]', "'grid.demand_scale': [^ ]*sqm_w2.toml: --demand-scale -1.0: must be"),
    ('[grid]\nscenario = ["sqm_w2"]\n[grid.driver]\n"car_assertive.tau" = [0.5, -1.0]',
     "'grid.driver.car_assertive.tau': [^ ]*sqm_w2.toml: --set car_assertive.tau=-1: vtype 'car_assertive', "
     "parameter 'tau': bad value -1.0 [(]must be > 0[)]"),
])
def test_bad_spec_names_the_key(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(SweepSpecError, match=key.replace(".", r"\.")):
        load_spec(_write(tmp_path, text))


def test_a_scenario_or_checkpoint_path_is_taken_from_the_sweep_files_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A spec and its scenario and checkpoint unpacked together, run from elsewhere: was 'unknown scenario mine.toml',
    'checkpoint my.pt not found' (paths were taken from the working directory only); from the spec's own folder the
    run folder's name is as before."""
    (tmp_path / "paper").mkdir()
    (tmp_path / "paper" / "mine.toml").write_text((SCENARIO_DIR / "sqm_w2.toml").read_text())
    spec = _write(tmp_path / "paper", '[grid]\nscenario = ["mine.toml"]')
    monkeypatch.chdir(tmp_path)
    run = load_spec(Path("paper/spec.toml")).runs[0]
    assert run.scenario == "paper/mine.toml" and run.command(Path("o"))[4] == "paper/mine.toml"
    shutil.copy(REPO / "results" / "reference" / "lagat_finetuned.pt", tmp_path / "paper" / "my.pt")
    _write(tmp_path / "paper", '[grid]\nscenario = ["mine.toml"]\npredictor = ["lagat=my.pt,cv", "cv"]')
    assert [r.predictor for r in load_spec(Path("paper/spec.toml")).runs] == ["lagat=paper/my.pt,cv", "cv"]
    monkeypatch.chdir(tmp_path / "paper")                 # from the spec's folder: the path and its folder as before
    assert load_spec(Path("spec.toml")).runs[0].run_id == RunSpec("mine.toml", 0, predictor="lagat=my.pt,cv").run_id
    assert spec.is_file()


def test_a_malformed_scenario_file_is_refused_at_load(tmp_path: Path) -> None:
    (tmp_path / "mine.toml").write_text("duration_s = 10.0\nwarmup = 3\n")
    with pytest.raises(SweepSpecError, match=r"grid\.scenario': .*mine\.toml.*'warmup'"):
        load_spec(_write(tmp_path, f'[grid]\nscenario = ["sqm_w2", "{tmp_path / "mine.toml"}"]'))


def test_own_predictor_module_is_found_not_run_at_load(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Loading stays cheap: the module is located, not imported (a user's may load weights); "none" stays valid;
    a remote Ray cluster's workers may hold a module this machine lacks (``find_modules=False``)."""
    (tmp_path / "heavy_pred_q.py").write_text("raise RuntimeError('imported at load')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = load_spec(_write(tmp_path, '[grid]\nscenario = ["sqm_w2"]\npredictor = ["none", "mine=heavy_pred_q:P,cv"]'))
    assert [r.predictor for r in spec.runs] == ["none", "mine=heavy_pred_q:P,cv"]
    assert load_spec(_write(tmp_path, '[grid]\nscenario = ["sqm_w2"]\npredictor = ["mine=absent_q:P"]'),
                     find_modules=False).runs


def test_prediction_flags_in_extra_args_are_kept_where_every_point_predicts(tmp_path: Path) -> None:
    spec = load_spec(_write(tmp_path, '[sweep]\nextra_args = ["--warmup", "5", "--predict-every", "3"]\n'
                                      '[grid]\nscenario = ["sqm_w2"]\npredictor = ["cv"]'))
    assert spec.runs[0].command(tmp_path)[-4:] == ["--warmup", "5", "--predict-every", "3"]


def test_four_runs_one_failing_then_resume(tmp_path: Path) -> None:
    bad = _failing_scenario(tmp_path)
    spec, out = _write(tmp_path, SPEC.replace('"sqm_w2"', f'"sqm_w2", "{bad}"')), tmp_path / "out"
    assert main([str(spec), "--workers", "2", "--out", str(out)]) == 1   # failures make the exit code 1
    table = pd.read_csv(out / "sweep.csv")
    assert len(table) == 4
    failed = table[table.status == "failed"]
    assert set(failed.scenario) == {str(bad)} and failed.error.str.startswith("error: SUMO failed to start").all()
    ok = table[table.status == "ok"]
    assert len(ok) == 2 and (ok["sim.vehicles_inserted"] > 0).all()
    # a 4 s run cannot log the 10 device conflicts sqm_w2's calibration targets ask of a full run
    assert (~ok["targets_met"]).all() and ok["targets_missed"].str.contains("device TTC conflicts").all()
    for run_id in ok.run_id:
        assert json.loads((out / run_id / "metrics.json").read_text())["partial"] is False
    # The same seed gives the same numbers; different seeds may differ.
    before = ok.set_index("run_id")["sim.vehicles_inserted"].to_dict()
    main([str(spec), "--workers", "2", "--out", str(out)])
    again = pd.read_csv(out / "sweep.csv").set_index("run_id")
    assert (again.loc[list(before), "status"] == "skipped").all()
    assert (again.loc[failed.run_id, "status"] == "failed").all()      # failures are retried, not skipped
    assert again.loc[list(before), "sim.vehicles_inserted"].to_dict() == before
    assert pd.read_parquet(out / "sweep.parquet").shape[0] == 4


def test_the_bars_are_drawn_on_a_terminal_only(tmp_path: Path, capsys, monkeypatch) -> None:
    """The sweep's bar was written wherever stderr went, and each run's into its sweep_stdout.log: a batch log got
    carriage-return garbage. Now on a terminal only (here a pseudo-terminal); the run's summary stays in its log."""
    from processes import terminal_stderr, written
    spec = _write(tmp_path, SPEC.replace(', "--no-progress"', "").replace("seed = [1, 2]", "seed = [1]"))
    out = tmp_path / "out"
    assert main([str(spec), "--workers", "1", "--out", str(out)]) == 0
    assert "\r" not in capsys.readouterr().err                       # pytest's capture: not a terminal
    (run_id,) = pd.read_csv(out / "sweep.csv").run_id
    log = (out / run_id / "sweep_stdout.log").read_text()
    assert "\r" not in log and "run folder:" in log
    with terminal_stderr(monkeypatch) as (leader, tty):
        assert main([str(spec), "--workers", "1", "--out", str(out)]) == 0          # the run is skipped
        tty.flush()
        assert "sweep: 100%" in written(leader)


def test_a_value_the_folder_name_rounds_reaches_the_run_exactly() -> None:
    cmd = RunSpec("sqm_w2", 1, demand_scale=1.0000004, driver=(("car_normal.tau", 0.5),)).command(Path("o"))
    assert cmd[cmd.index("--demand-scale") + 1] == "1.0000004" and "car_normal.tau=0.5" in cmd


def test_ctrl_c_stops_the_sweep_and_leaves_a_table_of_what_ran(tmp_path: Path) -> None:
    """Ctrl-C from a terminal reaches the sweep's process group; the sweep passes it on to its runs (each in a group
    of its own, so they get it once): no further run starts, the run under way keeps a partial folder, and
    sweep.csv says which ran, which was interrupted and which did not run."""
    import os
    import signal
    import subprocess
    import sys
    import time
    spec = _write(tmp_path, SPEC.replace("seed = [1, 2]", "seed = [1, 2, 3, 4]")
                  .replace("duration = 4", "duration = 300"))
    out = tmp_path / "out"
    out.mkdir()
    (out / "sweep.png").write_bytes(b"an earlier sweep's figure")    # must not stay beside this sweep's table
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.sweep", str(spec), "--workers", "1", "--out", str(out)],
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not any(out.glob("*/provenance.json")) and time.time() < deadline:   # a run is starting SUMO
        time.sleep(0.1)
    time.sleep(1.5)                                        # inside its 300 s (~5 s of wall) of steps
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "INTERRUPTED" in err, err
    table = pd.read_csv(out / "sweep.csv").set_index("run_id")
    assert len(table) == 4 and (table.status == "interrupted").sum() == 1, table.status
    assert (table.status == "not run (interrupted)").sum() >= 2
    cut = json.loads((out / table.index[table.status == "interrupted"][0] / "metrics.json").read_text())
    assert cut["partial"] is True and "interrupted" in cut["partial_reason"]
    assert not (out / "sweep.png").exists()                # no finished run to plot


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_or_sighup_to_the_sweep_stops_its_runs_and_leaves_a_table(tmp_path: Path, signum: int) -> None:
    """``kill PID``, a batch scheduler's SIGTERM or a closed terminal's SIGHUP to the sweep ended it at once, and
    the run under way (in a process group of its own) went on to its end, orphaned, with no sweep table. Now the
    sweep passes the signal on (the run stops as a lone run does: SIGTERM with a partial folder, SIGHUP at
    once), starts no further run, writes the table
    (the run ``terminated (SIG...)``, the others ``not run (interrupted)``) and exits 128 + the signal's number,
    nothing of it left running."""
    import os
    import subprocess
    import sys
    import time
    from processes import session_state
    spec = _write(tmp_path, SPEC.replace("seed = [1, 2]", "seed = [1, 2, 3]")
                  .replace("duration = 4", "duration = 300"))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.sweep", str(spec), "--workers", "1", "--out", str(out)],
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=hangup_as_default)
    try:
        deadline = time.time() + 120
        while not any(out.glob("*/provenance.json")) and time.time() < deadline:   # a run is starting SUMO
            time.sleep(0.1)
        time.sleep(1.5)                                    # inside its 300 s (~5 s of wall) of steps
        os.kill(proc.pid, signum)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum and f"INTERRUPTED ({name})" in err and "Traceback" not in err, \
        (proc.returncode, err)
    time.sleep(0.5)                                        # a run still going would show now
    assert session_state(proc.pid) == "gone"
    table = pd.read_csv(out / "sweep.csv")
    assert sorted(table.status) == ["not run (interrupted)"] * 2 + [f"terminated ({name})"], table.status


@pytest.fixture(scope="module")
def predicting_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One sweep folder for the tests of predicting runs: sqm_w2 given as a path, two seeds, a ``--predictors``
    list (two sweeps of their own before, one per test). No run figures: the pool draws its own from the tables."""
    tmp = tmp_path_factory.mktemp("predicting_sweep")
    text = SPEC.replace('"sqm_w2"', f'"{SCENARIO_DIR / "sqm_w2.toml"}"').replace('["none"]', '["cv,ca"]')
    text = text.replace("duration = 4", "duration = 12").replace('"--warmup", "4"', '"--warmup", "30", "--no-plots"')
    out = tmp / "out"
    assert main([str(_write(tmp, text)), "--workers", "2", "--out", str(out)]) == 0
    return out


def test_runs_with_several_predictors_start_and_pool(predicting_sweep: Path, tmp_path: Path) -> None:
    """A ``--predictors`` list in the run folder's name once made SUMO split its file options at the comma."""
    out = predicting_sweep
    table = pd.read_csv(out / "sweep.csv")
    assert list(table.run_id.str.endswith("p-cv+ca")) == [True, True]
    assert (table["ade_5s"] == table["prediction.cv.5s.ade"]).all() and table["ade_5s"].notna().all()
    assert pool.main([str(out), "--out", str(tmp_path / "pooled")]) == 0        # a sweep's folder pools its runs
    written = {f.name for f in (tmp_path / "pooled").iterdir()}
    assert {"pooled.json", "pooled.md", "provenance.json", "prediction_by_horizon.png",
            "conflict_pr_by_horizon.png", "conflict_leads.png"} == written


def test_sweep_png_draws_each_swept_parameter_and_says_what_a_point_averages(tmp_path: Path, monkeypatch) -> None:
    """The demo grid (demand × assertive tau × seed): each point against demand was the mean of its four runs,
    both taus and both seeds, under one line labelled 'sqm_w2 / cv', so the tau effect the sweep is for was
    averaged away without a word. Now one line per tau, each point the mean over the seeds (said in the title),
    and the axes say what they measure and in which unit."""
    from lagat import plots
    figs, save = [], plots.save_figure
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, dpi=110: (figs.append(fig), save(fig, path, dpi))[1])
    rows = []
    for spec in load_spec(REPO / "scenarios" / "sweeps" / "demo.toml").runs:    # a run's table row, its metrics
        row = _base_row(spec)                                                  # a made-up function of its point
        speed = 20.0 - 5.0 * row["demand_scale"] - 4.0 * row["driver.car_assertive.tau"] + 0.1 * row["seed"]
        rows.append({**row, "status": "ok", "sim.mean_speed_mps": speed, "ade_5s": 2.0 + row["seed"] / 10})
    table = pd.DataFrame(rows)
    assert plot_table(table, tmp_path) == tmp_path / "sweep.png"
    speed_ax, ade_ax = figs[0].axes
    lines = {ln.get_label(): ln for ln in speed_ax.get_lines()}
    assert set(lines) == {"sqm_w2 / cv, car_assertive.tau = 0.5", "sqm_w2 / cv, car_assertive.tau = 0.8"}
    for label, ln in lines.items():
        tau = float(label.rsplit("= ", 1)[1])
        assert list(ln.get_xdata()) == [0.8, 1.0]
        want = [table[(table.demand_scale == d) & (table["driver.car_assertive.tau"] == tau)]["sim.mean_speed_mps"]
                .mean() for d in (0.8, 1.0)]
        assert list(ln.get_ydata()) == pytest.approx(want)
    assert figs[0]._suptitle.get_text() == "each point: the mean over seeds 1, 2"
    assert speed_ax.get_ylabel() == "mean speed (m/s)" and ade_ax.get_ylabel().endswith("(m)")


def test_sweep_png_gives_each_predictor_its_colour_of_every_figure(tmp_path: Path, monkeypatch) -> None:
    """Its lines took matplotlib's colour cycle: LA-GAT was green or red, constant velocity blue or orange, by the
    line's place in the figure. Now the palette's colour per predictor, a line style and marker per other value."""
    from matplotlib.colors import to_rgba

    from lagat import plots
    figs, save = [], plots.save_figure
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, dpi=110: (figs.append(fig), save(fig, path, dpi))[1])
    rows = []
    for spec in load_spec(REPO / "scenarios" / "sweeps" / "demo.toml").runs:
        for predictor in ("lagat", "cv", "mine=my_pred:P"):
            row = {**_base_row(spec), "predictor": predictor}
            speed = 20.0 - 5.0 * row["demand_scale"] - 4.0 * row["driver.car_assertive.tau"]
            rows.append({**row, "run_id": f"{row['run_id']}-{predictor}", "status": "ok", "sim.mean_speed_mps": speed})
    assert plot_table(pd.DataFrame(rows), tmp_path) == tmp_path / "sweep.png"
    lines = figs[0].axes[0].get_lines()
    colours = plots.palette(["lagat", "cv", "mine=my_pred:P"])
    assert colours["lagat"] == "tab:red" and colours["cv"] == "tab:blue"
    for ln in lines:
        predictor = ln.get_label().split(" / ")[1].split(",")[0]
        assert to_rgba(ln.get_color()) == to_rgba(colours[predictor]), ln.get_label()
    styles = {(ln.get_label().rsplit("= ", 1)[1], ln.get_linestyle(), ln.get_marker()) for ln in lines}
    assert len(lines) == 6 and len(styles) == 2 and len({s[1:] for s in styles}) == 2   # a style per tau


def test_sweep_png_draws_none_and_predictor_lists_unlike_any_predictor(tmp_path: Path, monkeypatch) -> None:
    """A ``predictor = "none"`` point and a value listing several took the palette's colours of labelled checkpoints
    (``lagat,cv`` the brown a run gives its first ``LABEL=FILE``), so they read as a checkpoint's line. Now a colour
    the palette never gives and hollow markers; a labelled checkpoint keeps its filled palette colour."""
    from matplotlib.colors import to_rgba

    from lagat import plots
    figs, save = [], plots.save_figure
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, dpi=110: (figs.append(fig), save(fig, path, dpi))[1])
    values = ("ttc10=ck.pt", "none", "lagat,cv", "cv")
    rows = [{"run_id": f"{p}-{ds}", "scenario": "sqm_w2", "predictor": p, "demand_scale": ds, "seed": 1,
             "status": "ok", "sim.mean_speed_mps": 10 * ds + k} for k, p in enumerate(values) for ds in (0.8, 1.0)]
    assert plot_table(pd.DataFrame(rows), tmp_path) == tmp_path / "sweep.png"
    lines = {ln.get_label().split(" / ")[1]: ln for ln in figs[0].axes[0].get_lines()}
    taken = {to_rgba(c) for c in [*plots.COLOURS.values(), *plots.LABEL_COLOURS]}
    for value in ("none", "lagat,cv"):
        ln = lines[value]
        assert to_rgba(ln.get_color()) not in taken and to_rgba(ln.get_markerfacecolor()) == to_rgba("white"), value
    assert to_rgba(lines["none"].get_color()) != to_rgba(lines["lagat,cv"].get_color())
    assert to_rgba(lines["ttc10=ck.pt"].get_color()) == to_rgba(plots.palette(["ttc10"])["ttc10"])
    for value in ("ttc10=ck.pt", "cv"):
        assert to_rgba(lines[value].get_markerfacecolor()) == to_rgba(lines[value].get_color()), value


def test_predictor_tags_are_folder_names() -> None:
    assert predictor_tag("cv") == "cv" and predictor_tag("lagat,cv") == "lagat+cv"
    a, b = predictor_tag("ttc10=results/a/lagat.pt,cv"), predictor_tag("ttc10=results/b/lagat.pt,cv")
    assert a.startswith("ttc10+cv-") and a != b and "/" not in a + b


def test_a_run_sumo_refuses_to_start_has_the_cause_first_in_the_error_column(tmp_path: Path) -> None:
    from sim_bridge.sweep import execute
    row = execute(RunSpec(scenario=str(_failing_scenario(tmp_path)), seed=1), str(tmp_path / "out"))
    assert row["status"] == "failed" and row["returncode"] == 1
    assert (tmp_path / "out" / row["run_id"] / "sweep_stdout.log").is_file()
    assert row["error"].startswith("error: SUMO failed to start: Invalid Car-Following-Model Attribute tau")


def test_a_scenario_given_as_a_path_runs_inside_the_sweep_folder_and_pools(predicting_sweep: Path,
                                                                         tmp_path: Path) -> None:
    """The path once went into the folder name: an absolute one put the run outside the sweep folder."""
    out = predicting_sweep
    run_id = pd.read_csv(out / "sweep.csv").run_id.tolist()
    assert len(run_id) == 2 and all(r.startswith("sqm_w2-") and (out / r / "metrics.json").is_file() for r in run_id)
    assert pool.main([str(out), "--out", str(tmp_path / "pooled"), "--no-plots"]) == 0


def test_scenario_tags_are_folder_names() -> None:
    assert scenario_tag("sqm_w2") == "sqm_w2"
    a, b, c = (scenario_tag(p) for p in ("/a/my w2.toml", "/b/my w2.toml", "rel/dir/my w2.toml"))
    assert a.startswith("my_w2-") and len({a, b, c}) == 3 and "/" not in a + b + c


def test_unfinished_run_is_not_skipped(tmp_path: Path) -> None:
    run = RunSpec(scenario="sqm_w2", seed=3, duration=3, extra_args=("--warmup", "2", "--no-progress"))
    folder = tmp_path / run.run_id
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps({"partial": True}))
    from sim_bridge.sweep import execute
    row = execute(run, str(tmp_path))
    assert row["status"] == "ok"
    assert json.loads((folder / "metrics.json").read_text())["partial"] is False


def test_a_run_of_an_edited_scenario_file_is_not_finished(tmp_path: Path) -> None:
    from lagat.provenance import file_digest
    from sim_bridge.sweep import is_finished
    scenario, folder = tmp_path / "site.toml", tmp_path / "run"
    scenario.write_text("duration_s = 60.0\n")
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps({"partial": False}))
    assert is_finished(folder, scenario)                   # older run folder: nothing recorded to compare with
    (folder / "provenance.json").write_text(json.dumps({"inputs": {"scenario": file_digest(scenario)}}))
    assert is_finished(folder, scenario)
    scenario.write_text("duration_s = 90.0\n")
    assert not is_finished(folder, scenario)


def test_a_run_whose_routes_file_or_checkpoint_was_edited_in_place_is_not_finished(tmp_path: Path) -> None:
    """A user's scenario names its routes file and net by path, the command line its checkpoints: the same paths
    with other contents (routes edited, a model retrained into the same best.pt) are another run (was: skipped,
    the old figures kept). A built site net is not compared (netconvert stamps its date into the file)."""
    from lagat.provenance import file_digest
    from sim_bridge.sweep import is_finished
    routes, ckpt, folder = tmp_path / "my.rou.xml", tmp_path / "best.pt", tmp_path / "run"
    built = tmp_path / "_build" / "site-0123.net.xml"
    built.parent.mkdir()
    for f, text in ((routes, "<routes/>"), (ckpt, "weights 1"), (built, "<net/>")):
        f.write_text(text)
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps({"partial": False}))
    inputs = {"scenario": None, "network": file_digest(built), "routes": file_digest(routes),
              "checkpoint.lagat": file_digest(ckpt), "checkpoint.cv": None}
    (folder / "provenance.json").write_text(json.dumps({"inputs": inputs}))
    assert is_finished(folder)
    built.write_text("<net/><!-- rebuilt on another day -->")
    assert is_finished(folder)
    ckpt.write_text("weights 2")
    assert not is_finished(folder)
    ckpt.write_text("weights 1")
    routes.write_text('<routes><flow id="f"/></routes>')
    assert not is_finished(folder)


def test_a_run_made_by_another_command_is_not_finished(tmp_path: Path) -> None:
    from sim_bridge.sweep import RunSpec, is_finished
    folder = tmp_path / "run"
    short, full = RunSpec("sqm_w2", 1, duration=4.0), RunSpec("sqm_w2", 1, duration=400.0)
    assert short.run_id == full.run_id                     # the folder name does not carry the duration
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps({"partial": False}))
    (folder / "provenance.json").write_text(json.dumps({"inputs": {"scenario": None},
                                                        "command": ["/other/python", *short.command(folder)[1:]]}))
    assert is_finished(folder, None, short.command(tmp_path / "moved"))   # interpreter and --out do not count
    assert not is_finished(folder, None, full.command(folder))


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray extra not installed")
def test_ray_backend_local(tmp_path: Path) -> None:
    spec = _write(tmp_path, SPEC)
    out = tmp_path / "ray"
    try:
        assert main([str(spec), "--backend", "ray", "--workers", "2", "--out", str(out)]) == 0
    finally:
        import ray
        ray.shutdown()
    table = pd.read_csv(out / "sweep.csv")
    assert list(table.status) == ["ok", "ok"]


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray extra not installed")
def test_sigterm_to_a_ray_sweep_takes_its_ctrl_c_path(tmp_path: Path) -> None:
    """``ray.init`` set Ray's own SIGTERM handlers (its core worker's aborts): a SIGTERM to a Ray sweep ended it with
    exit -6, no table, and the run under way killed (no metrics.json, its trajectories in a temp file). Now it is the
    Ray sweep's Ctrl-C path: the tasks cancelled (the running one's run stops partial), the table written, exit 143."""
    import os
    import subprocess
    import sys
    import time
    spec = _write(tmp_path, SPEC.replace("seed = [1, 2]", "seed = [1, 2, 3]").replace("duration = 4", "duration = 300"))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.sweep", str(spec), "--backend", "ray", "--workers", "1",
                             "--out", str(out)], start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 180
        while not any(out.glob("*/provenance.json")) and time.time() < deadline:   # Ray up, a run starting SUMO
            time.sleep(0.1)
        time.sleep(1.5)                                    # inside its 300 s (~5 s of wall) of steps
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=90)
    finally:
        proc.kill()
    assert proc.returncode == 143 and "INTERRUPTED (SIGTERM)" in err and "Traceback" not in err, \
        (proc.returncode, err[-2000:])
    table = pd.read_csv(out / "sweep.csv").set_index("run_id")
    assert sorted(table.status) == ["interrupted"] + ["not run (interrupted)"] * 2, table.status
    cut = json.loads((out / table.index[table.status == "interrupted"][0] / "metrics.json").read_text())
    assert cut["partial"] is True and "interrupted" in cut["partial_reason"]


def test_workers_below_one_are_refused_before_anything_starts(tmp_path: Path) -> None:
    """Ray would start with no CPU and wait for ever; the local pool would fail after making the folder."""
    for backend in ("local", "ray"):
        with pytest.raises(SystemExit) as exc:
            main([str(_write(tmp_path, SPEC)), "--workers", "0", "--backend", backend, "--out", str(tmp_path / "o")])
        assert exc.value.code == 2 and not (tmp_path / "o").exists()


def test_a_cancelled_task_passes_the_interrupt_on_to_its_run() -> None:
    """Ray cancels a running task by raising KeyboardInterrupt in it; its run (in another process group, so no
    terminal Ctrl-C reaches it) must get SIGINT and stop as a partial run, not finish or be killed."""
    import signal
    import subprocess
    import sys
    import time
    from sim_bridge.sweep import _wait
    child = subprocess.Popen([sys.executable, "-c", "import sys, time\ntry:\n    time.sleep(60)\n"
                              "except KeyboardInterrupt:\n    sys.exit(130)"])

    def cancel(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, cancel)
    try:
        time.sleep(1.0)                                  # the child is past its start-up
        signal.setitimer(signal.ITIMER_REAL, 0.5)
        t = time.perf_counter()
        assert _wait(child, grace_s=30) == 130
        assert time.perf_counter() - t < 20
    finally:
        signal.signal(signal.SIGALRM, previous)
        child.kill()


def test_runs_whose_folders_together_cannot_fit_on_the_disk_are_refused_before_any_starts(tmp_path: Path,
                                                                                       capsys) -> None:
    """Each run checked only its own --duration as it started (``check_room``), so a sweep of runs that fit one by
    one, not together, started and filled the disk partway; now refused before the first, its --out not made. Each
    of the two runs here would take 0.6 of the disk's free space at the least a run folder takes (50 MB per
    simulated hour). (Their scenario's SUMO refuses to start: unrefused, they end at once, not in days.)"""
    import re
    import shutil
    seconds = round(0.6 * shutil.disk_usage(tmp_path).free / 50e6 * 3600)
    spec = _write(tmp_path, SPEC.replace("duration = 4", f"duration = {seconds}")
                  .replace('"sqm_w2"', f'"{_failing_scenario(tmp_path)}"'))
    out = tmp_path / "new" / "o"
    with pytest.raises(SystemExit) as stop:
        main([str(spec), "--workers", "1", "--out", str(out)])
    assert stop.value.code == 2 and re.fullmatch(
        rf"error: 2 runs to run, {2 * seconds:,} simulated seconds in all: their run folders would take at least "
        rf"[\d.,]+ [GT]B \(50 MB per simulated hour, free-flowing sqm_w2; up to 600 MB, congested sqm_w1\), more than "
        rf"the .* free for {re.escape(str(out))}: give fewer or shorter runs, or an --out on a disk with room\n",
        capsys.readouterr().err)
    assert not (tmp_path / "new").exists()
