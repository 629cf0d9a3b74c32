"""The one SSM function on hand-made pairs with known answers."""
import math

import numpy as np
import pytest

from lagat.ssm import SPEED_HALF_WINDOW, longitudinal_speed, ssm_events

DT = 0.1
L, W = 4.0, 2.0


def _pair(x_follow0, v_follow, x_lead0, v_lead, y_follow=0.0, y_lead=0.0, steps=50):
    t = np.arange(1, steps + 1) * DT
    follow = np.stack([x_follow0 + v_follow * t, np.full(steps, y_follow)], -1)
    lead = np.stack([x_lead0 + v_lead * t, np.full(steps, y_lead)], -1)
    return np.stack([follow, lead]), np.full(2, L), np.full(2, W)


def test_known_ttc_and_drac():
    # bumper gap 20 m at t=0 (centres 24 m apart), closing 10 m/s: at step k the gap is 20 − k·DT·10.
    traj, length, width = _pair(0.0, 30.0, 24.0, 20.0)
    ev = ssm_events(traj, length, width, dt=DT)
    # Last step (k = 50, 5 s) has gap 20 − 50 = −30 < 0: they pass through each other → collisions too.
    # First step: gap 19 m, TTC = 1.9 s; TTC < 1.5 s first when gap < 15 m: 20 − 10·0.1·k < 15 → k > 5 → k=6.
    assert math.isclose(ev.min_ttc[0, 1], 0.1, rel_tol=1e-6)      # gap 1 m at k = 19, closing 10 m/s
    assert ev.pair_first_step["ttc_violation"][0, 1] == 5           # index 5 = step k = 6
    assert ev.ttc_violation[0] and not ev.ttc_violation[1]          # only the follower has a TTC
    # DRAC = 100 / (2·gap) > 3.4 ⇔ gap < 14.7 m: first at k = 6 (gap 14 m)
    assert ev.pair_first_step["drac_exceedance"][0, 1] == 5
    assert math.isclose(ev.max_drac[0, 1], 100.0 / 2.0, rel_tol=1e-6)


def test_collision_at_known_step():
    # gap 20 m closing 10 m/s: boxes touch when gap < 0 → first at k = 21 (gap −1 m); centres < 2 m when
    # centre distance 24 − k → k = 23 (distance 1 m).
    traj, length, width = _pair(0.0, 30.0, 24.0, 20.0)
    ev = ssm_events(traj, length, width, dt=DT)
    assert ev.pair_first_step["collision_bbox"][0, 1] == 20
    assert ev.pair_first_step["collision_centre"][0, 1] == 22
    assert ev.collision_bbox.all() and ev.collision_centre.all()    # both members of the pair
    assert ev.within(20)["collision_bbox"].sum() == 0 and ev.within(21)["collision_bbox"].all()


def test_opening_gap_gives_no_ttc():
    traj, length, width = _pair(0.0, 20.0, 24.0, 30.0)
    ev = ssm_events(traj, length, width, dt=DT)
    assert np.isinf(ev.min_ttc).all()
    assert not ev.ttc_violation.any() and not ev.drac_exceedance.any()
    assert not ev.collision_centre.any() and not ev.collision_bbox.any()


def test_no_lateral_overlap_no_ttc_but_centre_rule_is_separate():
    # Adjacent lanes 3.6 m apart: closing fast, no TTC (no lateral overlap), no bbox collision, but the
    # centre-distance rule (paper: < 2 m) does not fire either at 3.6 m lateral offset.
    traj, length, width = _pair(0.0, 30.0, 24.0, 20.0, y_lead=3.6)
    ev = ssm_events(traj, length, width, dt=DT)
    assert np.isinf(ev.min_ttc).all() and not ev.collision_bbox.any() and not ev.collision_centre.any()


def test_absent_steps_are_ignored():
    traj, length, width = _pair(0.0, 30.0, 24.0, 20.0)
    present = np.ones((2, 50), bool)
    present[1, 10:] = False                          # the leader leaves before it gets close
    ev = ssm_events(traj, length, width, present, dt=DT)
    assert not ev.collision_bbox.any()
    assert ev.pair_first_step["ttc_violation"][0, 1] == 5
    assert math.isclose(ev.min_ttc[0, 1], (20 - 10 * 1.0) / 10.0, rel_tol=1e-6)  # last present step k = 10


def test_start_position_sets_first_speed():
    traj, length, width = _pair(0.0, 30.0, 24.0, 20.0, steps=3)
    start = np.array([[0.0, 0.0], [24.0, 0.0]])
    a = ssm_events(traj, length, width, dt=DT, start=start)
    b = ssm_events(traj, length, width, dt=DT)
    assert math.isclose(a.min_ttc[0, 1], b.min_ttc[0, 1])             # constant speeds: same
    assert math.isclose(a.min_ttc[0, 1], (20 - 3.0) / 10.0, rel_tol=1e-6)


