"""Checkpoint round-trip with weights_only=True, and clear errors on mismatch."""
import re

import pytest
import torch
from torch_geometric.data import Batch

from lagat.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from lagat.model import LAGAT, ModelConfig
from lagat.normalisation import fit_normaliser
from lagat.predictors import load_predictor
from lagat.synthetic import synthetic_scenes


@pytest.mark.parametrize("kind", ["lagat", "nolane", "lstm"])
def test_round_trip_same_predictions(tmp_path, kind):
    scenes = synthetic_scenes(3, accel_std=0.3)
    torch.manual_seed(1)
    m = LAGAT(ModelConfig(kind=kind), fit_normaliser(scenes)).eval()
    path = save_checkpoint(tmp_path / "m.pt", m, r_max=42.5, provenance={"files": [tmp_path / "a.txt"],
                                                                          "sha256": {"a": "00"}})
    raw = torch.load(path, weights_only=True)
    assert raw["r_max"] == 42.5 and raw["provenance"]["files"] == [str(tmp_path / "a.txt")]
    m2, ckpt = load_checkpoint(path)
    b = Batch.from_data_list(scenes)
    assert all(torch.equal(m(b)[t], m2(b)[t]) for t in (10, 30, 50))
    assert torch.equal(m2.normaliser.target_scale, m.normaliser.target_scale)
    p = load_predictor(path)
    assert p.name == kind and p.r_max == 42.5


