"""LA-GAT architecture: parameter count, shapes, masking-independence of outputs, lane bias behaviour."""
import pytest
import torch
from torch_geometric.data import Batch

from lagat.lane_gat import LaneAwareGATv2
from lagat.model import LAGAT, ModelConfig, count_trainable
from lagat.normalisation import fit_normaliser
from lagat.synthetic import synthetic_scene, synthetic_scenes


def test_parameter_count_is_papers():
    assert count_trainable(LAGAT(ModelConfig(kind="lagat"))) == 336_458


def test_ablation_parameter_counts():
    # no-lane-bias drops exactly the 2×4 λ values; LSTM-only drops both GAT layers (2 × (33,920 + 256 + 4)).
    assert count_trainable(LAGAT(ModelConfig(kind="nolane"))) == 336_458 - 8
    assert count_trainable(LAGAT(ModelConfig(kind="lstm"))) == 336_458 - 2 * (33_920 + 256 + 4)


def test_lambda_initialised_and_trainable():
    m = LAGAT()
    for layer in m.gat:
        assert torch.equal(layer.lam.detach(), torch.tensor([0.0, 0.0, 0.0, 1.0]))
        assert layer.lam.requires_grad
    nl = LAGAT(ModelConfig(kind="nolane"))
    assert all(not isinstance(layer.lam, torch.nn.Parameter) and layer.lam.abs().sum() == 0 for layer in nl.gat)


def test_output_shapes_and_finite():
    scenes = synthetic_scenes(3, accel_std=0.3, drift=0.3)
    b = Batch.from_data_list(scenes)
    m = LAGAT(normaliser=fit_normaliser(scenes))
    out = m(b)
    assert set(out) == {10, 30, 50}
    for t, p in out.items():
        assert p.shape == (b.num_nodes, t, 5)
        assert torch.isfinite(p).all()


def test_scene_outputs_do_not_depend_on_other_scenes_in_batch():
    scenes = synthetic_scenes(3, drift=0.3)
    m = LAGAT(normaliser=fit_normaliser(scenes)).eval()
    alone = m(Batch.from_data_list([scenes[1]]))[50]
    together = m(Batch.from_data_list(scenes))[50]
    n0 = scenes[0].num_nodes
    assert torch.allclose(together[n0:n0 + scenes[1].num_nodes], alone, atol=1e-5)


def test_translation_invariance_of_history():
    sc = synthetic_scene(n=8, seed=3, drift=0.3)
    m = LAGAT(normaliser=fit_normaliser([sc])).eval()
    shifted = sc.clone()
    shifted.hist = sc.hist.clone()
    shifted.hist[..., 0] += 500.0
    shifted.last_pos = sc.last_pos + torch.tensor([500.0, 0.0])
    assert torch.allclose(m(sc)[30], m(shifted)[30], atol=1e-4)


def test_graph_matters_for_lagat_but_not_lstm():
    sc = synthetic_scene(n=10, seed=4)
    cut = sc.clone()
    cut.edge_index = sc.edge_index[:, :0]
    cut.edge_attr = sc.edge_attr[:0]
    torch.manual_seed(0)
    gat = LAGAT(normaliser=fit_normaliser([sc])).eval()
    assert not torch.allclose(gat(sc)[10], gat(cut)[10])
    lstm = LAGAT(ModelConfig(kind="lstm"), normaliser=fit_normaliser([sc])).eval()
    assert torch.equal(lstm(sc)[10], lstm(cut)[10])


def test_lane_bias_changes_attention_input():
    layer = LaneAwareGATv2()
    x = torch.randn(3, 128)
    ei = torch.tensor([[1, 2], [0, 0]])
    ea = torch.tensor([[1.0, 0, 0, 0.1, 3.0], [1.0, 0, 0, 0.1, 0.0]])
    before = layer(x, ei, ea)
    with torch.no_grad():
        layer.lam[3] = 5.0
    assert not torch.allclose(before, layer(x, ei, ea))


def test_backward_reaches_every_parameter():
    scenes = synthetic_scenes(2, accel_std=0.3)
    m = LAGAT(normaliser=fit_normaliser(scenes))
    out = m(Batch.from_data_list(scenes))
    sum(p.sum() for p in out.values()).backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None]
    assert not missing


@pytest.mark.parametrize("kind", ["lagat", "nolane", "lstm"])
def test_cv_residual_flag_starts_near_constant_velocity(kind):
    sc = synthetic_scene(n=6, seed=5)
    m = LAGAT(ModelConfig(kind=kind, cv_residual=True), normaliser=fit_normaliser([sc], cv_residual=True))
    with torch.no_grad():
        for p in m.heads.parameters():
            p.zero_()
    mu = m(sc)[50][..., :2]
    assert torch.allclose(mu, sc.fut, atol=1e-3)  # constant-velocity scene: residual 0 is exact


def test_a_process_that_built_the_model_leaves_no_pyg_template_sources_in_the_temp_dir(tmp_path) -> None:
    """PyG writes GATv2Conv's generated ``propagate`` / ``edge_updater`` modules into the temp dir and never
    removes them: every run, worker process and test left two files there (~14 KB) for good."""
    import os
    import subprocess
    import sys
    code = "from lagat.predictors import load_predictor; load_predictor('lagat')"
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "TMPDIR": str(tmp_path)})
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith("torch_geometric")]
