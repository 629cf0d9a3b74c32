"""A predictor of one's own (``LABEL=module.path:attribute``) in the closed loop, the worker process, the offline
table and the gym env, beside the built-in ones; and the refusals of a wrong one before anything runs."""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lagat.predictors import PredictorError, is_import_spec
from lagat.synthetic import synthetic_scene
from sim_bridge import run_folder as rf
from sim_bridge.online import OnlinePredictor, load_predictors, resolve_predictors

REPO = Path(__file__).resolve().parent.parent
MODULE = "own_predictors_h24"          # written into the test's working directory, which is not on sys.path
OWN = '''
import numpy as np

from lagat.baselines import ConstantVelocity


class CVCopy:
    """Exactly constant velocity's output, so it must score exactly CV's figures."""
    probabilistic = False

    def predict(self, batch):
        return ConstantVelocity().predict(batch)


class NoPredict:
    pass


class WrongShape:
    def predict(self, batch):
        return {t: v[..., :2] for t, v in ConstantVelocity().predict(batch).items()}


class MissingHorizon:
    def predict(self, batch):
        out = ConstantVelocity().predict(batch)
        del out[50]
        return out


class NaN:
    def predict(self, batch):
        out = ConstantVelocity().predict(batch)
        out[30][0, 3, 1] = float("nan")
        return out


class Raises:
    def predict(self, batch):
        raise RuntimeError("no weights\\n  loaded")          # several lines, as torch's errors often are


class RadiusF32(CVCopy):
    r_max = np.float32(30.0)           # a radius from numpy arithmetic


class RadiusFlag(CVCopy):
    r_max = True


class RadiusText(CVCopy):
    r_max = "30"


def local():
    class Local(CVCopy):
        pass
    return Local()


NOT_CALLABLE = 3
'''


@pytest.fixture
def own_cwd(tmp_path: Path, monkeypatch) -> Path:
    """A working directory holding the user's module; sys.path (which importing it extends) and the module
    cache are restored afterwards. The repository is put on sys.path for ``examples.damped_cv``."""
    work = tmp_path / "work"
    work.mkdir()
    (work / f"{MODULE}.py").write_text(OWN)
    monkeypatch.chdir(work)
    monkeypatch.syspath_prepend(str(REPO))
    yield work
    sys.modules.pop(MODULE, None)


def test_own_predictor_is_scored_beside_cv_in_a_short_sqm_w2_closed_loop(own_cwd: Path) -> None:
    """Its rows sit beside the built-in ones in every table; one that returns CV's output gets CV's figures."""
    from sim_bridge.run import main
    out = own_cwd / "run"
    rc = main(["--scenario", "sqm_w2", "--duration", "15", "--warmup", "10", "--seed", "2", "--out", str(out),
               "--predictors", f"damped=examples.damped_cv:DampedCV,copy={MODULE}:CVCopy,cv", "--no-progress",
               "--no-plots", "--conflict-every", "5"])
    assert rc == 0
    m = json.loads((out / rf.METRICS_JSON).read_text())
    assert list(m["prediction"]) == ["damped", "copy", "cv"] and m["closed_loop"]["ticks_failed"] == 0
    for h in ("1s", "3s", "5s"):
        assert m["prediction"]["copy"][h] == m["prediction"]["cv"][h] and m["prediction"]["cv"][h]["n"] > 0
        assert m["conflict_prediction"]["copy"][h] == m["conflict_prediction"]["cv"][h]
        paired = m["prediction_paired"][h]["ade"]                 # the first predictor against each other one
        assert paired["reference"] == "damped" and set(paired["versus"]) == {"copy", "cv"}
        assert paired["versus"]["copy"] == paired["versus"]["cv"]
        assert set(m["conflict_prediction"]["paired_f1"]["horizons"][h]["versus"]) == {"copy", "cv"}
    assert m["prediction"]["damped"]["5s"]["ade"] != m["prediction"]["cv"]["5s"]["ade"]
    assert "nll" not in m["prediction"]["damped"]["5s"]                  # probabilistic = False: no NLL
    md = (out / rf.SUMMARY_MD).read_text()
    assert "| damped |" in md and "| copy |" in md and "damped − other" in md
    prov = json.loads((out / rf.PROVENANCE_JSON).read_text())["inputs"]
    assert prov["checkpoint.copy"]["sha256"] == hashlib.sha256((own_cwd / f"{MODULE}.py").read_bytes()).hexdigest()
    assert prov["checkpoint.damped"]["path"] == str(REPO / "examples" / "damped_cv.py")
    assert prov["checkpoint.cv"] is None


