"""Baselines: constant velocity exact on constant-velocity tracks, constant acceleration, protocol."""
import pytest
import torch
from torch_geometric.data import Batch

from lagat.baselines import ConstantAcceleration, ConstantVelocity, constant_acceleration_displacement
from lagat.metrics import MetricAccumulator
from lagat.predictors import ModelPredictor, Predictor, load_predictor
from lagat.model import LAGAT
from lagat.synthetic import synthetic_scenes


def test_constant_velocity_zero_error_on_constant_velocity_tracks():
    b = Batch.from_data_list(synthetic_scenes(4, seed=1))
    acc = MetricAccumulator(probabilistic=False)
    acc.update(ConstantVelocity().predict(b), b)
    r = acc.result()
    for h in ("1s", "3s", "5s"):
        assert r[h]["n"] == b.num_nodes
        assert r[h]["ade"] < 1e-3 and r[h]["fde"] < 1e-3
    assert max(r["rmse"].values()) < 1e-3


def test_constant_velocity_not_exact_when_accelerating_but_ca_is():
    b = Batch.from_data_list(synthetic_scenes(4, seed=2, accel_std=1.0))
    cv, ca = MetricAccumulator(False), MetricAccumulator(False)
    cv.update(ConstantVelocity().predict(b), b)
    ca.update(ConstantAcceleration().predict(b), b)
    assert cv.result()["5s"]["fde"] > 1.0
    # last_vel (velocity at t − 0.05 s) carried on to t: CA is exact on constant-acceleration tracks.
    assert ca.result()["5s"]["fde"] < 1e-3 and max(ca.result()["rmse"].values()) < 1e-3


def test_constant_acceleration_does_not_reverse():
    v0 = torch.tensor([[10.0, 0.0]])
    a = torch.tensor([[-5.0, 0.0]])
    d = constant_acceleration_displacement(v0, a, 50)
    assert torch.all(d[0, 1:, 0] >= d[0, :-1, 0] - 1e-6)                 # never moves backwards
    assert torch.isclose(d[0, -1, 0], torch.tensor(10.0 ** 2 / (2 * 5.0)))  # stops after 10 m
    assert torch.isclose(d[0, 9, 0], torch.tensor(10 * 1.0 - 0.5 * 5 * 1.0))  # before the stop: free law


def test_deterministic_baselines_follow_protocol():
    b = Batch.from_data_list(synthetic_scenes(2))
    for p in (ConstantVelocity(), ConstantAcceleration(), load_predictor("cv"), load_predictor("ca")):
        assert isinstance(p, Predictor) and not p.probabilistic
        out = p.predict(b)
        assert {t: o.shape for t, o in out.items()} == {t: (b.num_nodes, t, 5) for t in (10, 30, 50)}
        assert torch.all(out[50][..., 2:] == 0)


def test_model_predictor_follows_protocol():
    p = ModelPredictor(LAGAT(), r_max=50.0)
    assert isinstance(p, Predictor) and p.probabilistic and p.name == "lagat"
    out = p.predict(Batch.from_data_list(synthetic_scenes(2)))
    assert not out[10].requires_grad


def test_every_kind_of_predictor_refuses_a_list_of_scenes_naming_the_batching():
    """``predict`` takes one scene or a Batch; a plain list was an AttributeError ('list' object has no attribute
    'hist' / 'last_vel'), now a TypeError saying how to batch it, alike for the baselines, the shipped models and
    a predictor of one's own."""
    scenes = synthetic_scenes(2, seed=3)
    for name in ("cv", "ca", "lagat", "lstm", "examples.damped_cv:DampedCV"):
        p = load_predictor(name, "damped" if ":" in name else None)
        with pytest.raises(TypeError, match=r"predict\(\) takes one scene or a Batch, got a list of 2 scenes; batch "
                                            r"them with torch_geometric.data.Batch.from_data_list\(scenes\)"):
            p.predict(scenes)
        assert p.predict(Batch.from_data_list(scenes))[50].shape[0] == sum(s.num_nodes for s in scenes)
