"""Scenario files load and validate: an unknown key or bad value names the file and the key."""
from __future__ import annotations

from pathlib import Path

import pytest

from sim_bridge.scenario import (CAR_FOLLOW_MODELS, ScenarioError, list_scenarios, load_scenario, routes_xml,
                                 user_scenario)

# a small valid scenario (independent of the calibrated files, which change with calibration)
GOOD = """
name = "tiny"
net = "sqm_w2"
duration_s = 400.0
seed = 1

[ssm]
range_m = 50.0

[[vtypes]]
id = "car"
probability = 0.9
params = { tau = 0.9, sigma = 0.5 }

[[vtypes]]
id = "lorry_driver"
vclass = "truck"
probability = 0.1

[[flows]]
id = "main"
route = ["w2_a", "w2_b", "w2_c"]
vehs_per_hour = 11000.0
depart_lane = "random"
"""


def test_all_scenarios_load() -> None:
    names = list_scenarios()
    assert {"sqm_w1", "sqm_w2", "us101", "i80"} <= set(names)
    for name in names:
        cfg = load_scenario(name)
        assert cfg.step_s == 0.1 and cfg.ssm.thresholds == (1.5, 3.4, 2.0)
        assert cfg.ssm.measures == ("TTC", "DRAC", "PET") and cfg.sumo.collision_action == "warn"
        assert sum(v.probability for v in cfg.vtypes) == pytest.approx(1.0)
    assert load_scenario("sqm_w2").duration_s == 400 and load_scenario("sqm_w1").duration_s == 333


def test_unknown_scenario_lists_valid_names() -> None:
    with pytest.raises(ScenarioError, match=r"unknown scenario 'nope'; valid scenarios: .*sqm_w1.*sqm_w2"):
        load_scenario("nope")


@pytest.mark.parametrize("name", ["SQM_W2", "sqm-w2", "sqm_w2.toml", "sqmw2"])
def test_a_name_close_to_a_scenario_says_which_one_was_meant(name: str, tmp_path: Path, monkeypatch) -> None:
    """Another case, a dash, a .toml suffix without a path (from another folder) or a typo: the valid names were
    listed, the one meant not pointed at."""
    monkeypatch.chdir(tmp_path)          # no sqm_w2.toml here: the name is looked up in scenarios/
    with pytest.raises(ScenarioError) as exc:
        load_scenario(name)
    assert str(exc.value) == (f"unknown scenario {name!r}; valid scenarios: i80, sqm_w1, sqm_w2, us101; "
                              "did you mean 'sqm_w2'?")


def test_a_name_close_to_none_gets_no_guess() -> None:
    with pytest.raises(ScenarioError) as exc:
        load_scenario("no_such_site")
    assert str(exc.value) == "unknown scenario 'no_such_site'; valid scenarios: i80, sqm_w1, sqm_w2, us101"


def test_a_missing_scenario_folder_says_the_package_is_used_from_its_checkout(tmp_path: Path) -> None:
    """A non-editable install has no scenarios/ beside the package: say so, not "valid scenarios: " (none)."""
    with pytest.raises(ScenarioError, match=r"no scenario folder .*missing.*pip install -e \."):
        load_scenario("sqm_w2", scenario_dir=tmp_path / "missing")


def _load(tmp_path: Path, text: str):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return load_scenario(str(p)), p


@pytest.mark.parametrize("edit, key", [
    (("duration_s = 400.0", "duraton_s = 400.0"), "duraton_s"),
    (("duration_s = 400.0", "duration_s = -5.0"), "duration_s"),
    (("tau = 0.9", "tua = 0.9"), "vtypes[0].params.tua"),
    (("tau = 0.9", "tau = 0.0"), "vtypes[0].params.tau"),
    (("tau = 0.9", 'tau = "slow"'), "vtypes[0].params.tau"),
    (('vclass = "truck"', 'vclass = "lorry"'), "vtypes[1].vclass"),
    (("vehs_per_hour = 11000.0", 'vehs_per_hour = "lots"'), "flows[0].vehs_per_hour"),
    (('depart_lane = "random"', 'depart_lane = "left"'), "flows[0].depart_lane"),
    (("range_m = 50.0", "range_m = 50.0\nradius = 3"), "ssm.radius"),
    (("seed = 1", "seed = 1.5"), "seed"),
    (("seed = 1", "seed = 1\nstep_s = 0.2"), "step_s"),           # the model and the layouts are 10 Hz
    (("range_m = 50.0", 'range_m = 50.0\nmeasures = ["TTC", "TTC", "PET"]'), "ssm.measures"),   # SUMO: device off
    (("range_m = 50.0", "range_m = 50.0\nmeasures = []\nthresholds = []"), "ssm.measures"),
])
def test_bad_key_or_value_names_file_and_key(tmp_path: Path, edit: tuple[str, str], key: str) -> None:
    assert edit[0] in GOOD
    with pytest.raises(ScenarioError) as err:
        _load(tmp_path, GOOD.replace(edit[0], edit[1], 1))
    msg = str(err.value)
    assert "bad.toml" in msg and repr(key) in msg