def _dense_reference(traj, length, width, dt=DT, ttc_thr=1.5, drac_thr=3.4, cd=2.0):
    """Unpruned all-pairs loop over steps: the definition written out, to check the vectorised pruning."""
    n, t, _ = traj.shape
    m = SPEED_HALF_WINDOW
    v = np.zeros((n, t))
    for i in range(n):                   # speed = slope of the line fitted through steps k − m … k + m
        for k in range(t):
            ks = np.arange(max(k - m, 0), min(k + m + 1, t))
            v[i, k] = np.polyfit(ks * dt, traj[i, ks, 0], 1)[0]
    res = {k: np.zeros(n, bool) for k in ("collision_centre", "collision_bbox", "ttc_violation", "drac_exceedance")}
    min_ttc = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            for k in range(t):
                dx, dy = traj[j, k, 0] - traj[i, k, 0], traj[j, k, 1] - traj[i, k, 1]
                hl, hw = (length[i] + length[j]) / 2, (width[i] + width[j]) / 2
                res["collision_centre"][i] |= np.hypot(dx, dy) < cd
                res["collision_bbox"][i] |= abs(dx) < hl and abs(dy) < hw
                gap, closing = dx - hl, v[i, k] - v[j, k]
                if abs(dy) < hw and dx > 0 and gap > 0 and closing > 0:
                    min_ttc[i, j] = min(min_ttc[i, j], gap / closing)
                    res["ttc_violation"][i] |= gap / closing < ttc_thr
                    res["drac_exceedance"][i] |= closing ** 2 / (2 * gap) > drac_thr
    return res, min_ttc


def test_pruned_vectorised_equals_unpruned_definition():
    rng = np.random.default_rng(5)
    n = 14
    lane = rng.integers(0, 3, n)
    v = rng.uniform(15, 30, n)[:, None] + np.cumsum(rng.normal(0, 0.3, (n, 20)), 1)
    x = rng.uniform(0, 80, n)[:, None] + np.cumsum(v, 1) * DT
    y = lane[:, None] * 3.6 + np.cumsum(rng.normal(0, 0.15, (n, 20)), 1)
    traj = np.stack([x, y], -1)
    length, width = rng.uniform(4, 12, n), rng.uniform(1.6, 2.5, n)
    ev = ssm_events(traj, length, width, dt=DT)
    ref, ref_ttc = _dense_reference(traj, length, width)
    for k, r in ref.items():
        assert np.array_equal(getattr(ev, k), r), k
    assert np.allclose(ev.min_ttc, ref_ttc)
    assert ref["ttc_violation"].any() or np.isfinite(ref_ttc).any()      # the case is not empty


def test_speed_is_exact_on_constant_acceleration():
    # a least-squares line through a symmetric window of a parabola has the parabola's slope at the centre
    t = np.arange(40) * DT
    x = (5.0 + 20.0 * t - 0.5 * 3.0 * t * t)[None]
    v, ok = longitudinal_speed(x, np.ones_like(x, bool), DT)
    m = SPEED_HALF_WINDOW
    assert ok.all()
    assert np.allclose(v[0, m:-m], (20.0 - 3.0 * t)[m:-m], atol=1e-9)
    fd, _ = longitudinal_speed(x, np.ones_like(x, bool), DT, half_window=0)
    assert np.allclose(fd[0, 1:], (20.0 - 3.0 * (t - DT / 2))[1:])     # backward differences lag half a step


def test_step_jitter_of_a_prediction_is_not_a_conflict():
    # Same speed, 3 m bumper gap: no conflict. ±0.1 m of step-to-step noise on the follower (what a model
    # regressing each step gives) makes finite-difference closing speeds of ~2 m/s, i.e. TTC < 1.5 s; the
    # windowed speed does not.
    rng = np.random.default_rng(3)
    traj, length, width = _pair(0.0, 25.0, 7.0, 25.0)
    noisy = traj.copy()
    noisy[0, :, 0] += rng.normal(0.0, 0.1, 50)
    assert not ssm_events(traj, length, width, dt=DT).ttc_violation.any()
    assert ssm_events(noisy, length, width, dt=DT, speed_half_window=0).ttc_violation[0]
    assert not ssm_events(noisy, length, width, dt=DT).ttc_violation.any()


def test_rows_restricts_targets_without_changing_their_results():
    traj, length, width = _pair(0.0, 30.0, 24.0, 20.0)
    full = ssm_events(traj, length, width, dt=DT)
    only_lead = ssm_events(traj, length, width, dt=DT, rows=np.array([False, True]))
    assert only_lead.collision_bbox.tolist() == [False, True]
    assert only_lead.first_step["collision_bbox"][1] == full.first_step["collision_bbox"][1]


