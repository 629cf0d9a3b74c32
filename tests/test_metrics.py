"""Metrics: hand-computed ADE/FDE/RMSE/miss rate, horizon sample selection, SSM rates pred vs truth."""
import math

import numpy as np
import pytest
import torch

from lagat.baselines import ConstantVelocity
from lagat.metrics import MetricAccumulator, SSMRateAccumulator, step_jitter
from lagat.synthetic import synthetic_scene


def _pred_with_offset(sc, dx):
    return {t: torch.cat([sc.fut[:, :t] + torch.tensor([dx, 0.0]), torch.zeros(sc.num_nodes, t, 3)], -1)
            for t in (10, 30, 50)}


def test_constant_offset_gives_known_errors():
    sc = synthetic_scene(n=5, seed=0)
    acc = MetricAccumulator(probabilistic=True)
    acc.update(_pred_with_offset(sc, 3.0), sc)
    r = acc.result()
    for h in ("1s", "3s", "5s"):
        assert math.isclose(r[h]["ade"], 3.0, rel_tol=1e-5)
        assert math.isclose(r[h]["fde"], 3.0, rel_tol=1e-5)
        assert r[h]["miss_rate"] == 1.0
        assert math.isclose(r[h]["nll"], 0.5 * 9 + math.log(2 * math.pi), rel_tol=1e-5)
    assert all(math.isclose(v, 3.0, rel_tol=1e-5) for v in r["rmse"].values())


@pytest.mark.parametrize("spread", [1.0, 2.0])
def test_coverage_is_share_inside_the_predicted_ellipses(spread):
    """Truths drawn from the predicted correlated Gaussian land inside its 50 / 95 % ellipses 50 / 95 % of the
    time; drawn with twice its spread (an overconfident predictor), 1 − (1 − level)^(1/4) of the time (16 / 53 %)."""
    sc = synthetic_scene(n=2000, seed=2)
    g = torch.Generator().manual_seed(0)
    sx, sy, rho = 0.5, 2.0, 0.6
    z1, z2 = torch.randn(2000, generator=g), torch.randn(2000, generator=g)
    noise = spread * torch.stack([sx * z1, sy * (rho * z1 + math.sqrt(1 - rho ** 2) * z2)], -1)
    params = torch.tensor([math.log(sx), math.log(sy), math.atanh(rho)])
    pred = {t: torch.cat([sc.fut[:, :t], params.expand(sc.num_nodes, t, 3)], -1) for t in (10, 30, 50)}
    for t in pred:
        pred[t][:, -1, 0:2] -= noise      # truth − mean = noise at the horizon's last step
    acc = MetricAccumulator(probabilistic=True)
    acc.update(pred, sc)
    r = acc.result()
    for h in ("1s", "3s", "5s"):
        for level in (0.5, 0.95):
            expected = 1 - (1 - level) ** (1 / spread ** 2)
            assert abs(r[h][f"coverage{round(100 * level)}"] - expected) < 0.03


def test_rmse_is_sqrt_of_mean_square_not_mean_of_errors():
    sc = synthetic_scene(n=2, seed=0)
    pred = _pred_with_offset(sc, 0.0)
    pred[50][0, :, 0] += 1.0
    pred[50][1, :, 0] += 3.0
    acc = MetricAccumulator(False)
    acc.update(pred, sc)
    assert math.isclose(acc.result()["rmse"]["5s"], math.sqrt((1 + 9) / 2), rel_tol=1e-5)


def test_first_step_rmse_is_the_1s_heads_first_step():
    """The 0.1 s error of the 1 s head only (the step a rollout applies): the other heads and later steps are off."""
    sc = synthetic_scene(n=3, seed=0)
    pred = _pred_with_offset(sc, 0.0)
    pred[10][0, 0, 0] += 0.3
    pred[10][1, 0, 1] += 0.4
    pred[10][:, 1:, 0] += 5.0            # later steps of the 1 s head
    pred[50][:, 0, 0] += 7.0             # the 5 s head's first step
    sc.fut_mask[2, 0] = False            # no known first step: not a sample
    acc = MetricAccumulator(False)
    acc.update(pred, sc)
    r = acc.result()
    assert r["first_step_n"] == 2
    assert math.isclose(r["first_step_rmse"], math.sqrt((0.3 ** 2 + 0.4 ** 2) / 2), rel_tol=1e-5)


def test_horizon_samples_need_full_future_and_target():
    sc = synthetic_scene(n=6, seed=1)
    sc.fut_mask[0, 35:] = False      # covers 1 s and 3 s, not 5 s
    sc.fut_mask[1, 5:] = False       # covers nothing
    sc.target_mask[2] = False
    acc = MetricAccumulator(False)
    acc.update(ConstantVelocity().predict(sc), sc)
    r = acc.result()
    assert (r["1s"]["n"], r["3s"]["n"], r["5s"]["n"]) == (4, 4, 3)
    assert r["rmse_n"]["1s"] == 4 and r["rmse_n"]["4s"] == 3


def _rates_of_perfect_prediction_and_truth(sc):
    pred = SSMRateAccumulator()
    pred.update(_pred_with_offset(sc, 0.0), sc)
    truth = SSMRateAccumulator(truth=True)
    truth.update(None, sc)
    return pred.result(), truth.result()


def test_ssm_rates_equal_on_truth_when_prediction_is_perfect():
    pred, truth = _rates_of_perfect_prediction_and_truth(synthetic_scene(n=20, seed=3, lanes=2))
    assert pred == truth
    assert truth["5s"]["n"] == 20
    # Synthetic lanes hold random, overlapping placements: some events must be found.
    assert truth["5s"]["collision_bbox"] > 0


@pytest.mark.parametrize("seed", [1, 2, 4])
def test_truth_rates_see_only_their_horizon(seed):
    # Accelerating vehicles: a speed fit that reached past H (the truth scored on all 50 steps) flagged
    # TTC / DRAC events at 1 s and 3 s that a perfect prediction of those H steps does not have.
    pred, truth = _rates_of_perfect_prediction_and_truth(synthetic_scene(n=30, seed=seed, lanes=2, accel_std=3.0))
    assert pred == truth


def test_step_jitter_is_the_mean_second_difference():
    t = np.arange(1, 31) * 0.1
    start = np.zeros((3, 2))
    smooth = np.stack([20 * t + 1.5 * t * t, 0 * t], -1)               # constant acceleration 3 m/s²
    noisy = smooth + np.stack([0.05 * (-1.0) ** np.arange(30), 0 * t], -1)
    traj = np.stack([smooth, noisy, np.stack([20 * t, 0.5 * t], -1)])
    j = step_jitter(start, traj)
    assert j[0] == pytest.approx(3.0 * 0.1 ** 2)                        # a·dt² per step
    assert j[1] > 0.15 and j[2] == pytest.approx(0.0, abs=1e-12)        # ±5 cm alternation ≈ 0.2 m per step
    p = np.concatenate([start[:, None], traj], axis=1)                 # written out: all second differences
    want = np.linalg.norm(p[:, 2:] - 2 * p[:, 1:-1] + p[:, :-2], axis=-1).mean(axis=1)
    np.testing.assert_allclose(j, want, atol=1e-12)
    shifted = np.array([[5.0, -2.0]])[:, None] + traj                  # translation-invariant; None = origin
    np.testing.assert_allclose(step_jitter(np.full((3, 2), [5.0, -2.0]), shifted), step_jitter(None, traj), atol=1e-9)
    assert step_jitter(start, traj[:, :1]).tolist() == [0.0, 0.0, 0.0]   # one step: no second difference
