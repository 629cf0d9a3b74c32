"""lagat.compare: one table over several evaluation outputs (training seeds), with clear errors."""
import json
import shutil

import pytest
import torch

from lagat.baselines import ConstantAcceleration, ConstantVelocity
from lagat.compare import main
from lagat.evaluate import evaluate_predictors, write_outputs
from lagat.synthetic import synthetic_scenes


def _run(tmp_path, name: str, seed: int, accel: float):
    scenes = synthetic_scenes(3, seed=seed, accel_std=accel, n=8)
    for s in scenes:
        s.vehicle_id = torch.arange(1, 9)
    res = evaluate_predictors([ConstantAcceleration(), ConstantVelocity()], scenes, progress=False)
    write_outputs({"synthetic": res}, tmp_path / name, extra={"summary": {"seed": seed}})
    return res


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """The evaluation outputs ``a`` (seed 1) and ``b`` (seed 2) and their results, made once (each writes its
    figures too); a test copies the folders it reads under the names it needs (``_copy``)."""
    folder = tmp_path_factory.mktemp("runs")
    return {"dir": folder, "a": _run(folder, "a", 1, 0.3), "b": _run(folder, "b", 2, 0.6)}


def _copy(runs: dict, tmp_path, **names: str) -> None:
    """The shared outputs as ``tmp_path / name``: ``_copy(runs, tmp_path, a="a")`` (a test may damage its copy)."""
    for name, source in names.items():
        shutil.copytree(runs["dir"] / source, tmp_path / name)


def test_table_over_runs_has_every_value_mean_and_paired_differences(runs, tmp_path, capsys):
    _copy(runs, tmp_path, a="a", b="b")
    a, b = runs["a"], runs["b"]
    out = tmp_path / "cmp.md"
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    md = out.read_text()
    ade = [r["predictors"]["cv"]["metrics"]["5s"]["ade"] for r in (a, b)]
    row = next(line for line in md.splitlines() if line.startswith("| 5s | Constant velocity |"))
    assert f"{ade[0]:.3f}" in row and f"{ade[1]:.3f}" in row and f"{sum(ade) / 2:.3f}" in row
    assert "`a (seed 1)`" in md and "`b (seed 2)`" in md and "equal in every run" in md
    d = b["paired"]["5s"]["ade"]["versus"]["cv"]["diff"]
    assert any(line.startswith("| 5s | Constant velocity |") and f"{d:+.3f}" in line for line in md.splitlines()
               if "[" in line)
    assert capsys.readouterr().out.startswith("# Comparison over runs")
    assert main([f"seed1={tmp_path / 'a'}", f"seed2={tmp_path / 'b'}"]) == 0          # LABEL=DIR names the column
    assert "Runs: `seed1`, `seed2`" in capsys.readouterr().out
    assert main([f"s={tmp_path / 'a'}", f"s={tmp_path / 'b'}"]) == 2
    assert "'s' is given twice" in capsys.readouterr().err


def test_missing_partial_or_mismatched_runs_are_refused(runs, tmp_path, capsys):
    _copy(runs, tmp_path, a="a")
    assert main([str(tmp_path / "a"), str(tmp_path / "nope")]) == 2
    assert "nope/results.json" in capsys.readouterr().err
    data = json.loads((tmp_path / "a" / "results.json").read_text())
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "results.json").write_text(json.dumps({**data, "partial": True}))
    assert main([str(tmp_path / "a"), str(tmp_path / "p")]) == 2
    assert "partial" in capsys.readouterr().err
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "results.json").write_text(json.dumps({**data, "settings": {"other": data["settings"]["synthetic"]}}))
    assert main([str(tmp_path / "a"), str(tmp_path / "o")]) == 2
    assert "missing" in capsys.readouterr().err
    one = data["settings"]["synthetic"]
    (tmp_path / "q").mkdir()
    (tmp_path / "q" / "results.json").write_text(json.dumps(
        {**data, "settings": {"synthetic": {**one, "predictors": {"cv": one["predictors"]["cv"]}}}}))
    assert main([str(tmp_path / "a"), str(tmp_path / "q")]) == 2
    assert "other predictors" in capsys.readouterr().err


def test_a_folder_whose_name_holds_an_equals_sign_is_read_bare_or_labelled(runs, tmp_path, capsys):
    _copy(runs, tmp_path, **{"lr=0.1": "a", "lr=0.2": "b"})
    assert main([str(tmp_path / "lr=0.1"), str(tmp_path / "lr=0.2")]) == 0
    assert "`lr=0.1 (seed 1)`" in capsys.readouterr().out
    assert main([f"A={tmp_path / 'lr=0.1'}", f"B={tmp_path / 'lr=0.2'}"]) == 0
    assert "Runs: `A`, `B`" in capsys.readouterr().out


def test_a_damaged_results_json_is_refused_naming_it(runs, tmp_path, capsys):
    """A truncated or binary results.json read "error: Expecting value: line …" without the file."""
    _copy(runs, tmp_path, a="a", b="b")
    path = tmp_path / "b" / "results.json"
    text = path.read_bytes()
    for damaged in (text[: len(text) // 2], b"", b"\xb5\x00PK"):
        path.write_bytes(damaged)
        assert main([str(tmp_path / "a"), str(tmp_path / "b")]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {path}: not valid JSON (") and err.count("\n") == 1, err


def test_an_out_that_cannot_be_written_is_one_error_line(runs, tmp_path, capsys):
    """--out under a file (as a full disk or a read-only folder: the write fails) is one line naming it, exit 1,
    as in every other CLI; it was a WriteError traceback. (A full disk: test_full_disk.)"""
    _copy(runs, tmp_path, a="a")
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "cmp.md"
    assert main([str(tmp_path / "a"), "--out", str(out)]) == 1
    assert capsys.readouterr().err == f"error: {out}: cannot write (File exists)\n"


def test_a_folder_given_twice_is_refused_however_it_is_spelt(runs, tmp_path, capsys, monkeypatch):
    """The same folder given twice was two columns of the table, its run counted twice in the mean and range (and a
    third spelling of it, ``./a``, replaced the second column without a word); a symlink to it is the same run."""
    _copy(runs, tmp_path, a="a", b="b")
    (tmp_path / "link").symlink_to(tmp_path / "a", target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    for second in ("a", "a/", "./a", "other=a", "link"):
        assert main(["a", "b", second]) == 2
        assert capsys.readouterr().err == (f"error: {second}: given twice (also as a); its run would count twice in "
                                           f"the mean and range\n"), second
    assert main(["a", "b"]) == 0


def test_a_horizon_without_samples_is_a_dash_and_keeps_the_other_horizons_pairs(tmp_path, capsys):
    """Futures of 3.5 s leave the 5 s horizon no sample (ADE NaN, no pairs): its cells read ``nan`` (results.md
    shows ``—``) and the paired table was dropped for 1 s and 3 s too, which have their pairs."""
    for name, seed in (("a", 1), ("b", 2)):
        scenes = synthetic_scenes(3, seed=seed, accel_std=0.5, n=6, fut_valid=35)
        res = evaluate_predictors([ConstantAcceleration(), ConstantVelocity()], scenes, progress=False, ssm=False)
        write_outputs({"short": res}, tmp_path / name)
    assert res["predictors"]["cv"]["metrics"]["5s"]["n"] == 0
    assert main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    md = capsys.readouterr().out
    assert "nan" not in md.lower()
    assert "| 5s | Constant velocity | — | — | — | — |" in md
    paired = [line for line in md.splitlines() if "[" in line and line.startswith("| ")]
    assert {line.split(" | ")[0] for line in paired} == {"| 1s", "| 3s"}