def test_the_worker_process_builds_a_predictor_from_the_working_directory(own_cwd: Path) -> None:
    """The spawned worker unpickles the user's predictor by importing its module: it inherits sys.path, to
    which the working directory was appended on import, and answers a tick as the main process does."""
    from sim_bridge.predict_worker import PendingPrediction, PredictionWorker
    online = OnlinePredictor(load_predictors(resolve_predictors([f"copy={MODULE}:CVCopy"], REPO / "none.pt")))
    worker = PredictionWorker(online, "process")
    try:
        scene = synthetic_scene(n=7, seed=3)
        tick = PendingPrediction(job=(), windows=[], batches={50.0: scene}, frame=0, scene_s=0.0)
        worker.poll(block=True)                    # ready: the predictor was unpickled there
        worker.submit([tick])
        worker.poll(block=True)
        raw, failed, _ = tick.answer
    finally:
        worker.shutdown()
    inline, _ = online.forward({50.0: scene})
    assert failed == {} and all(torch.equal(raw["copy"][t], inline["copy"][t]) for t in (10, 30, 50))


@pytest.mark.parametrize("attribute, message", [
    ("nowhere_h24:P", r"cannot import nowhere_h24: ModuleNotFoundError"),
    (f"{MODULE}:Nope", rf"{MODULE} has no attribute Nope"),
    (f"{MODULE}:NOT_CALLABLE", r"NOT_CALLABLE is not callable"),
    (f"{MODULE}:NoPredict", r"gave a NoPredict, which has no predict\(batch\) method"),
    (f"{MODULE}:WrongShape", r"output 10 is \[5, 10, 2\] on a 5-vehicle scene, expected \[5, 10, 5\]"),
    (f"{MODULE}:MissingHorizon", r"must return \{10: …, 30: …, 50: …\}.*got \['10', '30'\]"),
    (f"{MODULE}:NaN", r"output 30 holds NaN or inf"),
    (f"{MODULE}:Raises", r"predict\(\) failed on a synthetic 5-vehicle scene: RuntimeError: no weights loaded"),
    (f"{MODULE}:RadiusFlag", r"r_max True is a bool, not a number; give a graph radius in metres > 0"),   # was 1 m
    (f"{MODULE}:RadiusText", r"r_max '30' is a str, not a number"),
])
def test_a_wrong_predictor_is_refused_in_one_line_naming_it(own_cwd: Path, attribute: str, message: str) -> None:
    with pytest.raises(PredictorError, match=rf"^predictor 'mine' \({attribute}\): .*{message}") as exc:
        load_predictors(resolve_predictors([f"mine={attribute}"], REPO / "none.pt"))
    assert "\n" not in str(exc.value)


def test_a_radius_of_any_real_number_type_is_taken(own_cwd: Path) -> None:
    """An ``r_max`` from numpy arithmetic (np.float32, no Python float) was refused as no graph radius."""
    (own,) = load_predictors(resolve_predictors([f"mine={MODULE}:RadiusF32"], REPO / "none.pt"))
    online = OnlinePredictor([own])
    assert online.r_max_of(own) == 30.0 and type(online.r_max_of(own)) is float
    raw, failed = online.forward({30.0: synthetic_scene(n=4, seed=1)})
    assert failed == {} and raw["mine"][50].shape == (4, 50, 5)