LORRY = 'vclass = "truck"\n'         # the second vtype (no params): a model and params are added after it


@pytest.mark.parametrize("edit, key, problem", [
    # [targets]: shares of a whole (mean speed / limit, incidents / vehicles inserted) lie in [0, 1]
    (("seed = 1", "seed = 1\n[targets]\nmin_speed_share = 5"), "targets.min_speed_share",
     "bad value 5 (must be within [0, 1])"),
    (("seed = 1", "seed = 1\n[targets]\nmax_incident_share = 1.5"), "targets.max_incident_share",
     "bad value 1.5 (must be within [0, 1])"),
    # a car-following parameter the vtype's model does not read (SUMO would ignore it silently)
    (("sigma = 0.5", "sigma = 0.5, delta = 2.0"), "vtypes[0].params.delta",
     "car_follow_model 'Krauss' has no delta: SUMO would ignore delta = 2 (delta applies to EIDM, IDM)"),
    (("sigma = 0.5", "sigma = 0.5, stepping = 0.05"), "vtypes[0].params.stepping", "'Krauss' has no stepping"),
    (("sigma = 0.5", "sigma = 0.5, tauLast = 2.0"), "vtypes[0].params.tauLast", "'Krauss' has no tauLast"),
    ((LORRY, LORRY + 'car_follow_model = "IDM"\nparams = { adaptFactor = 3.0 }\n'), "vtypes[1].params.adaptFactor",
     "'IDM' has no adaptFactor"),
    ((LORRY, LORRY + 'car_follow_model = "IDMM"\nparams = { delta = 2.0 }\n'), "vtypes[1].params.delta",
     "'IDMM' has no delta"),
    # the model is car_follow_model: a carFollowModel param replaced it in the routes file unchecked (Rail ran)
    (("sigma = 0.5", 'sigma = 0.5, carFollowModel = "Rail"'), "vtypes[0].params.carFollowModel",
     "unknown key (the model is the vtype's car_follow_model key)"),
    # names SUMO 1.28 does not read as vType attributes (any value, even "abc", is ignored)
    (("sigma = 0.5", "sigma = 0.5, jmStopLineGap = 1.0"), "vtypes[0].params.jmStopLineGap", "unknown key"),
    (("sigma = 0.5", "sigma = 0.5, lcCooperativeHelpSpeed = 1.0"), "vtypes[0].params.lcCooperativeHelpSpeed",
     "unknown key"),
    (("sigma = 0.5", 'sigma = 0.5, speedTable = "0 10"'), "vtypes[0].params.speedTable", "unknown key"),
    # vType values SUMO refuses when it starts (after the run folder is made)
    (("sigma = 0.5", "sigma = 1.5"), "vtypes[0].params.sigma", "bad value 1.5 (must be within [0, 1])"),
    (("sigma = 0.5", "sigma = 0.5, maxSpeed = 0.0"), "vtypes[0].params.maxSpeed", "bad value 0.0 (must be > 0)"),
    (("sigma = 0.5", "sigma = 0.5, minGap = -1.0"), "vtypes[0].params.minGap", "bad value -1.0 (must be >= 0)"),
    (("sigma = 0.5", "sigma = 0.5, lcOvertakeDeltaSpeedFactor = 2.0"), "vtypes[0].params.lcOvertakeDeltaSpeedFactor",
     "bad value 2.0 (must be within [-1, 1])"),
    (("sigma = 0.5", 'sigma = 0.5, minGap = "2.5"'), "vtypes[0].params.minGap",
     "bad value '2.5' (must be a number >= 0)"),
    (("sigma = 0.5", "sigma = 0.5, color = 5"), "vtypes[0].params.color", "expected a non-empty string, got 5"),
    # scenario keys of the wrong type or out of range
    (("seed = 1", "seed = 1\ndescription = 5"), "description", "expected a string, got 5"),
    (("seed = 1", "seed = 1\n[predictor]\ncheckpoint = 5"), "predictor.checkpoint",
     "expected a non-empty string, got 5"),
    (('depart_lane = "random"', 'depart_lane = "random"\ndepart_speed = inf'), "flows[0].depart_speed",
     "bad value inf (must be finite)"),
    (('depart_lane = "random"', "depart_lane = [1]"), "flows[0].depart_lane", "expected an integer, got [1]"),
    (("range_m = 50.0", 'range_m = 50.0\nmeasures = [["TTC"]]\nthresholds = [1.5]'), "ssm.measures",
     "expected distinct names of SUMO's SSM measures, got [['TTC']]"),
    (("range_m = 50.0", 'range_m = 50.0\nmeasures = ["TTC"]\nthresholds = [inf]'), "ssm.thresholds",
     "expected 1 finite numbers > 0, got [inf]"),
    (("range_m = 50.0", "range_m = 50.0\n[sumo]\ntime_to_teleport_s = inf"), "sumo.time_to_teleport_s",
     "bad value inf (must be finite)"),
    (("seed = 1", "seed = 2147483648"), "seed", "bad value 2147483648 (must be within [0, 2147483647])"),  # SUMO's int
    # the name is the run folder's under results/: it must not lead out of it; ids go into the routes XML as they are
    (('name = "tiny"', 'name = "../../tmp/escape"'), "name", "must be a folder name"),
    (('name = "tiny"', 'name = ".hidden"'), "name", "must be a folder name"),
    (('id = "main"', 'id = "ma\\"in"'), "flows[0].id", "must be a SUMO id"),
    (('id = "car"', 'id = "car one"'), "vtypes[0].id", "must be a SUMO id"),
    (('route = ["w2_a", "w2_b", "w2_c"]', 'route = ["w2_a", "w2_b w2_c"]'), "flows[0].route", "edge ids"),
    # SUMO options that write where they say (a scenario from elsewhere wrote /tmp/…/outside_fcd.xml), or load a
    # configuration whose outputs may and whose step length / begin lost silently to the run's options
    *((("range_m = 50.0", f"range_m = 50.0\n[sumo]\nextra_args = {args}"), "sumo.extra_args",
       f"{option} writes files where it says")
      for args, option in (('["--fcd-output", "/tmp/x.xml"]', "--fcd-output"),
                           ('["--ignore-route-errors", "--tripinfo-output=t.xml"]', "--tripinfo-output=t.xml"),
                           ('["-c", "x.sumocfg"]', "-c"), ('["--output-prefix", "../"]', "--output-prefix"),
                           ('["--device.toc.file", "t"]', "--device.toc.file"), ('["-C", "s.sumocfg"]', "-C"),
                           ('["--error-log", "e.txt"]', "--error-log"), ('["--netstate-dump", "d.xml"]', "--netstate-dump"))),
])
def test_bad_value_names_file_key_and_value(tmp_path: Path, edit: tuple[str, str], key: str, problem: str) -> None:
    """Refused on load (before SUMO starts or a run folder is made), with the file, the key and what is wrong."""
    assert edit[0] in GOOD
    with pytest.raises(ScenarioError) as err:
        _load(tmp_path, GOOD.replace(edit[0], edit[1], 1))
    assert f"bad.toml: key {key!r}: " in str(err.value) and problem in str(err.value), str(err.value)


