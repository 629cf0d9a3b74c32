"""Incremental scoring against simulated futures: exact errors, masking and counting of departures."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from lagat.baselines import ConstantAcceleration, ConstantVelocity
from sim_bridge.conflict_prediction import (PAIR_COLUMNS, device_events, paired_f1, paired_from_pairs,
                                            precision_recall_f1, ticks_covering)
from sim_bridge.online import HistoryBuffer, OnlinePredictor
from sim_bridge.scoring import FutureScorer
from sim_bridge.ssm_agreement import device_pairs, ground_truth_pairs, ssm_agreement
from sim_bridge.ssm_device import SSMParseError, read_ssm


def _frame(ids, frame, speed):
    ids = np.asarray(ids, np.int64)
    n = len(ids)
    x = ids * 40.0 + speed[ids - 1] * frame * 0.1     # constant speed per vehicle, 40 m apart
    return {"recording": np.full(n, "r", dtype=object), "vehicle_id": ids, "frame": np.full(n, frame, np.int64),
            "t": np.full(n, frame * 0.1), "x": x, "y": 1.75 + 3.5 * (ids % 2), "v": speed[ids - 1],
            "a": np.zeros(n), "lane": 1 + ids % 2, "lane_count": np.full(n, 2), "length": np.full(n, 4.5),
            "width": np.full(n, 1.8), "is_merge_lane": np.zeros(n, bool), "leader_id": np.zeros(n, np.int64),
            "follower_id": np.zeros(n, np.int64), "leader_gap": np.zeros(n)}


def _drive(depart_at: dict[int, int], teleport_at: dict[int, int], steps: int, tick_frames: set[int],
           predictors: list | None = None, jump_at: dict[int, int] | None = None, nodes: dict | None = None):
    """Four vehicles at constant speeds; some leave (arrive) or teleport (gone from then on) at given frames, or
    teleport and stay in the frame 66 m further on (``jump_at``, as SUMO does when the next edge has room).
    ``nodes`` collects the vehicles predicted at each tick. Returns the scorer."""
    speed = np.array([10.0, 15.0, 20.0, 25.0])
    online = OnlinePredictor(predictors or [ConstantVelocity(), ConstantAcceleration()])
    scorer = FutureScorer(online.names, {n: False for n in online.names})
    buf = HistoryBuffer()
    gone: set[int] = set()
    jump_at = jump_at or {}
    for f in range(steps):
        tele = {v for v, at in {**teleport_at, **jump_at}.items() if at == f}
        gone |= {v for v, at in depart_at.items() if at == f} | (tele - jump_at.keys())
        frame = _frame([v for v in (1, 2, 3, 4) if v not in gone], f, speed)
        frame["x"] = frame["x"] + np.array([66.0 if f >= jump_at.get(v, f + 1) else 0.0 for v in frame["vehicle_id"]])
        for p in scorer.observe(frame, tele):
            scorer.score(p)
        buf.push(frame, restart=tele)
        if f in tick_frames:
            tick = online.predict(buf.windows(), f)
            assert tick is not None and not tick.failed
            scorer.add(tick, f * 0.1)
            if nodes is not None:
                nodes[f] = tick.batch.vehicle_id.tolist()
    for p in scorer.flush():
        scorer.score(p, at_end=True)
    return scorer


def test_constant_velocity_is_exact_on_constant_speed_motion() -> None:
    scorer = _drive({}, {}, steps=29 + 51, tick_frames={29})
    res = scorer.result()
    for h in ("1s", "3s", "5s"):
        assert res["cv"][h]["n"] == 4
        assert res["cv"][h]["ade"] == pytest.approx(0.0, abs=1e-4)
        assert res["ca"][h]["fde"] == pytest.approx(0.0, abs=1e-4)
        assert res["cv"][h]["masked_departed"] == 0
    assert res["cv"]["rmse_by_second"]["5s"] == pytest.approx(0.0, abs=1e-4)
    for h in ("1s", "3s", "5s"):          # straight constant-speed lines: no step-to-step noise anywhere
        assert res["cv"][h]["jitter_m"] == pytest.approx(0.0, abs=1e-4)
        assert res["cv"][h]["truth_jitter_m"] == pytest.approx(0.0, abs=1e-9)


def test_departed_and_teleported_vehicles_are_masked_and_counted_per_horizon() -> None:
    # tick at frame 29 (t); vehicle 2 arrives after 2 s of future, vehicle 3 teleports after 4 s
    scorer = _drive({2: 29 + 21}, {3: 29 + 41}, steps=29 + 51, tick_frames={29})
    res = scorer.result()["cv"]
    assert [res[h]["n"] for h in ("1s", "3s", "5s")] == [4, 3, 2]
    assert [res[h]["masked_departed"] for h in ("1s", "3s", "5s")] == [0, 1, 1]
    assert [res[h]["masked_teleported"] for h in ("1s", "3s", "5s")] == [0, 0, 1]
    assert res["5s"]["unresolved_at_end"] == 0
    # RMSE at each second counts the vehicles still present at that step
    assert scorer.result()["cv"]["rmse_n_by_second"] == {"1s": 4, "2s": 4, "3s": 3, "4s": 3, "5s": 2}


def test_a_teleport_that_stays_in_the_frame_ends_the_future_and_restarts_the_history() -> None:
    # vehicle 3 teleports 2 s into the tick's future and reappears 66 m on in the same step (no gap)
    nodes: dict[int, list[int]] = {}
    scorer = _drive({}, {}, steps=29 + 51, tick_frames={29, 78, 79}, jump_at={3: 50},
                    nodes=nodes)
    res = scorer.result()["cv"]
    assert [res[h]["masked_teleported"] for h in ("1s", "3s", "5s")] == [0, 1, 1]
    assert [res[h]["n"] for h in ("1s", "3s", "5s")] == [4, 3, 3]
    assert res["5s"]["ade"] == pytest.approx(0.0, abs=1e-4)          # the jump is never scored as motion
    # its history starts again with the frame of the jump (50): a node again once it holds 30 frames (79)
    assert nodes[29] == [1, 2, 3, 4] and nodes[78] == [1, 2, 4] and nodes[79] == [1, 2, 3, 4]


def test_end_of_run_futures_are_counted_as_unresolved_not_dropped() -> None:
    scorer = _drive({}, {}, steps=29 + 31, tick_frames={29, 39})   # second tick sees only 2 s of future
    res = scorer.result()["cv"]
    assert res["1s"]["n"] == 8 and res["3s"]["n"] == 4 and res["5s"]["n"] == 0
    assert [res[h]["unresolved_at_end"] for h in ("1s", "3s", "5s")] == [0, 4, 8]


def test_pending_ticks_are_bounded_by_the_horizon() -> None:
    speed = np.array([10.0, 15.0, 20.0, 25.0])
    online = OnlinePredictor([ConstantVelocity()])
    scorer = FutureScorer(online.names, {})
    buf = HistoryBuffer()
    peak = 0
    for f in range(200):
        frame = _frame([1, 2, 3, 4], f, speed)
        for p in scorer.observe(frame):
            scorer.score(p)
        buf.push(frame)
        tick = online.predict(buf.windows(), f)
        if tick is not None:
            scorer.add(tick, f * 0.1)
        peak = max(peak, len(scorer.pending))
    assert peak == 50          # ticks t-49..t: a tick is popped by the frame that completes its 5 s
    assert scorer.ticks_scored == 200 - 29 - 50


def test_device_rows_of_one_encounter_are_merged() -> None:
    c = pd.DataFrame({"ego_id": [1, 2, 3, 1], "foe_id": [2, 1, 4, 2], "begin": [10.0, 10.1, 20.0, 40.0],
                      "end": [15.0, 14.0, 25.0, 45.0],
                      "min_ttc": [1.2, 1.2, 3.0, 2.0], "min_ttc_time": [12.0, 12.1, 21.0, 41.0],
                      "max_drac": [2.0, 2.1, 1.0, 4.0], "max_drac_time": [12.0, 12.0, 21.0, 42.0]})
    ev = device_events(c, 1.5, 3.4)
    # both sides of the first encounter merge (begins differ by a step); 3-4 breaches neither threshold;
    # the later 1-2 encounter is a second conflict, dated by its DRAC (its TTC stayed above 1.5 s)
    assert ev[["a", "b"]].values.tolist() == [[1, 2], [1, 2]]
    assert ev["time"].tolist() == [12.0, 42.0] and ev["measure"].tolist() == ["ttc", "drac"]
    assert [i.tolist() for i in ev["instants"]] == [[12.0], [42.0]]   # no per-step output: the first extreme


def test_device_rows_without_a_ttc_or_drac_breach_are_no_events() -> None:
    """PET-only encounters (TTC and DRAC within their thresholds) and rows of unknown vehicles (id 0)."""
    c = pd.DataFrame({"ego_id": [1, 0], "foe_id": [2, 3], "begin": [10.0, 20.0], "end": [15.0, 25.0],
                      "min_ttc": [np.nan, 1.0], "min_ttc_time": [np.nan, 21.0],
                      "max_drac": [0.5, 4.0], "max_drac_time": [12.0, 21.0]})
    steps = pd.DataFrame({"conflict": [0, 1], "time": [12.0, 21.0], "ttc": [np.nan, 1.0], "drac": [0.5, 4.0]})
    for s in (None, steps):
        ev = device_events(c, 1.5, 3.4, s)
        assert len(ev) == 0 and list(ev.columns) == list(device_events(c.iloc[:0], 1.5, 3.4).columns)


def test_device_conflicts_are_dated_by_their_breach_steps() -> None:
    c = pd.DataFrame({"ego_id": [1, 2, 3], "foe_id": [2, 1, 4], "begin": [10.0, 10.1, 20.0],
                      "end": [15.0, 14.0, 25.0], "min_ttc": [1.2, 1.2, 1.0], "min_ttc_time": [12.0, 12.1, 21.0],
                      "max_drac": [2.0, 2.1, np.nan], "max_drac_time": [12.0, 12.0, np.nan]})
    steps = pd.DataFrame({"conflict": [0, 0, 0, 0, 1, 1, 1, 2],          # rows of c
                          "time": [11.0, 11.1, 11.2, 12.0, 11.1, 11.2, 11.3, 30.0],
                          "ttc": [1.6, 1.4, 1.3, 1.2, 1.45, 1.3, 1.7, np.nan],
                          "drac": [np.nan, 1.0, 1.0, 2.0, 1.0, 1.0, 3.5, np.nan]})
    ev = device_events(c, 1.5, 3.4, steps)
    # the two sides' breach steps are united (11.3 by DRAC alone); onset 11.1 s, not the 12.0 s extreme; the
    # 3-4 conflict has no step in breach among those logged, so its extreme stands in
    assert [i.tolist() for i in ev["instants"]] == [[11.1, 11.2, 11.3, 12.0], [21.0]]
    assert ev["time"].tolist() == [11.1, 21.0] and ev["extreme_time"].tolist() == [12.0, 21.0]
    ticks = np.arange(8.0, 14.0, 1.0)
    # 1 s: 11 s covers (11, 12] (11.1 … 12.0); 10 s covers (10, 11] — no breach step there; 12 s covers none
    assert ticks_covering(ticks, ev["instants"].iloc[0], 1.0).tolist() == [3]
    assert ticks_covering(ticks, ev["instants"].iloc[0], 3.0).tolist() == [1, 2, 3]


def test_breaches_of_one_encounter_more_than_a_second_apart_are_two_conflicts() -> None:
    """On a congesting site one encounter can hold breaches a minute apart: each is a conflict of its own, so a
    predictor that flags only the later one has a lead to that one's onset, not one of minus a minute."""
    c = pd.DataFrame({"ego_id": [1], "foe_id": [2], "begin": [10.0], "end": [90.0], "min_ttc": [1.0],
                      "min_ttc_time": [80.2], "max_drac": [1.0], "max_drac_time": [80.0]})
    steps = pd.DataFrame({"conflict": 0, "time": [11.0, 11.1, 11.9, 80.0, 80.1, 80.2],
                          "ttc": [1.4, 1.3, 1.4, 1.2, 1.1, 1.0], "drac": np.nan})
    ev = device_events(c, 1.5, 3.4, steps)
    assert ev["time"].tolist() == [11.0, 80.0] and ev["encounter"].tolist() == [0, 0]   # 11.1 → 11.9: one episode
    assert [len(i) for i in ev["instants"]] == [3, 3]
    assert device_events(c, 1.5, 3.4, steps, episode_gap_s=100.0)["time"].tolist() == [11.0]


