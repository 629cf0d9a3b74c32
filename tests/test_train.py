"""Training: the loss goes down, seeded runs repeat, resume equals an uninterrupted run, finetune freezes
the encoder, outputs (log, checkpoints, status) are written."""
import json

import pytest
import torch

from lagat.checkpoint import load_checkpoint
from lagat.train import TrainConfig, main, train
from lagat.synthetic import synthetic_scenes


def _data():
    return (synthetic_scenes(24, seed=1, accel_std=0.5, drift=0.4, n=8),
            synthetic_scenes(6, seed=2, accel_std=0.5, drift=0.4, n=8))


def _cfg(**kw):
    base = dict(epochs=3, batch_size=8, seed=0, threads=1, progress=False)
    base.update(kw)
    return TrainConfig(**base)


def test_tiny_training_lowers_loss_and_writes_outputs(tmp_path):
    tr, va = _data()
    res = train(_cfg(epochs=4), tr, va, r_max=60.0, out_dir=tmp_path, provenance={"files": ["synthetic"]})
    h = res.history
    assert len(h) == 4 and not res.partial
    assert h[-1]["train_total"] < h[0]["train_total"]
    assert h[-1]["val_total"] < h[0]["val_total"]
    assert min(r["val_total"] for r in h) == pytest.approx(res.best_val)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4]
    assert (tmp_path / "metrics.csv").read_text().startswith("epoch,")
    assert json.loads((tmp_path / "status.json").read_text())["partial"] is False
    model, ck = load_checkpoint(res.best_path)
    assert ck["r_max"] == 60.0 and ck["provenance"]["files"] == ["synthetic"]
    assert ck["training"]["best_val"] == pytest.approx(res.best_val)


def test_same_seed_same_numbers_and_resume_matches(tmp_path):
    tr, va = _data()
    full = train(_cfg(), tr, va, 60.0, tmp_path / "a")
    again = train(_cfg(), tr, va, 60.0, tmp_path / "b")
    assert [r["val_total"] for r in full.history] == [r["val_total"] for r in again.history]
    # "interrupted" after 2 epochs, then resumed to 3
    first = train(_cfg(epochs=2), tr, va, 60.0, tmp_path / "c")
    resumed = train(_cfg(), tr, va, 60.0, tmp_path / "c", resume=True)
    assert len(resumed.history) == 3
    assert resumed.wall_s > first.wall_s      # the kept epochs' time counts: a resumed run reports all of it
    assert resumed.history[-1]["val_total"] == pytest.approx(full.history[-1]["val_total"], rel=1e-6)
    a, _ = load_checkpoint(full.last_path)
    c, _ = load_checkpoint(resumed.last_path)
    assert all(torch.allclose(a.state_dict()[k], v, atol=1e-6) for k, v in c.state_dict().items())


def test_finetune_freezes_encoder_and_keeps_normalisation(tmp_path):
    tr, va = _data()
    pre = train(_cfg(epochs=1), tr, va, 60.0, tmp_path / "pre")
    before, _ = load_checkpoint(pre.best_path)
    ft = train(_cfg(stage="finetune", init=str(pre.best_path), epochs=2, lr=3e-4), tr[:12], va, 60.0,
               tmp_path / "ft")
    after, _ = load_checkpoint(ft.best_path)
    sb, sa = before.state_dict(), after.state_dict()
    assert all(torch.equal(sb[k], sa[k]) for k in sb if k.startswith("encoder.") or k.startswith("normaliser."))
    assert any(not torch.equal(sb[k], sa[k]) for k in sb if k.startswith("gat.") or k.startswith("heads."))


def test_lambda_ttc_and_ablation_models_train(tmp_path):
    tr, va = _data()
    for kind in ("lstm", "nolane"):
        res = train(_cfg(epochs=1, model=kind, lambda_ttc=1.0), tr, va, 60.0, tmp_path / kind)
        assert "train_ttc" in res.history[0]
        assert load_checkpoint(res.best_path)[0].config.kind == kind


def test_bad_configuration_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="--init"):
        TrainConfig(stage="finetune")
    with pytest.raises(ValueError, match="no validation scenes"):
        train(_cfg(), _data()[0], [], 60.0, tmp_path)
    assert main(["finetune", "--data", "x.txt"]) == 2