def test_the_run_refuses_a_wrong_predictor_before_sumo_starts(own_cwd: Path, capsys) -> None:
    from sim_bridge.run import main
    out = own_cwd / "run"
    for predictors, pipeline, message in (
            (f"mine={MODULE}:NaN,cv", "auto", f"error: predictor 'mine' ({MODULE}:NaN): output 30 holds NaN"),
            (f"mine={MODULE}:local,cv", "process", "error: predictor 'mine' cannot be sent to the worker process "
                                                   "(AttributeError: Can't pickle local object"),
            (f"cv={MODULE}:CVCopy", "auto", "a predictor of one's own takes a label of its own"),
            (f"{MODULE}:CVCopy", "auto", "or give LABEL=CHECKPOINT or LABEL=module.path:attribute")):
        with pytest.raises(SystemExit) as exc:
            main(["--scenario", "sqm_w2", "--duration", "5", "--out", str(out), "--predictors", predictors,
                  "--pipeline", pipeline, "--no-progress"])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and message in err and err.count("\n") == 1, err
        assert not out.exists()                                       # nothing ran


def test_a_spec_is_never_an_existing_file_nor_a_path(own_cwd: Path) -> None:
    assert is_import_spec("pkg.mod:Cls.make") and is_import_spec(f"{MODULE}:CVCopy")
    assert not is_import_spec("runs/lr:0.1/best.pt") and not is_import_spec("best.pt")
    (own_cwd / "a:b").write_bytes(b"")                                 # a file named like a spec stays a file
    assert not is_import_spec("a:b")


def test_evaluate_scores_own_predictors_beside_a_checkpoint(own_cwd: Path) -> None:
    """Offline: in the --checkpoint list's order (the first is paired with every other one); one that returns
    CV's output gets CV's figures; a list without a checkpoint (which defines R_max and the split) is refused."""
    from fixtures_data import NGSIM_SAMPLE
    from lagat.evaluate import main
    out = own_cwd / "eval"
    common = ["--data", str(NGSIM_SAMPLE), "--split", "all", "--no-ssm", "--threads", "1", "--cache-dir",
              str(own_cwd / "cache"), "--out", str(out)]
    assert main(["--checkpoint", f"copy={MODULE}:CVCopy", str(REPO / "results/reference/lagat_finetuned.pt"),
                 "examples.damped_cv:DampedCV", *common]) == 0
    res = json.loads((out / "results.json").read_text())["settings"]
    (setting,) = res.values()
    pr = setting["predictors"]
    assert list(pr) == ["copy", "lagat", "damped_cv", "cv", "ca"]       # unlabelled: the name it gives itself
    assert pr["copy"]["metrics"] == pr["cv"]["metrics"] and setting["paired"]["5s"]["ade"]["reference"] == "copy"
    assert main(["--checkpoint", f"copy={MODULE}:CVCopy", *common]) == 2


def test_the_env_takes_an_own_predictor_and_forecasts_as_with_cv(own_cwd: Path) -> None:
    from sim_bridge.envs.merge_zone import EGO_FEATURES, NEIGHBOUR_FEATURES, EnvConfigError, MergeZoneEnv
    with pytest.raises(EnvConfigError, match=rf"config key 'predictor': predictor 'mine' \({MODULE}:NaN\)"):
        MergeZoneEnv(predictor=f"mine={MODULE}:NaN")
    obs = {}
    for pred in (f"copy={MODULE}:CVCopy", "cv"):
        env = MergeZoneEnv(predictor=pred, warmup_s=10.0, duration_s=3.0)
        try:
            seq = [env.reset(seed=4)[0]] + [env.step(np.zeros(1, np.float32))[0] for _ in range(15)]
        finally:
            env.close()
        obs[pred.split("=")[0]] = np.stack(seq)
    nb = obs["cv"][:, len(EGO_FEATURES):].reshape(len(obs["cv"]), -1, len(NEIGHBOUR_FEATURES))
    assert nb[..., NEIGHBOUR_FEATURES.index("forecast_valid")].any()       # forecasts were compared
    np.testing.assert_array_equal(obs["copy"], obs["cv"])