_SSM_XML = """<SSMLog>
    <conflict begin="10.00" end="10.20" ego="f" foe="l">
        <timeSpan values="10.00 10.10 10.20"/>
        <TTCSpan values="NA 1.40 1.30"/>
        <minTTC time="10.20" position="5.0,1.0" type="2" value="1.30" speed="3.0"/>
        <DRACSpan values="NA 2.00 {drac}"/>
        <maxDRAC time="10.20" position="5.0,1.0" type="2" value="2.10" speed="3.0"/>
        <PET time="NA" position="NA" type="NA" value="NA" speed="NA"/>
    </conflict>
"""


def test_the_device_xml_gives_conflicts_and_their_steps_on_the_frames_clock(tmp_path) -> None:
    path = tmp_path / "ssm.xml"
    path.write_text(_SSM_XML.format(drac="2.10"))       # unterminated root: an interrupted run
    conflicts, steps = read_ssm(path, {"f": 1, "l": 2}, clock_offset=0.1)
    assert conflicts[["ego_id", "foe_id"]].values.tolist() == [[1, 2]]
    assert conflicts[["min_ttc", "min_ttc_time"]].values.tolist() == [pytest.approx([1.3, 10.3])]
    assert steps["time"].tolist() == pytest.approx([10.1, 10.2, 10.3]) and steps["conflict"].tolist() == [0, 0, 0]
    assert np.isnan(steps["ttc"].iloc[0]) and steps["drac"].iloc[2] == 2.1
    path.write_text(_SSM_XML.format(drac=""))            # one value short
    with pytest.raises(SSMParseError, match=r"ssm\.xml: bad <conflict ego='f' foe='l' begin='10.00'>: DRACSpan has 2"):
        read_ssm(path)