def test_reference_size_about_1_3_mb(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", LAGAT(), r_max=50.0)
    assert 1.2e6 < path.stat().st_size < 1.5e6


def test_layout_and_version_mismatch_are_clear_errors(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", LAGAT(), r_max=50.0)
    ck = torch.load(path, weights_only=True)
    ck["feature_layout"] = dict(ck["feature_layout"], node=["y", "x", "v", "a", "lane/lane_count", "delta"])
    torch.save(ck, tmp_path / "bad_layout.pt")
    with pytest.raises(CheckpointError, match="feature layout"):
        read_checkpoint(tmp_path / "bad_layout.pt")
    ck = torch.load(path, weights_only=True)
    ck["version"] = 99
    torch.save(ck, tmp_path / "bad_version.pt")
    with pytest.raises(CheckpointError, match="version"):
        read_checkpoint(tmp_path / "bad_version.pt")
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: not a checkpoint this code can read: a text file.*weights_only") as err:
        read_checkpoint(tmp_path / "junk.pt")
    assert "likely succeed" not in str(err.value)          # torch's advice to load it unsafely is not passed on


DAMAGE = {  # how a checkpoint gets damaged -> what the message says is likely wrong, and torch's detail after it
    "empty": (lambda ref: b"", r"empty file \(EOFError; torch.load"),
    "half": (lambda ref: ref[:len(ref) // 2], r"cut short or damaged \(a torch archive without its end, \d+ bytes\) "
             r"\(RuntimeError: PytorchStreamReader failed reading zip archive"),
    "text": (lambda ref: b"hello world\n", r"a text file, not a torch checkpoint \(KeyError: 101; torch.load"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_checkpoint_says_what_is_likely_wrong(tmp_path, capsys, damage):
    """Empty, cut in half, a text file renamed .pt: the one line says which in words (was: only torch's
    exception name, 'EOFError' / 'KeyError from torch.load'), torch's detail at the end; a CLI prints it."""
    from lagat.evaluate import main
    cut, words = DAMAGE[damage]
    ref = save_checkpoint(tmp_path / "m.pt", LAGAT(), r_max=50.0).read_bytes()
    bad = tmp_path / f"{damage}.pt"
    bad.write_bytes(cut(ref))
    with pytest.raises(CheckpointError, match=rf"{damage}\.pt: not a checkpoint this code can read: {words}"):
        load_checkpoint(bad)
    assert main(["--checkpoint", str(bad), "--data", str(tmp_path / "unused.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(words, err) and "Traceback" not in err, err


def test_wrong_kind_weights_are_refused(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", LAGAT(), r_max=50.0)
    ck = torch.load(path, weights_only=True)
    ck["model_config"]["kind"] = "lstm"
    torch.save(ck, tmp_path / "k.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(tmp_path / "k.pt")


def test_no_partial_file_left_on_failed_save(tmp_path):
    with pytest.raises(CheckpointError):
        save_checkpoint(tmp_path / "m.pt", LAGAT(), r_max=float("nan"))
    assert list(tmp_path.iterdir()) == []


def test_weights_of_other_sizes_and_missing_entries_are_refused_naming_the_file(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", LAGAT(), r_max=50.0)
    ck = torch.load(path, weights_only=True)
    ck["model_config"]["hidden"] = 128                      # the weights were trained with 64
    torch.save(ck, tmp_path / "hidden.pt")
    with pytest.raises(CheckpointError, match=r"hidden\.pt: checkpoint weights do not fit .*size mismatch"):
        load_checkpoint(tmp_path / "hidden.pt")
    for key in ("state_dict", "r_max"):
        ck = torch.load(path, weights_only=True)
        del ck[key]
        torch.save(ck, tmp_path / f"no_{key}.pt")
        with pytest.raises(CheckpointError, match=rf"no_{key}\.pt: checkpoint lacks \['{key}'\]"):
            read_checkpoint(tmp_path / f"no_{key}.pt")


@pytest.mark.parametrize("change", [{"horizons": (10, 30)}, {"in_dim": 7}, {"edge_dim": 4}])
def test_a_model_built_for_other_inputs_or_horizons_is_refused_at_load(tmp_path, change):
    """Its weights fit its config, but every forward pass on our features would fail (issue 5: refuse it
    before the simulation starts, not skip every tick)."""
    path = save_checkpoint(tmp_path / "m.pt", LAGAT(ModelConfig(**change)), r_max=50.0)
    with pytest.raises(CheckpointError, match=rf"m\.pt: model_config does not fit the feature layout.*"
                                              rf"{next(iter(change))}"):
        load_predictor(path)


def test_load_predictor_takes_every_shipped_model_by_its_name(tmp_path, monkeypatch):
    """``--predictors``, the env and ``sim_bridge.online`` name the shipped models lagat / nolane / lstm, but
    ``load_predictor`` knew only "lagat": "nolane" was looked up as a file ("nolane: checkpoint file not found")."""
    from lagat.predictors import REFERENCE_CHECKPOINT
    for kind in ("lagat", "nolane", "lstm"):
        p = load_predictor(kind.upper() if kind == "lstm" else kind)
        assert p.name == kind == p.model.config.kind and p.path == REFERENCE_CHECKPOINT.parent / f"{kind}_finetuned.pt"
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CheckpointError, match=r"^nolan: checkpoint file not found \(a predictor is a checkpoint file, "
                                              r"one of lagat, nolane, lstm, cv, ca, or module.path:attribute\)$"):
        load_predictor("nolan")


BAD_CONFIG = {  # a hand-edited or foreign model_config -> what the one line names (was: a traceback from torch's
    "hidden0": ({"hidden": 0}, r"hidden 0 is not a whole number >= 1"),           # layers, or a silently other model)
    "hidden_text": ({"hidden": "64"}, r"hidden '64' is not a whole number >= 1"),
    "hidden_float": ({"hidden": 64.0}, r"hidden 64.0 is not a whole number >= 1"),
    "heads3": ({"heads": 3}, r"dim 128 is not divisible by heads 3"),
    "heads0": ({"heads": 0}, r"heads 0 is not a whole number >= 1"),
    "cv_text": ({"cv_residual": "no"}, r"cv_residual 'no' is not true or false"),
}


@pytest.mark.parametrize("case", list(BAD_CONFIG))
def test_a_model_config_the_layers_cannot_build_is_one_line_naming_the_file(tmp_path, capsys, case):
    from lagat.evaluate import main
    change, words = BAD_CONFIG[case]
    ck = torch.load(save_checkpoint(tmp_path / "m.pt", LAGAT(), r_max=50.0), weights_only=True)
    ck["model_config"].update(change)
    torch.save(ck, tmp_path / f"{case}.pt")
    with pytest.raises(CheckpointError, match=rf"{case}\.pt: bad model_config in checkpoint: {words}$"):
        load_predictor(tmp_path / f"{case}.pt")
    assert main(["--checkpoint", str(tmp_path / f"{case}.pt"), "--data", str(tmp_path / "unused.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(words, err) and "Traceback" not in err, err


def test_a_radius_at_or_below_zero_and_nan_weights_are_refused(tmp_path):
    """Were loaded: r_max -5 or 0 builds graphs without neighbours (a GAT that sees no one, silently), NaN
    weights make every prediction NaN, found only after the whole run."""
    path = save_checkpoint(tmp_path / "m.pt", LAGAT(), r_max=50.0)
    for r in (-5.0, 0):
        ck = torch.load(path, weights_only=True)
        ck["r_max"] = r
        torch.save(ck, tmp_path / "r.pt")
        with pytest.raises(CheckpointError, match=rf"r\.pt: r_max must be a graph radius in metres > 0, got {r}$"):
            load_predictor(tmp_path / "r.pt")
    ck = torch.load(path, weights_only=True)
    ck["state_dict"]["encoder.proj.bias"][3] = float("nan")
    torch.save(ck, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match=r"nan\.pt: checkpoint weights hold NaN or inf: \['encoder\.proj\.bias'\]$"):
        load_predictor(tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="graph radius"):
        save_checkpoint(tmp_path / "zero.pt", LAGAT(), r_max=0.0)
