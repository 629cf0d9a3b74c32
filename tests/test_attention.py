"""Self-loop attention diagnostics (lagat.attention) on real model forward passes."""
import json

import pytest
import torch
from torch_geometric.data import Batch

from fixtures_data import NGSIM_SAMPLE
from lagat.attention import main, self_loop_attention
from lagat.checkpoint import save_checkpoint
from lagat.model import LAGAT, ModelConfig
from lagat.normalisation import fit_normaliser
from lagat.synthetic import synthetic_scenes


def test_uniform_attention_gives_one_over_in_degree():
    """With the attention vectors zeroed every incoming edge scores the same, so the self-loop's weight is
    exactly 1 / in-degree; a trained model is measured against that baseline."""
    torch.manual_seed(0)
    scenes = synthetic_scenes(3, seed=2, n=9)
    model = LAGAT(normaliser=fit_normaliser(scenes))
    batch = Batch.from_data_list(scenes)
    trained_like = self_loop_attention(model, batch)
    for layer in model.gat:
        layer.conv.att.data.zero_()
    layers = self_loop_attention(model, batch)
    ei, _ = model.graph_edges(batch, batch.num_nodes)
    degree = torch.bincount(ei[1], minlength=batch.num_nodes).double()
    assert len(layers) == 2
    for d in layers:
        assert torch.allclose(d["self_weight"], 1 / degree)
        assert d["uniform_weight_median"] == pytest.approx(float((1 / degree).median()))
        assert d["self_is_largest_share"] == 1.0          # ties count as largest
    assert not torch.allclose(trained_like[0]["self_weight"], 1 / degree)   # random attention is not uniform


def test_lstm_only_has_no_graph_attention():
    scenes = synthetic_scenes(1, seed=2, n=5)
    with pytest.raises(ValueError, match="no graph layers"):
        self_loop_attention(LAGAT(ModelConfig(kind="lstm")), Batch.from_data_list(scenes))


@pytest.mark.skipif(not NGSIM_SAMPLE.is_file(), reason="shared NGSIM sample not available")
def test_cli_on_real_rows(tmp_path, capsys):
    torch.manual_seed(1)
    for kind in ("lagat", "lstm"):
        save_checkpoint(tmp_path / f"{kind}.pt", LAGAT(ModelConfig(kind=kind)), r_max=30.0)
    out = tmp_path / "attention.json"
    assert main(["--checkpoint", str(tmp_path / "lagat.pt"), "--data", str(NGSIM_SAMPLE), "--stride", "10",
                 "--every", "3", "--json", str(out), "--cache-dir", str(tmp_path / "cache")]) == 0
    res = json.loads(out.read_text())
    assert res["scenes"] > 0 and len(res["layers"]) == 2
    assert all(0 < d["self_weight_median"] <= 1 for d in res["layers"])
    assert "| 1 |" in capsys.readouterr().out
    assert main(["--checkpoint", str(tmp_path / "lstm.pt"), "--data", str(NGSIM_SAMPLE),
                 "--cache-dir", str(tmp_path / "cache")]) == 2