def test_a_device_conflict_begun_at_the_last_warm_up_step_is_not_in_the_window(tmp_path) -> None:
    """Warm-up 10 s: the frames measured start at 10.1 s. A conflict SUMO stamps 9.90 (state at 10.0 s, the
    warm-up's last step) began in the warm-up; one stamped 10.00 (first measured frame, 10.1 s) is in the window."""
    path = tmp_path / "ssm.xml"
    path.write_text(_SSM_XML.format(drac="2.10") + _SSM_XML.format(drac="2.10").replace(
        'begin="10.00"', 'begin="9.90"').replace("<SSMLog>", ""))
    conflicts, _ = read_ssm(path, {"f": 1, "l": 2}, window_start=10.0, clock_offset=0.1)
    assert conflicts["begin"].tolist() == pytest.approx([10.1, 10.0])
    assert conflicts["in_window"].tolist() == [True, False]
    assert read_ssm(path, window_start=10.0).conflicts["in_window"].tolist() == [True, False]   # SUMO's own clock


def test_a_drac_only_device_conflict_is_dated_and_typed_by_its_max_drac(tmp_path) -> None:
    """TTC never below 1.5 s but DRAC above 3.4 m/s²: the conflict's instant and encounter type are those of its
    max DRAC element (here a merge), not of its min TTC element (a follow)."""
    path = tmp_path / "ssm.xml"
    path.write_text(_SSM_XML.replace('value="1.30"', 'value="2.50"').replace('TTCSpan values="NA 1.40 1.30"',
                                                                             'TTCSpan values="NA 2.60 2.50"')
                    .replace('<maxDRAC time="10.20" position="5.0,1.0" type="2" value="2.10"',
                             '<maxDRAC time="10.10" position="5.0,1.0" type="6" value="3.90"').format(drac="3.90"))
    conflicts, _ = read_ssm(path, {"f": 1, "l": 2}, clock_offset=0.1)
    assert conflicts[["min_ttc_type", "max_drac_type"]].values.tolist() == [[2.0, 6.0]]
    d = device_pairs(conflicts, pd.DataFrame())
    assert d[["time", "type_cls", "cls"]].values.tolist() == [[pytest.approx(10.2), "merging", "lateral_merge"]]