# measured on SUMO 1.28: these models read the parameter (a value "abc" stops SUMO, another value changes the
# trajectories); every other road model ignores it silently (sigma: test_sigma_of_a_car_following_model_without_one…)
READ_BY = {"delta": {"IDM", "EIDM"}, "stepping": {"IDM", "IDMM", "EIDM"}, "adaptFactor": {"IDMM"},
           "adaptTime": {"IDMM"}, "tauLast": {"PWagner2009"}}


@pytest.mark.parametrize("param", sorted(READ_BY))
def test_a_car_following_parameter_is_accepted_exactly_for_the_models_that_read_it(tmp_path: Path, param: str) -> None:
    for model in sorted(CAR_FOLLOW_MODELS):
        text = GOOD.replace(LORRY, f'{LORRY}car_follow_model = "{model}"\nparams = {{ {param} = 0.5 }}\n', 1)
        if model in READ_BY[param]:
            assert _load(tmp_path, text)[0].vtypes[1].params == {param: 0.5}
        else:
            with pytest.raises(ScenarioError, match=rf"'vtypes\[1\]\.params\.{param}'.*'{model}' has no {param}"):
                _load(tmp_path, text)


def test_valid_values_of_every_kind_still_load(tmp_path: Path) -> None:
    """Text where SUMO takes text (a speedFactor distribution, a colour), 0 and 1 at the ends of [0, 1], a number or a
    word for departSpeed, an empty description."""
    text = GOOD.replace("sigma = 0.5", 'sigma = 1.0, speedFactor = "normc(1,0.1,0.7,1.3)", color = "red", minGap = 0')
    text = text.replace("seed = 1", 'seed = 1\ndescription = ""', 1).replace(
        'depart_lane = "random"', 'depart_lane = "random"\ndepart_speed = 12.5')
    cfg, _ = _load(tmp_path, text + "\n[targets]\nmin_speed_share = 1\nmax_incident_share = 0\n")
    assert cfg.vtypes[0].params["color"] == "red" and cfg.flows[0].depart_speed == 12.5 and cfg.description == ""
    assert (cfg.targets.min_speed_share, cfg.targets.max_incident_share) == (1, 0)


