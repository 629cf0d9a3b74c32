"""Loss: NLL equals MultivariateNormal's, masking, ADE term, TTC penalty is vectorised and differentiable."""
import math

import numpy as np
import torch
from torch_geometric.data import Batch

from lagat.losses import LossConfig, bivariate_nll, lagat_loss, speed_filter, ttc_penalty
from lagat.ssm import longitudinal_speed
from lagat.synthetic import synthetic_scene


def test_nll_matches_torch_multivariate_normal():
    g = torch.Generator().manual_seed(0)
    n = 500
    pred = torch.randn(n, 5, generator=g, dtype=torch.float64)
    pred[:, 2:4] *= 0.7
    pred[:, 4] = (pred[:, 4] * 1.5).clamp(-3.5, 3.5)  # inside the |ρ| ≤ 0.999 stability clamp
    y = torch.randn(n, 2, generator=g, dtype=torch.float64) * 2
    sx, sy, rho = pred[:, 2].exp(), pred[:, 3].exp(), torch.tanh(pred[:, 4])
    cov = torch.stack([torch.stack([sx * sx, rho * sx * sy], -1), torch.stack([rho * sx * sy, sy * sy], -1)], -2)
    ref = -torch.distributions.MultivariateNormal(pred[:, :2], covariance_matrix=cov).log_prob(y)
    assert torch.allclose(bivariate_nll(pred, y), ref, rtol=1e-9, atol=1e-9)


def test_nll_finite_for_extreme_correlation():
    pred = torch.tensor([[0.0, 0.0, 0.0, 0.0, 40.0], [0.0, 0.0, 0.0, 0.0, -40.0]])
    assert torch.isfinite(bivariate_nll(pred, torch.tensor([[1.0, -1.0], [1.0, 1.0]]))).all()


def test_nll_standard_normal_at_mean():
    assert math.isclose(float(bivariate_nll(torch.zeros(5), torch.zeros(2))), math.log(2 * math.pi), rel_tol=1e-6)


def _perfect(sc):
    return {t: torch.cat([sc.fut[:, :t], torch.zeros(sc.num_nodes, t, 3)], -1) for t in (10, 30, 50)}


def test_loss_masks_unknown_steps_and_non_targets():
    sc = synthetic_scene(n=6, seed=1, fut_valid=20)
    preds = _perfect(sc)
    base = lagat_loss(preds, sc)
    assert float(base["ade"]) < 1e-6
    # Garbage in masked entries (steps ≥ 20 and non-target nodes) must not change the loss.
    sc.target_mask[0] = False
    for t, p in preds.items():
        p[:, 20:, :2] += 1000.0
        p[0, :, :2] += 1000.0
    after = lagat_loss(preds, sc)
    assert float(after["ade"]) < 1e-6
    assert torch.allclose(after["nll"], base["nll"])
    # ... while an error in a valid entry does.
    preds[10][1, 3, 0] += 4.0
    assert float(lagat_loss(preds, sc)["ade"]) > 0


def test_total_is_nll_plus_half_ade_averaged_over_horizons():
    sc = synthetic_scene(n=5, seed=2)
    preds = {t: torch.randn(5, t, 5) for t in (10, 30, 50)}
    parts = lagat_loss(preds, sc)
    assert torch.allclose(parts["total"], parts["nll"] + 0.5 * parts["ade"])


def _pair_scene(gap_m, v_follow, v_lead):
    """Two cars in one lane: i = node 0 behind, j = node 1 ahead; edge j → i."""
    sc = synthetic_scene(n=2, seed=0)
    sc.last_pos = torch.tensor([[0.0, 1.8], [gap_m + 4.5, 1.8]])
    sc.length = torch.tensor([4.5, 4.5])
    sc.width = torch.tensor([1.8, 1.8])
    sc.target_mask = torch.tensor([True, True])
    sc.edge_index = torch.tensor([[1], [0]])
    sc.edge_attr = torch.tensor([[gap_m + 4.5, 0.0, v_lead - v_follow, 999.0, 0.0]])
    k = torch.arange(1, 51) * 0.1
    mu = torch.stack([torch.stack([v_follow * k, 0 * k], -1), torch.stack([v_lead * k, 0 * k], -1)])
    return sc, torch.cat([mu, torch.zeros(2, 50, 3)], -1)


def test_ttc_penalty_zero_when_opening_positive_when_closing():
    sc, pred = _pair_scene(10.0, 20.0, 25.0)
    assert float(ttc_penalty(pred, sc)) == 0.0
    sc, pred = _pair_scene(10.0, 25.0, 20.0)   # TTC starts at 2 s < 3 s
    pred.requires_grad_(True)
    pen = ttc_penalty(pred, sc)
    assert float(pen.detach()) > 0
    pen.backward()
    assert pred.grad[..., 0].abs().sum() > 0


def test_ttc_penalty_in_total_loss_only_when_enabled():
    sc, pred = _pair_scene(10.0, 25.0, 20.0)
    preds = {t: pred[:, :t] for t in (10, 30, 50)}
    off = lagat_loss(preds, sc)
    on = lagat_loss(preds, sc, LossConfig(ttc_weight=2.0))
    assert "ttc" not in off
    assert torch.allclose(on["total"], off["total"] + 2.0 * on["ttc"])


def test_ttc_penalty_batched_equals_per_scene_mean_structure():
    a, pa = _pair_scene(10.0, 25.0, 20.0)
    b = Batch.from_data_list([a, a])
    pb = torch.cat([pa, pa])
    assert torch.allclose(ttc_penalty(pb, b), ttc_penalty(pa, a))


def test_penalty_speeds_are_the_ssm_functions_speeds():
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.uniform(0.5, 3.0, (6, 50)), axis=1)
    start = rng.uniform(-1.0, 0.0, 6)
    want, _ = longitudinal_speed(x, np.ones_like(x, bool), 0.1, start=start)
    got = np.concatenate([start[:, None], x], axis=1) @ speed_filter(50, 0.1)
    np.testing.assert_allclose(got, want, atol=1e-9)
    fd, _ = longitudinal_speed(x, np.ones_like(x, bool), 0.1, start=start, half_window=0)
    np.testing.assert_allclose(np.concatenate([start[:, None], x], axis=1) @ speed_filter(50, 0.1, 0), fd, atol=1e-9)


def test_ttc_penalty_ignores_step_jitter_of_the_means():
    """Follower 3 m behind a leader at the same speed, ±0.1 m alternating noise on its predicted means:
    finite differences would read ±2 m/s closing (TTC 1.5 s < 3 s); the windowed speeds read none."""
    sc, pred = _pair_scene(3.0, 20.0, 20.0)
    pred[0, :, 0] += 0.1 * (-1.0) ** torch.arange(50)
    assert float(ttc_penalty(pred, sc)) == 0.0
    xs = torch.cat([sc.last_pos[:, None, 0], sc.last_pos[:, None, 0] + pred[..., 0]], 1).numpy()
    fd = xs @ speed_filter(50, 0.1, 0)
    assert (fd[0] - fd[1]).max() > 1.5          # what the penalty would have counted as closing