def test_a_pair_logged_twice_takes_type_and_lanes_from_its_earliest_conflict() -> None:
    """A follow in one lane at 10 s, then a merge (the pair's lowest TTC) at 50 s: classed by the first, as
    ground_truth_pairs classes our pairs by their first breach (the type had come from the lowest-TTC row,
    the lanes from the earliest, mixing the two)."""
    conflicts = pd.DataFrame({"ego_id": [1, 1], "foe_id": [2, 2], "min_ttc": [1.4, 0.6],
                              "min_ttc_time": [10.0, 50.0], "min_ttc_type": [2.0, 6.0], "max_drac": [1.0, 1.0],
                              "max_drac_time": [10.0, 50.0], "max_drac_type": [2.0, 6.0]})
    traj = pd.DataFrame({"vehicle_id": [1, 2, 1, 2], "frame": [100, 100, 500, 500], "t": [10.0, 10.0, 50.0, 50.0],
                         "lane": [1, 1, 1, 2]})
    d = device_pairs(conflicts, traj)
    assert d[["min_ttc", "time", "type_cls", "lane_a", "lane_b", "cls"]].values.tolist() == [
        [0.6, 10.0, "following", 1, 1, "car_following"]]


def test_a_device_conflict_counts_for_the_ticks_whose_predicted_steps_cover_it() -> None:
    ticks = np.arange(10.0, 20.0, 1.0)                     # scored once a second
    assert ticks_covering(ticks, [13.0], 1.0).tolist() == [2]    # 12 s: its step 10 is 13.0; not 13 s (observed)
    assert ticks_covering(ticks, [13.4], 1.0).tolist() == [3]
    assert ticks_covering(ticks, [13.0], 3.0).tolist() == [0, 1, 2]
    assert ticks_covering(ticks, [10.0], 5.0).tolist() == []     # before the first tick's first predicted step
    assert ticks_covering(ticks, [12.5, 15.0], 1.0).tolist() == [2, 4]