@pytest.mark.parametrize("key, value, problem", [
    ("car_assertive.nosuch", 1.0, "unknown key"),      # SUMO would ignore it: runs equal under another name
    ("car_assertive.tau", -1.0, "must be > 0"),
    ("car_assertive.tau", "abc", "must be a number > 0"),
    ("car_assertive.tau", float("nan"), "bad value nan"),
    ("car_assertive.sigma", float("inf"), "bad value inf"),
    ("car_assertive.delta", 2.0, "'Krauss' has no delta"),             # SUMO would ignore it
    ("car_assertive.sigma", 1.5, r"must be within \[0, 1\]"),           # SUMO would refuse to start
])
def test_set_is_checked_as_the_scenario_file_is(key: str, value, problem: str) -> None:
    vtype, param = key.split(".")
    with pytest.raises(ScenarioError, match=rf"--set {key}=.*vtype '{vtype}', parameter '{param}': .*{problem}"):
        load_scenario("sqm_w2").with_vtype_params({key: value})
    cfg = load_scenario("sqm_w2").with_vtype_params({"car_assertive.tau": 0.4, "car_assertive.speedFactor": "1.2"})
    assert next(v for v in cfg.vtypes if v.id == "car_assertive").params["tau"] == 0.4


def test_sigma_of_a_car_following_model_without_one_is_refused(tmp_path: Path) -> None:
    """SUMO loads sigma for IDM and ignores it (an IDM run with sigma 0.9 is the run with sigma 0): refused in the
    file and by --set, as a typo is; Krauss keeps it."""
    text = GOOD.replace('id = "car"\n', 'id = "car"\ncar_follow_model = "IDM"\n', 1)
    assert text != GOOD
    with pytest.raises(ScenarioError, match=r"'vtypes\[0\]\.params\.sigma'.*'IDM' has no sigma"):
        _load(tmp_path, text)
    cfg, _ = _load(tmp_path, text.replace("sigma = 0.5", "delta = 4.0"))
    with pytest.raises(ScenarioError, match=r"--set car\.sigma=0\.3.*'IDM' has no sigma"):
        cfg.with_vtype_params({"car.sigma": 0.3})
    assert _load(tmp_path, GOOD)[0].vtypes[0].params["sigma"] == 0.5


def test_vtypes_or_flows_beside_a_routes_file_are_refused(tmp_path: Path) -> None:
    """They were loaded and never run (the routes file is the demand), without a word."""
    (tmp_path / "my.rou.xml").write_text("<routes/>")
    with pytest.raises(ScenarioError, match=r"bad\.toml: key 'vtypes': given with routes_file, whose vTypes and "
                                            r"demand are what runs: the \[\[vtypes\]\] and \[\[flows\]\] would be ignored"):
        _load(tmp_path, 'routes_file = "my.rou.xml"\n' + GOOD)
    with pytest.raises(ScenarioError, match=r"key 'vtypes': given with routes_file"):     # vtypes alone, no flows
        _load(tmp_path, 'routes_file = "my.rou.xml"\n' + GOOD[:GOOD.index("[[flows]]")])


def test_set_and_demand_scale_are_refused_with_a_routes_file(tmp_path: Path) -> None:
    for name in ("my.net.xml", "my.rou.xml"):
        (tmp_path / name).write_text("<x/>")
    cfg = user_scenario(str(tmp_path / "my.net.xml"), str(tmp_path / "my.rou.xml"))
    with pytest.raises(ScenarioError, match=r"--set applies to the \[\[vtypes\]\] of a scenario TOML; it is not "
                                            r"supported with a routes file"):
        cfg.with_vtype_params({"car.tau": 1.0})
    with pytest.raises(ScenarioError, match=r"--demand-scale 0.5: not supported with a routes file"):
        cfg.with_demand_scale(0.5)
    assert cfg.with_demand_scale(1.0) == cfg          # a sweep passes 1: nothing to scale


def test_malformed_toml_names_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"bad\.toml: malformed TOML"):
        _load(tmp_path, GOOD + "\n[[flows]\n")


