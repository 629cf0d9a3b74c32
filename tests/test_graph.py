"""Scene graphs (DESIGN §4): edge rules, edge features, node features, build_scene fields, batching."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch_geometric.data import Batch

from lagat.features import node_features
from lagat.graph import R_LEFT, R_MERGING, R_RIGHT, R_SAME, build_edges
from lagat.scene import SceneWindow, build_scene, plain_batch, scene_fields

NONE = np.array([-1])


def edges(pos, v, lane, merge=None, leader=None, follower=None, r_max=5.0):
    n = len(pos)
    merge = np.zeros(n, bool) if merge is None else np.asarray(merge)
    leader = np.full(n, -1) if leader is None else np.asarray(leader)
    follower = np.full(n, -1) if follower is None else np.asarray(follower)
    ei, ea = build_edges(np.asarray(pos, float), np.asarray(v, float), np.asarray(lane), merge, leader,
                         follower, r_max)
    return {(int(j), int(i)): a for (j, i), a in zip(ei.T, ea)}


def test_single_vehicle_has_no_edges():
    ei, ea = build_edges(np.array([[0.0, 1.8]]), np.array([20.0]), np.array([1]), np.array([False]),
                         NONE, NONE, 50.0)
    assert ei.shape == (2, 0) and ea.shape == (0, 5) and ei.dtype == np.int64 and ea.dtype == np.float32


@pytest.mark.parametrize("dx, expected", [(9.0, True), (11.0, False)])
def test_adjacent_lane_within_10m(dx, expected):
    e = edges([[0, 1.85], [dx, 5.55]], [20, 20], [1, 2], r_max=5.0)
    assert ((1, 0) in e) is expected and ((0, 1) in e) is expected


def test_two_lanes_apart_is_not_adjacent():
    assert edges([[0, 1.85], [5, 9.25]], [20, 20], [1, 3], r_max=2.0) == {}


def test_leader_edge_beyond_r_max():
    # vehicle 1 is 0's recorded leader 100 m ahead; R_max 50 m: only the structural edge 1 -> 0 exists
    e = edges([[0, 1.8], [100, 1.8]], [25, 20], [1, 1], leader=[1, -1], r_max=50.0)
    assert set(e) == {(1, 0)}
    dx, dy, dv, ttc, r = e[(1, 0)]
    assert (dx, dy, dv, r) == (100, 0, -5, R_SAME)
    assert ttc == pytest.approx(20.0)
    e = edges([[0, 1.8], [100, 1.8]], [25, 20], [1, 1], follower=[-1, 0], r_max=50.0)
    assert set(e) == {(0, 1)}


def test_proximity_edges_both_ways():
    e = edges([[0, 0], [3, 4]], [20, 20], [1, 1], r_max=5.0)
    assert set(e) == {(0, 1), (1, 0)}
    assert edges([[0, 0], [3, 4.01]], [20, 20], [1, 1], r_max=5.0) == {}


def test_lane_codes_left_right():
    e = edges([[0, 1.85], [5, 5.55]], [20, 20], [1, 2], r_max=1.0)
    assert e[(1, 0)][4] == R_RIGHT     # j = 1 in lane 2 is to the right of i = 0 in lane 1
    assert e[(0, 1)][4] == R_LEFT      # j = 0 has the smaller lane number: left of i


def test_merging_code_takes_precedence_within_10m():
    e = edges([[0, 1.85], [8, 5.55]], [20, 20], [5, 6], merge=[False, True], r_max=100.0)
    assert e[(1, 0)][4] == R_MERGING and e[(0, 1)][4] == R_MERGING
    e = edges([[0, 1.85], [15, 5.55]], [20, 20], [5, 6], merge=[False, True], r_max=100.0)
    assert e[(1, 0)][4] == R_RIGHT     # beyond 10 m: ordinary lane relation
    e = edges([[0, 1.85], [8, 5.55]], [20, 20], [6, 7], merge=[True, True], r_max=100.0)
    assert e[(1, 0)][4] == R_RIGHT     # both on merge lanes: not "merging"


@pytest.mark.parametrize("vi, vj, xj, ttc", [
    (20.0, 15.0, 30.0, 6.0),    # j ahead, i faster: closing -> 30 / 5
    (15.0, 20.0, 30.0, 999.0),  # j ahead but pulling away: opening (the paper's eq. 11 would give 6)
    (20.0, 15.0, -30.0, 999.0),  # j behind
    (20.0, 20.0, 30.0, 999.0),  # no relative speed
    (30.0, 29.99, 50.0, 999.0),  # 5000 s clipped to 999
])
def test_ttc_sign(vi, vj, xj, ttc):
    e = edges([[0, 1.8], [xj, 1.8]], [vi, vj], [1, 1], r_max=100.0)
    assert e[(1, 0)][3] == pytest.approx(ttc)
    assert e[(1, 0)][2] == pytest.approx(vj - vi)


def reference_edges(pos, v, lane, merge, leader, follower, r_max):
    """Per-pair loops straight from DESIGN §4 — the oracle for the vectorised version."""
    out = {}
    n = len(pos)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            dx, dy = pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1]
            near = np.hypot(dx, dy) <= r_max
            struct = leader[i] == j or follower[i] == j
            adj = abs(lane[i] - lane[j]) == 1 and abs(dx) <= 10.0
            if not (near or struct or adj):
                continue
            ttc = dx / (v[i] - v[j]) if dx > 0 and v[i] > v[j] else 999.0
            ttc = min(max(ttc, 0.0), 999.0)
            if (merge[i] != merge[j]) and abs(dx) <= 10.0:
                r = 3
            elif lane[j] == lane[i]:
                r = 0
            elif lane[j] < lane[i]:
                r = 1
            else:
                r = 2
            out[(j, i)] = (dx, dy, v[j] - v[i], ttc, r)
    return out


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 25), seed=st.integers(0, 10_000), r_max=st.floats(1.0, 80.0))
def test_vectorised_matches_pairwise_reference(n, seed, r_max):
    rng = np.random.default_rng(seed)
    lane = rng.integers(1, 7, n)
    pos = np.stack([rng.uniform(0, 150, n), (lane - 0.5) * 3.7 + rng.normal(0, 0.3, n)], 1)
    v = rng.uniform(0, 30, n)
    merge = lane == 6
    leader = np.where(rng.random(n) < 0.5, rng.integers(0, n, n), -1)
    follower = np.where(rng.random(n) < 0.5, rng.integers(0, n, n), -1)
    ei, ea = build_edges(pos, v, lane, merge, leader, follower, r_max)
    got = {(int(j), int(i)): a for (j, i), a in zip(ei.T, ea)}
    ref = reference_edges(pos, v, lane, merge, leader, follower, r_max)
    assert set(got) == set(ref)
    for k, a in ref.items():
        assert np.allclose(got[k], np.asarray(a, dtype=np.float32), rtol=1e-5, atol=1e-4)


def test_node_features_lane_change_flag_past_only():
    lane = np.array([[1] * 10 + [2] * 20, [3] * 30])
    z = np.zeros((2, 30))
    f = node_features(z, z, z + 20, z, lane, np.full((2, 30), 4))
    assert f.shape == (2, 30, 6) and f.dtype == np.float32
    assert f[0, :, 5].tolist() == [0.0] * 10 + [1.0] + [0.0] * 19
    assert f[1, :, 5].sum() == 0 and f[1, 0, 4] == pytest.approx(0.75)


def _window(n=4, future=True, seed=0):
    rng = np.random.default_rng(seed)
    x0 = np.arange(n) * 12.0
    v = rng.uniform(15, 25, n)
    acc = rng.uniform(-1, 1, n)
    k = (np.arange(30) - 29) * 0.1
    x = x0[:, None] + v[:, None] * k + 0.5 * acc[:, None] * k**2
    lane = np.ones((n, 30))
    hist = np.stack([x, np.full_like(x, 1.85), v[:, None] + acc[:, None] * k, np.broadcast_to(acc[:, None], x.shape),
                     lane, np.full_like(x, 3.0)], -1)
    kw = {}
    if future:
        kf = np.arange(1, 51) * 0.1
        fx = x0[:, None] + v[:, None] * kf + 0.5 * acc[:, None] * kf**2
        kw = {"future": np.stack([fx, np.full_like(fx, 1.85)], -1), "future_mask": np.arange(50)[None] < 40}
        kw["future_mask"] = np.repeat(kw["future_mask"], n, 0)
    ids = np.arange(10, 10 + n)
    return SceneWindow(vehicle_id=ids, hist=hist, length=np.full(n, 4.5), width=np.full(n, 1.8),
                       is_merge_lane=np.zeros(n, bool), leader_id=np.r_[ids[1:], 0],
                       follower_id=np.r_[0, ids[:-1]], leader_gap=np.full(n, 12.0), **kw), x0, v, acc


FIELDS = {"hist", "edge_index", "edge_attr", "last_pos", "last_vel", "last_acc", "fut", "fut_mask", "length",
          "width", "vehicle_id", "target_mask", "num_nodes"}


def test_build_scene_fields_and_kinematics():
    w, x0, v, acc = _window()
    d = build_scene(w, r_max=5.0)
    assert set(d.keys()) == FIELDS and d.num_nodes == 4
    assert d.hist.shape == (4, 30, 6) and d.hist.dtype == torch.float32
    assert torch.allclose(d.last_pos[:, 0], torch.tensor(x0, dtype=torch.float32))
    # last_vel from the last two positions: v - a*dt/2; last_acc from the last three: a
    assert np.allclose(d.last_vel[:, 0].numpy(), v - acc * 0.05, atol=1e-4)
    assert np.allclose(d.last_acc[:, 0].numpy(), acc, atol=1e-2)
    assert d.fut_mask.sum(1).tolist() == [40] * 4
    assert torch.allclose(d.fut[:, 9, 0], torch.tensor(v * 1.0 + 0.5 * acc, dtype=torch.float32), atol=1e-4)
    assert (d.fut[:, 40:] == 0).all()
    # leader/follower ids mapped to rows: 12 m apart > R_max 5 m, so only the structural chain edges
    assert sorted(map(tuple, d.edge_index.T.tolist())) == [(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)]
    assert d.target_mask.all()


def test_build_scene_online_without_future():
    w, *_ = _window(future=False)
    d = build_scene(w, r_max=30.0)
    assert set(d.keys()) == FIELDS
    assert d.fut.shape == (4, 50, 2) and not d.fut_mask.any() and d.target_mask.all()


def test_leader_not_in_scene_is_ignored():
    w, *_ = _window(n=2)
    w.leader_id = np.array([999, 0])
    d = build_scene(w, r_max=1.0)
    assert d.edge_index.shape[1] == 1  # only 1 -> 0 via vehicle 1's follower record


def test_batch_offsets_edges():
    a = build_scene(_window(3, seed=1)[0], 5.0)
    b = build_scene(_window(2, seed=2)[0], 5.0)
    batch = Batch.from_data_list([a, b])
    assert batch.num_nodes == 5 and batch.hist.shape == (5, 30, 6)
    assert torch.equal(batch.edge_index[:, a.edge_index.shape[1]:], b.edge_index + 3)
    assert batch.batch.tolist() == [0, 0, 0, 1, 1]


def test_plain_batch_holds_what_pyg_batches():
    """A baselines-only online run batches ``scene_fields`` without PyG (``plain_batch``): every field as
    ``Batch.from_data_list`` gives it (edge indices offset, ``batch`` and ``ptr``), one scene as its own Data."""
    windows = [_window(3, seed=1)[0], _window(2, seed=2)[0]]
    pyg = Batch.from_data_list([build_scene(w, 5.0) for w in windows])
    plain = plain_batch([scene_fields(w, 5.0) for w in windows])
    assert set(vars(plain)) == set(pyg.keys()) and plain.num_nodes == pyg.num_nodes == 5
    for key in set(pyg.keys()) - {"num_nodes"}:
        assert torch.equal(getattr(plain, key), getattr(pyg, key)), key
    one = build_scene(windows[0], 5.0)
    single = plain_batch([scene_fields(windows[0], 5.0)])
    assert set(vars(single)) == set(one.keys()) and not hasattr(single, "ptr")
    assert all(torch.equal(getattr(single, k), getattr(one, k)) for k in one.keys() if k != "num_nodes")