def test_f1_is_zero_for_a_predictor_that_flags_nothing_while_the_device_logs_conflicts() -> None:
    assert precision_recall_f1(0, 0, 5) == (None, 0.0, 0.0)    # as paired_f1 computes it: 2·TP / (2·TP+FP+FN)
    assert precision_recall_f1(0, 3, 0) == (0.0, None, 0.0)
    assert precision_recall_f1(0, 0, 0) == (None, None, None)
    assert precision_recall_f1(2, 2, 2) == (0.5, 0.5, 0.5)


def test_paired_f1_is_exact_for_identical_and_dominated_predictors() -> None:
    rng = np.random.default_rng(1)
    ref = rng.integers(0, 4, (60, 3)).astype(float)          # TP, FP, FN instances per vehicle pair
    worse = ref.copy()
    worse[:, 1] += 1                                         # one more false alarm on every pair
    pairs = np.c_[np.arange(60), 100 + np.arange(60)]
    res = paired_f1({"a": ref, "same": ref.copy(), "worse": worse}, pairs, "a", n_boot=400)
    assert res["pairs"] == 60 and res["vehicles"] == 120
    same, w = res["versus"]["same"], res["versus"]["worse"]
    assert same["diff"] == 0.0 and same["diff_ci"] == [0.0, 0.0] and same["p_higher"] == 0.5   # ties count half

    def f1(c):
        return 2 * c[:, 0].sum() / (2 * c[:, 0].sum() + c[:, 1].sum() + c[:, 2].sum())
    assert w["diff"] == pytest.approx(f1(ref) - f1(worse))
    assert w["diff_ci"][0] > 0 and w["p_higher"] == 1.0      # better in every resample
    assert paired_f1({"a": ref[:0], "b": ref[:0]}, pairs[:0], "a") == {"pairs": 0, "vehicles": 0, "versus": {}}