@pytest.mark.parametrize("cli", ["sim_bridge.run", "sim_bridge.sweep"])
def test_a_toml_file_that_is_no_utf8_text_is_an_error_line_naming_it(tmp_path: Path, capsys, cli: str) -> None:
    """A scenario or sweep spec saved as Latin-1 (or a binary file) ended in a UnicodeDecodeError traceback."""
    import importlib
    path = tmp_path / "latin.toml"
    path.write_bytes("# café\n".encode("latin-1") + GOOD.encode())
    main = importlib.import_module(cli).main
    argv = ["--scenario", str(path)] if cli == "sim_bridge.run" else [str(path)]
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"{path}: not UTF-8 text (byte 0xe9 at offset 5" in err and "Traceback" not in err


def test_good_text_loads(tmp_path: Path) -> None:
    cfg, _ = _load(tmp_path, GOOD)
    assert cfg.name == "tiny" and cfg.vtypes[0].params["tau"] == 0.9 and cfg.warmup_s == 60.0


def test_routes_cover_whole_run_and_demand_ramp() -> None:
    cfg = load_scenario("sqm_w1").with_overrides(duration_s=1800.0)
    xml = routes_xml(cfg)
    assert f'end="{cfg.end_s:g}"' in xml   # demand lasts as long as the run (no stall on long runs)
    levels = sum(len(f.profile) for f in cfg.flows)
    assert xml.count("<flow ") == levels and any(len(f.profile) > 1 for f in cfg.flows)


def test_a_network_file_named_in_a_scenario_is_found_beside_it(tmp_path: Path, monkeypatch) -> None:
    """A scenario's own net / routes file lies beside it: relative paths are taken from its folder (wherever the
    command runs), and one found nowhere is refused naming the scenario file and the key."""
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "my.net.xml").write_text("<net/>")
    text = GOOD.replace('net = "sqm_w2"', 'net = "my.net.xml"')
    (folder / "mine.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    assert load_scenario(str(folder / "mine.toml")).net == str(folder / "my.net.xml")
    (folder / "lost.toml").write_text(text.replace("my.net.xml", "nowhere.net.xml"))
    with pytest.raises(ScenarioError, match=r"lost\.toml: key 'net': file 'nowhere\.net\.xml' not found"):
        load_scenario(str(folder / "lost.toml"))


def test_sumo_options_that_write_no_file_still_load(tmp_path: Path) -> None:
    args = ["--ignore-route-errors", "true", "--fcd-output.geo", "--duration-log.statistics", "--log.timestamps"]
    assert _load(tmp_path, GOOD.replace("range_m = 50.0", f"range_m = 50.0\n[sumo]\nextra_args = {args!r}"
                                        .replace("'", '"'), 1))[0].sumo.extra_args == tuple(args)


def test_a_checkpoint_named_in_a_scenario_is_found_beside_it(tmp_path: Path, monkeypatch) -> None:
    """``[predictor] checkpoint`` as ``net``: was taken from the working directory, and a run from elsewhere (and a
    sweep of the scenario) stopped with "--checkpoint my.pt: file not found", naming a flag nobody gave."""
    from sim_bridge.run import predictor_spec
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "my.pt").write_bytes(b"")
    (folder / "mine.toml").write_text(GOOD + '\n[predictor]\ncheckpoint = "my.pt"\n')
    monkeypatch.chdir(tmp_path)
    cfg = load_scenario("study/mine.toml")
    assert cfg.checkpoint == str(Path("study") / "my.pt") and predictor_spec("cv", cfg.checkpoint)[1].is_file()
    (folder / "lost.toml").write_text(GOOD + '\n[predictor]\ncheckpoint = "lost.pt"\n')
    with pytest.raises(ScenarioError, match=r"lost\.toml: key 'predictor\.checkpoint': file 'lost\.pt' not found"):
        load_scenario("study/lost.toml")


@pytest.mark.parametrize("model", ["Rail", "CC"])
def test_car_following_models_that_cannot_run_here_are_refused(tmp_path: Path, model: str) -> None:
    """Rail (trains: a passenger vType on it stopped SUMO mid-run with "Process Error") and CC (SUMO needs a
    lanesCount attribute a vType here cannot carry) are refused at load, naming the key."""
    text = GOOD.replace('id = "car"\n', f'id = "car"\ncar_follow_model = "{model}"\n', 1).replace(", sigma = 0.5", "")
    with pytest.raises(ScenarioError, match=rf"'vtypes\[0\]\.car_follow_model'.*bad value '{model}'"):
        _load(tmp_path, text)