def test_many_pairs_vectorised_and_pairs_listing():
    rng = np.random.default_rng(0)
    n = 40
    traj = np.cumsum(rng.normal(0, 1, (n, 50, 2)), axis=1) + rng.uniform(0, 100, (n, 1, 2))
    ev = ssm_events(traj, np.full(n, 4.5), np.full(n, 1.8))
    assert ev.min_ttc.shape == (n, n) and ev.collision_bbox.shape == (n,)
    assert np.isinf(np.diag(ev.min_ttc)).all()
    for p in ev.pairs()[:20]:
        assert p["i"] != p["j"]


def test_bad_shape_is_clear_error():
    with pytest.raises(ValueError, match=r"\[N, T, 2\]"):
        ssm_events(np.zeros((3, 5)), np.ones(3), np.ones(3))


def test_equal_speeds_have_no_ttc_at_any_speed_or_place():
    # the line fit's round-off made a "closing" of ~1e-11 m/s out of two equal speeds: TTC 3.6e12 s, not none
    for v in (10.0, 25.3, 27.7):
        for x0 in (0.0, 300.0, 1000.0):
            for steps in (50, 600):
                traj, length, width = _pair(x0, v, x0 + 20.0, v, steps=steps)
                ev = ssm_events(traj, length, width, dt=DT)
                assert np.isinf(ev.min_ttc).all() and (ev.max_drac == 0).all() and ev.pairs() == [], (v, x0, steps)


def test_no_vehicles_or_no_steps_give_no_events():
    for n, t in ((0, 30), (0, 0), (2, 0)):
        ev = ssm_events(np.zeros((n, t, 2)), np.full(n, L), np.full(n, W), dt=DT)
        assert ev.min_ttc.shape == ev.max_drac.shape == (n, n) and np.isinf(ev.min_ttc).all()
        assert ev.ttc_violation.shape == (n,) and not ev.ttc_violation.any() and ev.pairs() == []
        assert all((f == -1).all() and f.shape == (n,) for f in ev.first_step.values())
        assert all(f.shape == (n, n) for f in ev.pair_first_step.values())


def test_non_finite_position_at_a_present_step_is_a_clear_error():
    traj, length, width = _pair(0.0, 20.0, 30.0, 10.0)
    traj[1, 10:] = np.nan                        # the leader's positions after it left
    present = np.ones((2, 50), bool)
    present[1, 10:] = False
    masked = ssm_events(traj, length, width, present, dt=DT)
    assert math.isclose(masked.min_ttc[0, 1], 1.6, rel_tol=1e-9)    # steps 0-9 still count: gap 16 m at step 9
    with pytest.raises(ValueError, match=r"traj has a non-finite position at 40 present step\(s\), first "
                                         r"vehicle row 1 step 10"):
        ssm_events(traj, length, width, dt=DT)   # was: the pair dropped from every SSM, silently
    with pytest.raises(ValueError, match=r"start has a non-finite position at vehicle row 0"):
        ssm_events(traj[:, :10], length, width, dt=DT, start=np.array([[np.nan, 0.0], [29.0, 0.0]]))


def test_edge_values_follow_the_definition():
    # one step, speeds from ``start``: bumper gap 15 m closing 10 m/s → TTC exactly 1.5 s: not a violation ("<")
    traj, length, width = _pair(0.0, 20.0, 20.0, 10.0, steps=1)       # centres 2 and 21 m, lengths 4 m
    back = np.array([[2.0, 0.0], [1.0, 0.0]])                          # one step's travel at 20 / 10 m/s
    ev = ssm_events(traj, length, width, dt=DT, start=traj[:, 0] - back)
    assert ev.min_ttc[0, 1] == 1.5 and not ev.ttc_violation[0]
    # overlapping boxes (gap ≤ 0) closing: a bbox collision, no TTC / DRAC (SUMO's device: TTC 0, DRAC NA)
    ev = ssm_events(*_pair(0.0, 20.0, 3.0, 10.0, steps=5), dt=DT)
    assert ev.collision_bbox[0] and np.isinf(ev.min_ttc[0, 1]) and ev.max_drac[0, 1] == 0.0
    # a 1 nm gap closing at 10 m/s: a finite, tiny TTC and a huge DRAC, without a warning
    traj, length, width = _pair(0.0, 20.0, 5.0 + 1e-9, 10.0, steps=1)   # gap 1e-9 m
    with np.errstate(all="raise"):
        ev = ssm_events(traj, length, width, dt=DT, start=traj[:, 0] - back)
    assert 0 < ev.min_ttc[0, 1] < 1e-9 and ev.max_drac[0, 1] > 1e9 and ev.drac_exceedance[0]