def test_paired_f1_resamples_vehicles_so_pairs_sharing_one_move_together() -> None:
    """20 of 60 pairs share one vehicle, and only on those is ``a`` better: resampling vehicles draws that
    vehicle 0, 1, 2… times, so the interval is wider than if the 20 pairs were independent and reaches 0."""
    rng = np.random.default_rng(3)
    same = rng.integers(0, 3, (40, 3)).astype(float)
    a = np.r_[np.tile([1.0, 0, 0], (20, 1)), same]            # the hub's pairs: a true positive for a
    b = np.r_[np.tile([0.0, 0, 1], (20, 1)), same]            # ... and a miss for b
    hub = np.c_[np.zeros(20, int), 1 + np.arange(20)]
    rest = np.c_[100 + np.arange(40), 200 + np.arange(40)]
    shared = paired_f1({"a": a, "b": b}, np.r_[hub, rest], "a", n_boot=1000)
    apart = paired_f1({"a": a, "b": b}, np.r_[np.c_[300 + np.arange(20), hub[:, 1]], rest], "a", n_boot=1000)
    d = shared["versus"]["b"]["diff"]
    assert d == apart["versus"]["b"]["diff"] > 0 and shared["vehicles"] == apart["vehicles"] - 19

    def width(r):
        lo, hi = r["versus"]["b"]["diff_ci"]
        return hi - lo
    assert width(shared) > 1.5 * width(apart)
    assert shared["versus"]["b"]["diff_ci"][0] <= 0 < apart["versus"]["b"]["diff_ci"][0]



class _Alternating(ConstantVelocity):
    """CV plus ±5 cm alternating along x: known step-to-step noise."""
    name = "alt"

    def predict(self, batch):
        out = super().predict(batch)
        for t, p in out.items():
            p[..., 0] += 0.05 * (-1.0) ** torch.arange(t)
        return out


def test_jitter_is_the_mean_second_difference_on_the_scored_samples() -> None:
    scorer = _drive({2: 29 + 21}, {}, steps=29 + 51, tick_frames={29}, predictors=[_Alternating()])
    res = scorer.result()["alt"]
    for h, t in (("1s", 10), ("5s", 50)):
        pts = np.concatenate([[0.0], 0.05 * (-1.0) ** np.arange(t)])      # displacement 0 at t, then the steps
        want = np.abs(pts[2:] - 2 * pts[1:-1] + pts[:-2]).mean()          # CV's straight line adds nothing
        assert res[h]["n"] == (4 if h == "1s" else 3)                      # vehicle 2 left after 2 s
        assert res[h]["jitter_m"] == pytest.approx(want, abs=1e-5)
        assert res[h]["truth_jitter_m"] == pytest.approx(0.0, abs=1e-9)


def test_a_paired_f1_comparison_does_not_depend_on_the_predictors_run_beside() -> None:
    """``c`` alone flags pairs of vehicles 50-89: they must not enter ``a`` vs ``b`` (their vehicles would be
    resampled too and shift its interval)."""
    rng = np.random.default_rng(2)
    rows = [(p, i, 100 + i, *rng.integers(0, 3, 3)) for p in ("a", "b") for i in range(40)]
    rows += [("c", 50 + i, 150 + i, 0, 2, 0) for i in range(40)]
    table = pd.DataFrame([("5s", *r) for r in rows], columns=list(PAIR_COLUMNS))
    three, two = paired_from_pairs(table, ["a", "b", "c"]), paired_from_pairs(table, ["a", "b"])
    assert three["versus"]["b"] == two["versus"]["b"] and two["versus"]["b"]["vehicles"] == 80
    assert three["versus"]["c"]["pairs"] == 80


def test_a_vehicle_put_back_further_on_by_a_teleport_makes_no_conflict_of_our_ssm() -> None:
    """Vehicle 1 jumps 66 m forward at frame 150 without a gap (SUMO re-inserted it within the step) and is
    never closer than 84 m to vehicle 2 ahead: a speed fitted across the jump read ~660 m/s and a severe TTC
    breach; with the teleport frame given, the track is split there and no pair is found."""
    frames = np.arange(100, 300)
    x1 = 20.0 * (frames - 100) * 0.1 + np.where(frames >= 150, 66.0, 0.0)
    x2 = 250.0 + 20.0 * (frames - 100) * 0.1
    traj = pd.DataFrame({"recording": "r", "vehicle_id": np.repeat([1, 2], len(frames)),
                         "frame": np.tile(frames, 2), "t": np.tile(frames * 0.1, 2), "x": np.r_[x1, x2],
                         "y": 1.75, "lane": 1, "length": 4.5, "width": 1.8})
    assert np.min(x2 - x1) > 80
    assert len(ground_truth_pairs(traj)) == 1                  # the artefact, without the teleport record
    sec, ours, _ = ssm_agreement(traj, pd.DataFrame(), breaks={1: [150]})
    assert len(ours) == 0 and sec["tracks_broken_at_teleports"] == 1


def test_our_ssm_on_a_two_way_run_holds_no_copy_of_its_recordings() -> None:
    """``ground_truth_pairs`` cut its 10 s windows from a copy of each recording's rows (``groupby``): with the
    table, the memory peak at the end of a long two-way run (900 s of sqm_w1: 1.7 × the table's numeric columns
    traced); the windows now take their rows by position. 5 vehicles each way for 1,000 s, 100,000 rows."""
    import tracemalloc
    frames = np.repeat(np.arange(10_000), 10)
    vid = np.tile(np.arange(1, 11), 10_000)
    traj = pd.DataFrame({"recording": np.where(vid <= 5, "seed1_eb", "seed1_wb"), "vehicle_id": vid,
                         "frame": frames, "t": frames * 0.1, "x": 40.0 * vid + 2.0 * frames, "y": 1.75, "lane": 1,
                         "length": 4.5, "width": 1.8})
    table = traj.drop(columns="recording").memory_usage(index=False).sum()
    tracemalloc.start()
    try:
        pairs = ground_truth_pairs(traj)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(pairs) == 0                     # 40 m apart at the same speed
    assert peak < 0.75 * table, f"{peak / table:.2f} x the table"     # was 1.7 x, now 0.4 x


def test_frame_ring_gather_reads_only_the_asked_vehicles():
    """A long run inserts ever more vehicles, so the dense ring grows with the largest id; resolving a tick
    must copy only its vehicles' cells, not every id's column (that made each step slower over hours: 120 ms
    a tick at 131,072 ids). Its result: the frames written, oldest first."""
    import tracemalloc

    from sim_bridge.scoring import FrameRing
    ring = FrameRing(capacity=40_000)                  # ~40,000 vehicles inserted: a few hours on sqm_w1
    ids = np.array([39_990, 5, 39_999, 17], np.int64)
    for k in range(60):
        ring.write({"vehicle_id": ids, "x": ids + 0.5 * k, "y": np.full(len(ids), float(k))},
                   teleported={17} if k == 40 else frozenset())
    first = ring.count - 50
    tracemalloc.start()
    try:
        xy, present, tele = ring.gather(ids, first, 50)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200_000, f"gather allocated {peak} bytes for 4 vehicles × 50 frames"
    k = np.arange(first, first + 50)
    np.testing.assert_array_equal(xy[..., 0], ids[:, None] + 0.5 * k[None, :])
    np.testing.assert_array_equal(xy[..., 1], np.broadcast_to(k.astype(float), (4, 50)))
    assert present.shape == (4, 50) and present.all()
    assert tele.shape == (4, 50) and np.array_equal(np.flatnonzero(tele[3]), [40 - first]) and tele.sum() == 1
