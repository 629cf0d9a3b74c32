"""The closed loop end to end on real SUMO runs: keys, determinism, a known conflict, user networks, faults."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from lagat.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from lagat.baselines import ConstantVelocity
from lagat.model import LAGAT, ModelConfig
from sim_bridge import run_folder as rf
from sim_bridge.closed_loop import ClosedLoopConfig, ClosedLoopObserver, time_space_predictors
from sim_bridge.online import load_predictors, resolve_predictors
from sim_bridge.pool import PoolError, load_run, pool
from sim_bridge.predict_worker import PredictionWorker, resolve_pipeline, usable_cores
from sim_bridge.run import main, run
from sim_bridge.scenario import SumoSettings, load_scenario, user_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from loop_nets import (build_lane_drop_net, build_single_lane_net, write_blocked_routes,  # noqa: E402
                       write_flow_routes, write_rear_end_routes)
from processes import output_until_bar_at, read_rest  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
ALL = ("lagat", "nolane", "lstm", "cv", "ca")


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory) -> Path:
    """Untrained, real LA-GAT and ablation checkpoints (a trained one is not needed for keys / identity)."""
    torch.manual_seed(1)
    folder = tmp_path_factory.mktemp("ckpt")
    for kind in ("lagat", "nolane", "lstm"):
        save_checkpoint(folder / f"{kind}_finetuned.pt", LAGAT(ModelConfig(kind=kind)), r_max=30.0)
    return folder


@pytest.fixture(scope="module")
def w2_run(tmp_path_factory, ckpt_dir) -> Path:
    out = tmp_path_factory.mktemp("w2")
    rc = main(["--scenario", "sqm_w2", "--duration", "15", "--warmup", "30", "--seed", "2", "--out", str(out),
               "--checkpoint", str(ckpt_dir / "lagat_finetuned.pt"), "--no-progress", "--conflict-every", "5"])
    assert rc == 0
    return out


def test_short_sqm_w2_closed_loop_writes_every_new_key(w2_run: Path, ckpt_dir: Path) -> None:
    m = json.loads((w2_run / rf.METRICS_JSON).read_text())
    assert m["partial"] is False and "observer_errors" not in m
    assert set(m["prediction"]) == set(ALL)      # default: every checkpoint beside the reference + cv, ca
    n = None
    for name in ALL:
        sec = m["prediction"][name]
        for h in ("1s", "3s", "5s"):
            assert {"ade", "fde", "rmse", "n", "masked_departed", "masked_teleported"} <= set(sec[h])
        assert set(sec["rmse_by_second"]) == {"1s", "2s", "3s", "4s", "5s"}
        counts = [sec[h]["n"] for h in ("1s", "3s", "5s")]
        assert n is None or counts == n          # the same samples for every predictor
        n = counts
    assert n[0] > n[1] > n[2] > 0
    assert m["prediction"]["cv"]["1s"]["ade"] < m["prediction"]["cv"]["5s"]["ade"]
    # jitter on the same samples: CV's straight lines ~0 (float32), the simulated futures' small but > 0, the
    # same for every predictor; an untrained network's means are noisy
    truth = {m["prediction"][name]["5s"]["truth_jitter_m"] for name in ALL}
    assert len(truth) == 1 and 0.0 < truth.pop() < 0.1
    assert m["prediction"]["cv"]["5s"]["jitter_m"] < 1e-3 < m["prediction"]["lagat"]["5s"]["jitter_m"]
    md = (w2_run / rf.SUMMARY_MD).read_text()
    assert "jitter 1s / 5s (m)" in md and "| ADE 1s (m) | FDE 1s (m) |" in md and "RMSE 1/2/3/4/5 s (m)" in md   # units
    paired = m["prediction_paired"]["5s"]["ade"]             # the first predictor against each other one
    ref = paired["reference"]
    assert paired["n"] == n[2] and set(paired["versus"]) == set(ALL) - {ref}
    for name, v in paired["versus"].items():
        assert v["diff"] == pytest.approx(m["prediction"][ref]["5s"]["ade"] - m["prediction"][name]["5s"]["ade"],
                                          abs=1e-5)           # float32 batch sums vs float64 vehicle sums
        assert v["diff_ci"][0] <= v["diff"] <= v["diff_ci"][1]
    assert 1 < paired["clusters"] < n[2]                      # resampled by vehicle, not by sample
    cl = m["closed_loop"]
    assert cl["predict_every_steps"] == 1 and cl["ticks"] > 100 and cl["ticks_failed"] == 0
    # the benchmark's span: the measured steps with their predictions, inside the run's wall, without its warm-up
    assert sum(cl["observer_step_ms"].values()) > 0 and 0 < cl["measured_wall_s"] < m["sim"]["wall_s"]
    assert cl["measured_wall_s"] >= cl["observer_wall_s"] and cl["measured_cpu_s"] > 0
    ag = m["ssm_agreement"]
    assert {"jaccard_all", "car_following", "lateral_merge", "pairs_ours", "pairs_device"} <= set(ag)
    cp = m["conflict_prediction"]
    for name in (*ALL, "ground_truth"):
        assert {"precision", "recall", "f1", "median_lead_s", "tp", "fp", "fn"} <= set(cp[name]["3s"])
    pf = cp["paired_f1"]
    assert pf["reference"] == ALL[0] and set(pf["horizons"]) == {"1s", "3s", "5s"}
    for h, sec in pf["horizons"].items():            # the whole-sample difference is the table's
        assert set(sec["versus"]) == set(ALL[1:])
        for name, v in sec["versus"].items():
            f_ref, f_other = cp[ALL[0]][h]["f1"], cp[name][h]["f1"]
            if v["diff"] is not None and f_ref is not None and f_other is not None:
                assert v["diff"] == pytest.approx(f_ref - f_other)
    for f in ("prediction_by_horizon.png", "conflict_pr_by_horizon.png", "conflict_leads.png", "ssm_pairs_ours.csv",
              "ssm_pairs_device.csv"):
        assert (w2_run / f).is_file(), f
    assert list(w2_run.glob("time_space_lane*.png"))
    prov = json.loads((w2_run / rf.PROVENANCE_JSON).read_text())
    ck = prov["inputs"]["checkpoint.lagat"]
    assert ck["sha256"] == hashlib.sha256((ckpt_dir / "lagat_finetuned.pt").read_bytes()).hexdigest()
    assert prov["inputs"]["checkpoint.cv"] is None and prov["inputs"]["checkpoint.lstm"]["bytes"] > 0
    assert "--checkpoint" in prov["command"] and prov["seed"] == 2
    md = (w2_run / rf.SUMMARY_MD).read_text()
    for title in ("## Prediction vs simulated futures", "## Our SSM on the simulated ground truth",
                  "## Predicted conflicts vs the SSM device", "Paired differences on the same samples",
                  "Paired F1 differences"):
        assert title in md
    in_scope = [cp[ALL[0]][h]["device_conflicts_in_scope"] for h in ("1s", "3s", "5s")]
    assert f"of which in scope (covered by a scored tick, both vehicles in its scene) at 1 / 3 / 5 s: " \
           f"{in_scope[0]} / {in_scope[1]} / {in_scope[2]};" in md       # recall's denominator, beside the count


# "process" is slow (a third worker-process run of w2_run's 45 s): test_ticks_shared_between_worker_and_main_process_
# give_the_same_numbers[process] gives w2_run's numbers with ticks in a worker process, "off" here that the CLI's
# --pipeline reaches the loop, test_auto_pipeline_needs_two_cores_and_a_model that a named mode is taken as given
@pytest.mark.parametrize("mode", ["off", pytest.param("process", marks=pytest.mark.slow)])
def test_same_seed_gives_the_same_numbers_with_or_without_the_pipeline(w2_run: Path, ckpt_dir: Path,
                                                                        tmp_path: Path, mode: str) -> None:
    rc = main(["--scenario", "sqm_w2", "--duration", "15", "--warmup", "30", "--seed", "2", "--out", str(tmp_path),
               "--checkpoint", str(ckpt_dir / "lagat_finetuned.pt"), "--no-progress", "--conflict-every", "5",
               "--no-plots", "--pipeline", mode])
    assert rc == 0
    a = json.loads((w2_run / rf.METRICS_JSON).read_text())
    b = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    assert a["prediction"] == b["prediction"]
    assert a["conflict_prediction"] == b["conflict_prediction"]
    assert a["ssm_agreement"]["pairs_ours"] == b["ssm_agreement"]["pairs_ours"]
    auto = "process" if usable_cores() >= 2 else None     # w2_run is the CLI default, auto
    assert a["closed_loop"]["pipeline"] == auto and b["closed_loop"]["pipeline"] == (None if mode == "off" else mode)
    for m in (a, b):      # the ticks predicted here while the worker started: a count with a worker, else None
        before = m["closed_loop"]["ticks_before_worker_ready"]
        assert before is None if m["closed_loop"]["pipeline"] is None else 0 <= before <= m["closed_loop"]["ticks"]


class _WaitForWorker:
    """An observer after the closed loop's: waits at the first step until the loop's worker has started (a
    short run would end before), then, with ``kill_after``, kills the worker process (as an OOM kill would)
    once it has taken that many ticks."""

    def __init__(self, loop: ClosedLoopObserver, kill_after: int | None = None) -> None:
        self.loop, self.kill_after, self.killed_at = loop, kill_after, None

    def on_start(self, meta) -> None:
        pass

    def on_step(self, frame, step: int) -> None:
        worker = self.loop.pipeline.worker
        while worker is not None and not worker.ready:
            worker.poll()
            time.sleep(0.02)
        if self.kill_after is not None and self.killed_at is None and self.loop.pipeline.in_worker >= self.kill_after:
            self.killed_at = step
            worker.process.kill()
            worker.process.join()

    def on_end(self) -> dict:
        return {}


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_ticks_shared_between_worker_and_main_process_give_the_same_numbers(w2_run: Path, ckpt_dir: Path,
                                                                              tmp_path: Path, mode: str) -> None:
    """The worker takes the ticks it has room for, the main process the others; registered in tick order,
    the numbers equal the inline run's (w2_run: same scenario, seed and predictors)."""
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=15.0, warmup_s=30.0, seed=2)
    loop = ClosedLoopObserver(load_predictors(resolve_predictors(None, ckpt_dir / "lagat_finetuned.pt")),
                              ClosedLoopConfig(conflict_every=5, plots=False, pipeline=mode))
    m = run(cfg, tmp_path, [loop, _WaitForWorker(loop)], progress=False)
    a = json.loads((w2_run / rf.METRICS_JSON).read_text())
    assert a["prediction"] == m["prediction"] and a["conflict_prediction"] == m["conflict_prediction"]
    cl = m["closed_loop"]
    assert 0 < cl["ticks_in_worker"] < cl["ticks"] and cl["ticks_failed"] == 0
    assert cl["worker_start_s"] is not None and cl["pipeline"] == mode
    assert (cl["worker_peak_rss_mib"] > 100) if mode == "process" else cl["worker_peak_rss_mib"] is None


def test_ticks_shared_on_a_two_carriageway_site_give_the_inline_numbers(ckpt_dir: Path, tmp_path: Path) -> None:
    """sqm_w1: two scenes per tick (one per carriageway) cross the pipe as one batch, ~90 vehicles later on."""
    cfg = load_scenario("sqm_w1").with_overrides(duration_s=10.0, warmup_s=30.0, seed=3)
    names = ["lagat", "cv"]
    out = {}
    for mode in (None, "process"):
        loop = ClosedLoopObserver(load_predictors(resolve_predictors(names, ckpt_dir / "lagat_finetuned.pt")),
                                  ClosedLoopConfig(plots=False, ssm_agreement=False, pipeline=mode))
        out[mode] = run(cfg, tmp_path / str(mode), [loop, _WaitForWorker(loop)], progress=False)
    a, b = out[None], out["process"]
    assert a["prediction"] == b["prediction"] and a["conflict_prediction"] == b["conflict_prediction"]
    assert a["prediction"]["lagat"]["1s"]["n"] > 0 and b["closed_loop"]["ticks_in_worker"] > 0


def _assert_close(a, b, path: str = "") -> None:
    """Equal keys, counts and flags; floats equal to float rounding (outputs of blocks of ticks, ``--tick-group``)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            _assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{path}[{k}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=1e-6, abs=1e-9, nan_ok=True), path
    else:
        assert a == b, path


def test_a_pass_per_tick_gives_the_default_blocks_numbers_to_float_rounding(w2_run: Path, ckpt_dir: Path,
                                                                           tmp_path: Path) -> None:
    """``--tick-group 1`` (a forward pass per tick) against the default blocks of four (w2_run: same scenario, seed
    and predictors): the same counts, the scores equal to float rounding. That blocks predicted here or in the
    worker give identical numbers: test_ticks_shared_between_worker_and_main_process_give_the_same_numbers."""
    rc = main(["--scenario", "sqm_w2", "--duration", "15", "--warmup", "30", "--seed", "2", "--out", str(tmp_path),
               "--checkpoint", str(ckpt_dir / "lagat_finetuned.pt"), "--no-progress", "--conflict-every", "5",
               "--no-plots", "--pipeline", "off", "--tick-group", "1"])
    assert rc == 0
    one = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    four = json.loads((w2_run / rf.METRICS_JSON).read_text())
    assert one["closed_loop"]["tick_group"] == 1 and four["closed_loop"]["tick_group"] == 4
    _assert_close(one["prediction"], four["prediction"])
    _assert_close(one["conflict_prediction"], four["conflict_prediction"])


def test_the_command_lines_default_tick_group_is_the_loops() -> None:
    from sim_bridge.bench import build_parser as bench_parser
    from sim_bridge.run import build_parser as run_parser
    default = ClosedLoopConfig().tick_group
    assert run_parser().get_default("tick_group") == default == bench_parser().get_default("tick_group")


def test_a_block_of_sparse_ticks_is_predicted_before_its_first_ticks_future_is_gone(tmp_path: Path) -> None:
    """Ticks every 10 steps in blocks of 8 would wait 70 steps for the block to fill, past the scorer's 51-frame
    ring; the block is handed over 20 steps after its first tick (``TickPipeline.max_form_steps``), so constant
    velocity (the same numbers however batched) scores exactly as with a pass per tick."""
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=25.0, warmup_s=30.0, seed=2)
    out = {}
    for group in (1, 8):
        loop = ClosedLoopObserver([ConstantVelocity()], ClosedLoopConfig(predict_every=10, plots=False,
                                                                         ssm_agreement=False, tick_group=group))
        out[group] = run(cfg, tmp_path / str(group), [loop], progress=False)
    assert "observer_errors" not in out[8] and out[8]["prediction"]["cv"]["5s"]["n"] > 0
    assert out[1]["prediction"] == out[8]["prediction"]
    assert out[1]["conflict_prediction"] == out[8]["conflict_prediction"]


class _SlowInWorkerCV(ConstantVelocity):
    """Constant velocity that takes 0.3 s in a worker thread and no time on the main thread: a worker far
    slower than the main process (e.g. on a contended core), with the same numbers."""

    def predict(self, batch):
        if threading.current_thread() is not threading.main_thread():
            time.sleep(0.3)
        return super().predict(batch)


def test_a_slow_worker_never_delays_a_tick_past_its_future(tmp_path: Path) -> None:
    """Ticks every 10 steps: a tick left in a slow worker for 50 steps would have lost the start of its future
    from the scorer's 51-frame ring. The main process waits for it before that and the numbers are exact."""
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=25.0, warmup_s=30.0, seed=2)
    out = {}
    for mode in (None, "thread"):
        loop = ClosedLoopObserver([_SlowInWorkerCV()], ClosedLoopConfig(predict_every=10, plots=False,
                                                                        ssm_agreement=False, pipeline=mode))
        out[mode] = run(cfg, tmp_path / str(mode), [loop], progress=False)
    a, b = out[None], out["thread"]
    assert "observer_errors" not in b and b["closed_loop"]["ticks_in_worker"] > 0
    assert a["prediction"] == b["prediction"] and a["conflict_prediction"] == b["conflict_prediction"]


def test_time_space_diagram_shows_labelled_checkpoints_in_colours_of_their_own() -> None:
    from lagat.plots import COLOURS, palette
    names = ["ttc10", "lagat", "nolane", "lstm", "cv", "ca", "mine"]
    assert time_space_predictors(names) == ["ttc10", "lagat", "cv", "mine"]
    assert time_space_predictors(["lstm", "ca"]) == ["lstm"]
    colours = palette(names)
    assert colours["cv"] == COLOURS["cv"] and len(set(colours.values())) == len(names)


def test_auto_pipeline_needs_two_cores_and_a_model(ckpt_dir: Path) -> None:
    models = load_predictors(resolve_predictors(["lagat", "cv"], ckpt_dir / "lagat_finetuned.pt"))
    baselines = load_predictors(resolve_predictors(["cv", "ca"], ckpt_dir / "lagat_finetuned.pt"))
    two = usable_cores() >= 2
    assert resolve_pipeline("auto", models) == ("process" if two else None)
    assert resolve_pipeline("auto", baselines) is None
    assert resolve_pipeline("off", models) is None and resolve_pipeline("thread", baselines) == "thread"
    with pytest.raises(ValueError, match="pipeline"):
        resolve_pipeline("gpu", models)


@pytest.mark.slow
def test_compiled_closed_loop_scores_as_the_eager_one(w2_run: Path, ckpt_dir: Path, tmp_path: Path) -> None:
    rc = main(["--scenario", "sqm_w2", "--duration", "15", "--warmup", "30", "--seed", "2", "--out", str(tmp_path),
               "--checkpoint", str(ckpt_dir / "lagat_finetuned.pt"), "--no-progress", "--conflict-every", "5",
               "--no-plots", "--predictors", "lagat,cv", "--compile"])
    assert rc == 0
    a = json.loads((w2_run / rf.METRICS_JSON).read_text())
    b = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    assert b["closed_loop"]["compile_s"]["lagat"] > 0 and a["closed_loop"]["compile_s"] == {}
    assert b["closed_loop"]["ticks_failed"] == 0
    for h in ("1s", "3s", "5s"):
        ea, eb = a["prediction"]["lagat"][h], b["prediction"]["lagat"][h]
        assert ea["n"] == eb["n"]
        assert ea["ade"] == pytest.approx(eb["ade"], abs=1e-4) and ea["fde"] == pytest.approx(eb["fde"], abs=1e-4)
    assert a["prediction"]["cv"] == b["prediction"]["cv"]


def test_jit_closed_loop_scores_exactly_as_the_eager_one(ckpt_dir: Path, tmp_path: Path) -> None:
    """``--jit``: the models are traced before the first step (their seconds in ``closed_loop.jit_s``) and the
    run's predictions are the eager run's, exactly; ``--compile`` with it is refused (they exclude each other)."""
    args = ["--scenario", "sqm_w2", "--duration", "5", "--warmup", "10", "--seed", "2", "--checkpoint",
            str(ckpt_dir / "lagat_finetuned.pt"), "--no-progress", "--no-plots", "--predictors", "lagat,lstm",
            "--pipeline", "off"]
    runs = {}
    for name, extra in (("eager", []), ("jit", ["--jit"])):
        assert main([*args, "--out", str(tmp_path / name), *extra]) == 0
        runs[name] = json.loads((tmp_path / name / rf.METRICS_JSON).read_text())
    a, b = runs["eager"], runs["jit"]
    assert set(b["closed_loop"]["jit_s"]) == {"lagat", "lstm"} and b["closed_loop"]["compile_s"] == {}
    assert a["closed_loop"]["jit_s"] == {} and b["closed_loop"]["ticks_failed"] == 0
    assert a["closed_loop"]["ticks"] == b["closed_loop"]["ticks"] > 0
    assert a["prediction"] == b["prediction"]
    with pytest.raises(ValueError, match="exclude each other"):
        ClosedLoopConfig(compile=True, jit=True)


def test_known_rear_end_conflict_is_logged_by_the_device_and_predicted_by_cv(tmp_path: Path) -> None:
    net = build_single_lane_net(tmp_path / "net")
    routes = write_rear_end_routes(tmp_path / "r.rou.xml")
    out = tmp_path / "run"
    rc = main(["--net", str(net), "--routes", str(routes), "--duration", "45", "--out", str(out),
               "--predictors", "cv,ca", "--conflict-every", "1", "--no-progress", "--no-plots"])
    assert rc == 0
    m = json.loads((out / rf.METRICS_JSON).read_text())
    assert m["sumo_ssm"]["ttc_below_threshold"] >= 1          # the device saw it
    cp = m["conflict_prediction"]
    # one encounter, three breach episodes: a DRAC spike, the main TTC breach 1.7 s later, a second approach ~10 s on
    assert cp["device_encounters"] == 1 and cp["device_conflicts"] == 3
    for name in ("cv", "ground_truth"):
        assert cp[name]["3s"]["device_conflicts_detected"] >= 2, name
        assert cp[name]["3s"]["recall"] > 0.9, name              # the ticks whose window holds a breach step
    # dated by its breach steps, the device's conflict holds every tick our SSM flags on the simulated truth
    assert all(cp["ground_truth"][h]["fp"] == 0 and cp["ground_truth"][h]["tp"] > 0 for h in ("1s", "3s", "5s"))
    assert cp["cv"]["5s"]["device_conflicts_detected"] == 3
    assert cp["cv"]["5s"]["median_lead_s"] > 2.0                 # anticipated seconds before each breach began
    steps = pd.read_parquet(out / rf.CONFLICT_STEPS)
    onset = steps[(steps["ttc"] < 1.5) | (steps["drac"] > 3.4)]["time"].min()
    assert onset < pd.read_parquet(out / rf.CONFLICTS)["min_ttc_time"].min()   # the breach began before its extreme
    leads = pd.read_parquet(out / rf.CONFLICT_LEADS)
    cv5 = leads[(leads["predictor"] == "cv") & (leads["horizon"] == "5s")]
    assert len(cv5) == 3 and cv5["lead_s"].median() == cp["cv"]["5s"]["median_lead_s"]
    assert (cv5["lead_s"] <= 5.0 + 1e-9).all() and (cv5["lead_s"] > -1.0).all()   # within an episode's length
    pl = cp["paired_lead"]["horizons"]["5s"]["versus"]["ca"]     # cv's lead against ca's on the same conflicts
    assert pl["conflicts"] + pl["only_reference"] == 3
    assert pl["conflicts"] + pl["only_other"] == cp["ca"]["5s"]["device_conflicts_detected"]
    # the parsed device times are on the frames' clock: its min TTC is the follower's TTC in our frame at
    # that time (SUMO stamps a step's state with the time the step began, one step before getTime())
    c, traj = pd.read_parquet(out / rf.CONFLICTS), pd.read_parquet(out / rf.TRAJECTORIES)
    row = c[c["ego"] == "follower"].iloc[0]
    at = traj.set_index(["vehicle_id", "frame"]).sort_index()         # frame k holds t = k · 0.1 s

    def ttc(t: float) -> float:
        k = int(round(t / 0.1))
        fo, le = at.loc[(int(row["ego_id"]), k)], at.loc[(int(row["foe_id"]), k)]
        return float(((le["x"] - fo["x"]) - (le["length"] + fo["length"]) / 2) / (fo["v"] - le["v"]))
    assert abs(ttc(row["min_ttc_time"]) - row["min_ttc"]) < 0.01           # the device rounds to 0.01 s
    assert abs(ttc(row["min_ttc_time"] - 0.1) - row["min_ttc"]) > 0.05
    ag = m["ssm_agreement"]
    assert ag["car_following"]["pairs_both"] == 1 and ag["jaccard_all"] == 1.0
    assert ag["car_following"]["min_ttc_diff_median_abs_s"] < 0.3
    _assert_pooled_alone_is_the_run(out)


def _assert_pooled_alone_is_the_run(run: Path) -> None:
    """The per-pair counts a run writes give back its own conflict figures when it is pooled alone."""
    m = json.loads((run / rf.METRICS_JSON).read_text())
    cp, whole = m["conflict_prediction"], pool([load_run(run)])
    assert whole["prediction_paired"] == {h: {k: {**v, "strata": 1} for k, v in sec.items()}
                                          for h, sec in m["prediction_paired"].items()}   # one run: one stratum
    for name, sec in m["prediction"].items():
        for h in ("1s", "3s", "5s"):
            assert whole["prediction"][name][h]["n"] == sec[h]["n"]
            assert whole["prediction"][name][h]["ade"] == pytest.approx(sec[h]["ade"], abs=1e-5)   # float32 batches
    ag = {k: v for k, v in m["ssm_agreement"].items() if k not in ("method", "wall_s", "partial")}
    assert {k: v for k, v in whole["ssm_agreement"].items() if k != "method"} == ag
    pooled = whole["conflict_prediction"]
    assert pooled["paired_f1"] == {**cp["paired_f1"], "strata": 1}
    assert pooled["paired_lead"] == {**cp["paired_lead"], "strata": 1}
    keys = ("precision", "recall", "f1", "tp", "fp", "fn", "device_conflicts_detected", "median_lead_s")
    for name, sec in cp.items():
        if isinstance(sec, dict) and "1s" in sec:
            for h, v in sec.items():
                assert {k: pooled[name][h][k] for k in keys} == {k: v[k] for k in keys}, (name, h)


def test_a_run_pooled_alone_gives_its_own_figures_and_a_copy_is_refused(w2_run: Path, tmp_path: Path) -> None:
    _assert_pooled_alone_is_the_run(w2_run)
    copy = tmp_path / "copy"
    shutil.copytree(w2_run, copy)
    with pytest.raises(PoolError, match="the same traffic"):
        pool([load_run(w2_run), load_run(copy)])
    # the same traffic whatever checkpoint the run names (--checkpoint changes no vehicle's motion)
    cfg = json.loads((copy / rf.CONFIG_JSON).read_text())
    (copy / rf.CONFIG_JSON).write_text(json.dumps({**cfg, "checkpoint": "other/lagat_finetuned.pt"}))
    with pytest.raises(PoolError, match="the same traffic"):
        pool([load_run(w2_run), load_run(copy)])
    (copy / rf.CONFIG_JSON).write_text("{ not json")
    with pytest.raises(PoolError, match=f"{copy / rf.CONFIG_JSON}: not valid JSON"):
        load_run(copy)


def _pool_a_damaged_copy(run: Path, tmp_path: Path, name: str, capsys) -> tuple[int, str]:
    """``sim_bridge.pool`` (no --out) on a copy of ``run`` whose file ``name`` lost its last 5 bytes (a cut copy)."""
    from sim_bridge.pool import main as pool_main
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    data = (copy / name).read_bytes()
    (copy / name).write_bytes(data[:-5])
    capsys.readouterr()
    rc = pool_main([str(copy)])
    return rc, capsys.readouterr().err


def test_a_damaged_provenance_json_is_refused_by_the_pool_with_or_without_out(w2_run: Path, tmp_path: Path,
                                                                              capsys) -> None:
    """Read as absent, it skipped the check that one predictor name is one checkpoint (only --out refused it)."""
    rc, err = _pool_a_damaged_copy(w2_run, tmp_path, rf.PROVENANCE_JSON, capsys)
    assert rc == 2 and err.startswith(f"error: {tmp_path / 'copy' / rf.PROVENANCE_JSON}: not valid JSON"), err


@pytest.mark.parametrize("name", [rf.SSM_PAIRS_OURS, rf.SSM_PAIRS_DEVICE])
def test_an_ssm_pair_table_cut_short_is_refused_by_the_pool(w2_run: Path, tmp_path: Path, capsys, name: str) -> None:
    """Pooled as it was (exit 0): here cut within its header (this short run has no pair), read as no pair; cut
    within a row, that row lost cells and was pooled as a pair with NaN / shortened values."""
    rc, err = _pool_a_damaged_copy(w2_run, tmp_path, name, capsys)
    assert rc == 2 and err == f"error: {tmp_path / 'copy' / name}: cut short (no line break at its end; a run " \
                              f"writes whole lines)\n", err


def test_user_network_built_in_the_test_runs_with_cv_and_an_untrained_lagat(tmp_path: Path, ckpt_dir) -> None:
    net = build_lane_drop_net(tmp_path / "net")
    routes = write_flow_routes(tmp_path / "r.rou.xml", end=60)
    out = tmp_path / "run"
    rc = main(["--net", str(net), "--routes", str(routes), "--duration", "40", "--warmup", "5", "--out", str(out),
               "--checkpoint", str(ckpt_dir / "lagat_finetuned.pt"), "--predictors", "lagat,cv",
               "--no-progress", "--predict-every", "2"])
    assert rc == 0
    m = json.loads((out / rf.METRICS_JSON).read_text())
    assert set(m["prediction"]) == {"lagat", "cv"} and m["closed_loop"]["predict_every_steps"] == 2
    # conflicts are scored about once a second whatever the frame parity of the ticks
    assert m["conflict_prediction"]["ticks"] >= 30
    assert list(out.glob("time_space_lane*.png"))
    assert m["prediction"]["cv"]["1s"]["n"] > 100
    # vehicles reach the end of the 500 m road during the horizon: masked and counted, not dropped
    assert m["prediction"]["cv"]["5s"]["masked_departed"] > 0
    assert m["prediction"]["lagat"]["5s"]["masked_departed"] == m["prediction"]["cv"]["5s"]["masked_departed"]


def test_teleported_vehicles_are_masked_even_when_they_never_leave_the_frame(tmp_path: Path) -> None:
    net = build_lane_drop_net(tmp_path / "net")
    cfg = user_scenario(str(net), str(write_blocked_routes(tmp_path / "r.rou.xml")), duration_s=30, warmup_s=1)
    cfg = dataclasses.replace(cfg, sumo=SumoSettings(time_to_teleport_s=1.0))
    obs = ClosedLoopObserver([ConstantVelocity()], ClosedLoopConfig(plots=False, ssm_agreement=False))
    m = run(cfg, tmp_path / "run", [obs], progress=False)
    assert m["sim"]["teleports"] >= 2
    cv = m["prediction"]["cv"]
    # each teleported vehicle's futures end at its jump (tens of metres in 0.1 s), none is scored as motion
    assert cv["1s"]["masked_teleported"] >= 10 and cv["5s"]["masked_teleported"] > cv["1s"]["masked_teleported"]
    assert cv["1s"]["ade"] < 0.6         # 1.4 m when the jumps were scored


def test_nan_prediction_is_logged_and_skipped(tmp_path: Path) -> None:
    model = LAGAT(ModelConfig(kind="lagat"))
    with torch.no_grad():     # a real forward pass that overflows on every tick (a checkpoint's NaN weights are refused)
        model.heads.heads["50"].mlp[2].weight.fill_(3.0e38)
    ck = save_checkpoint(tmp_path / "nan.pt", model, r_max=30.0)
    net = build_lane_drop_net(tmp_path / "net")
    routes = write_flow_routes(tmp_path / "r.rou.xml", end=30)
    out = tmp_path / "run"
    with pytest.warns(RuntimeWarning, match="skipped"):
        rc = main(["--net", str(net), "--routes", str(routes), "--duration", "8", "--warmup", "5", "--out", str(out),
                   "--checkpoint", str(ck), "--predictors", "lagat,cv", "--no-progress", "--no-plots"])
    assert rc == 0
    m = json.loads((out / rf.METRICS_JSON).read_text())
    cl = m["closed_loop"]
    assert cl["ticks_failed"] > 0 and cl["failures"] == {"lagat": cl["ticks_failed"]} and cl["ticks"] == 0
    assert m["partial"] is False and m["prediction"]["cv"]["1s"]["n"] == 0


def test_a_killed_worker_process_costs_the_ticks_in_flight_and_the_run_goes_on_inline(tmp_path: Path) -> None:
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=12.0, warmup_s=30.0, seed=2)
    loop = ClosedLoopObserver(load_predictors(resolve_predictors(["cv"], REPO / "none.pt")),
                              ClosedLoopConfig(pipeline="process", plots=False))
    killer = _WaitForWorker(loop, kill_after=5)
    with pytest.warns(RuntimeWarning, match="worker"):
        m = run(cfg, tmp_path, [loop, killer], progress=False)
    cl = m["closed_loop"]
    assert killer.killed_at is not None and cl["ticks_in_worker"] >= 5
    assert m["partial"] is False and "observer_errors" not in m
    assert cl["worker_failed"]                   # why, e.g. "RuntimeError: prediction worker process died (…)"
    # found when polling for answers or handing over the next tick: the ticks it had not answered (at most its
    # capacity, in blocks of --tick-group ticks) are lost, the rest are predicted in the main process
    n = cl["ticks_failed"]
    assert cl["failures"] == ({"worker": n} if n else {}) and n <= PredictionWorker.capacity * cl["tick_group"]
    assert cl["ticks"] + cl["ticks_failed"] == 120 - (30 - 1)    # a tick every step from the 30th frame on
    assert m["prediction"]["cv"]["1s"]["n"] > 0


def test_mismatching_checkpoint_is_refused_before_sumo_starts(tmp_path: Path, ckpt_dir: Path) -> None:
    ck = read_checkpoint(ckpt_dir / "lagat_finetuned.pt")
    ck["feature_layout"] = dict(ck["feature_layout"], node=["x", "y", "v", "a", "lane", "delta"])
    bad = tmp_path / "bad.pt"
    torch.save(ck, bad)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["--scenario", "sqm_w2", "--duration", "5", "--out", str(out), "--checkpoint", str(bad), "--no-progress"])
    assert exc.value.code == 2
    assert not out.exists()                                       # nothing ran


def test_a_model_name_with_a_checkpoint_of_another_kind_is_refused(ckpt_dir: Path) -> None:
    """``lstm=<an LA-GAT checkpoint>`` would report LA-GAT's figures in the LSTM-only row; a label is the way."""
    with pytest.raises(CheckpointError, match=r"predictor 'lstm': .*lagat_finetuned\.pt holds a 'lagat' model"):
        load_predictors(resolve_predictors([f"lstm={ckpt_dir / 'lagat_finetuned.pt'}"], ckpt_dir / "lagat_finetuned.pt"))
    (p,) = load_predictors(resolve_predictors([f"mine={ckpt_dir / 'lstm_finetuned.pt'}"], ckpt_dir / "x.pt"))
    assert p.name == "mine" and p.model.config.kind == "lstm"


@pytest.mark.parametrize("pipeline", [[], ["--pipeline", "process"]], ids=["inline", "worker-process"])
def test_ctrl_c_leaves_partial_closed_loop_results(tmp_path: Path, pipeline: list[str]) -> None:
    net = build_lane_drop_net(tmp_path / "net")
    routes = write_flow_routes(tmp_path / "r.rou.xml", end=2000)
    out = tmp_path / "run"
    # the signal goes to the whole process group, as Ctrl-C in a terminal does (the worker must ignore it); stderr
    # a pseudo-terminal, where the run draws its bar
    leader, follower = os.openpty()
    termios.tcsetwinsize(follower, (24, 80))            # a new one is 0 columns wide: no bar fits
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.run", "--net", str(net), "--routes", str(routes),
                             "--duration", "1500", "--out", str(out), "--predictors", "cv,ca", "--no-plots",
                             *pipeline], cwd=REPO, stdout=subprocess.PIPE, stderr=follower, start_new_session=True)
    os.close(follower)
    try:
        # well into the measured run: the first tick (step 29) has its 1 s future (step 39); was a 6 s wait
        output_until_bar_at(proc, total=15000, done=100, fd=leader)
        os.killpg(proc.pid, signal.SIGINT)
        proc.communicate(timeout=120)
        read_rest(leader)
    finally:
        proc.kill()
        os.close(leader)
    assert proc.returncode == 130
    m = json.loads((out / rf.METRICS_JSON).read_text())
    assert m["partial"] is True and "interrupted" in m["partial_reason"]
    assert m["closed_loop"]["partial"] is True and m["conflict_prediction"]["partial"] is True
    assert m["prediction"]["cv"]["1s"]["n"] > 0
    assert "PARTIAL RUN" in (out / rf.SUMMARY_MD).read_text()
    with pytest.raises(PoolError, match="partial run"):
        pool([load_run(out)])
    assert pool([load_run(out)], allow_partial=True)["partial"] is True


def test_coverage_notes_say_why_a_short_run_or_a_sparse_cadence_scores_nothing() -> None:
    """A tick needs a full 3 s history (measured step 29 at the earliest), a sample at H the H steps after it."""
    from sim_bridge.closed_loop import coverage_notes
    assert coverage_notes(600, 1) == [] and coverage_notes(80, 1) == []      # 29 + 50 = 79 = the last step
    assert "no prediction tick" in coverage_notes(20, 1)[0] and "no prediction tick" in coverage_notes(100, 1000)[0]
    assert coverage_notes(50, 1)[0].startswith("no sample at 3s, 5s")        # step 29 + 10 fits, + 30 does not
    assert coverage_notes(79, 1)[0].startswith("no sample at 5s")
    assert coverage_notes(35, 30)[0].startswith("no sample at 1s, 3s, 5s")   # first tick at step 30, 30 + 10 > 34


def test_a_run_shorter_than_history_and_future_says_so(tmp_path: Path, capsys) -> None:
    rc = main(["--scenario", "sqm_w2", "--duration", "2", "--warmup", "5", "--predictors", "cv", "--out",
               str(tmp_path), "--no-progress", "--no-plots"])
    assert rc == 0
    m = json.loads((tmp_path / rf.METRICS_JSON).read_text())
    assert m["closed_loop"]["ticks"] == 0 and m["prediction"]["cv"]["1s"]["n"] == 0
    assert m["closed_loop"]["notes"] and "no prediction tick" in m["closed_loop"]["notes"][0]
    assert "Note: no prediction tick" in (tmp_path / rf.SUMMARY_MD).read_text()
    assert "note: no prediction tick" in capsys.readouterr().err


def test_conflict_tick_spacing_is_reported_when_it_is_not_the_block_length() -> None:
    """``--conflict-every`` is a block length: the first tick of each block is scored. With ticks every 3 steps
    and blocks of 10 they are 9 or 12 steps apart; with ticks every 10 and blocks of 5, every tick, 10 apart."""
    from sim_bridge.conflict_prediction import ConflictPredictionScorer, tick_spacing_steps
    from sim_bridge.conflict_prediction import spacing_phrase
    for pe, ce, want in ((1, 10, [10, 10]), (3, 10, [9, 12]), (10, 5, [10, 10]), (2, 10, [10, 10]),
                         (1, 20, [20, 20])):
        sc = ConflictPredictionScorer(["cv"], every_steps=ce)
        frames = [f for f in range(630, 1200, pe) if sc.wants(f)]
        assert tick_spacing_steps(np.array(frames) * 0.1, 0.1) == want, (pe, ce)
    assert spacing_phrase({"every_steps": 10, "spacing_steps": [10, 10]}) == "every 10 steps"
    assert spacing_phrase({"every_steps": 5, "spacing_steps": [10, 10]}) == "the first tick of every 5 steps, 10 steps apart"
    assert spacing_phrase({"every_steps": 10}) == "every 10 steps"          # a section made before spacing_steps
    assert ConflictPredictionScorer(["cv"]).result(pd.DataFrame())["spacing_steps"] is None


def test_conflict_ticks_are_evenly_spaced_from_the_first_tick(tmp_path: Path) -> None:
    """The blocks of ``--conflict-every`` start at the first tick: after 6 s of warm-up and 3 s of history the
    first tick is frame 90, in the middle of a block of 20 counted on the frame number (80–99), which made the
    first two scored ticks 10 steps apart."""
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=12.0, warmup_s=6.0, seed=1)
    loop = ClosedLoopObserver(load_predictors(resolve_predictors(["cv"], None)),
                              ClosedLoopConfig(conflict_every=20, plots=False, ssm_agreement=False))
    m = run(cfg, tmp_path, [loop], progress=False)
    assert loop.conflicts.ticks[0].t == pytest.approx(9.0)           # the run's first tick is scored
    assert m["conflict_prediction"]["ticks"] >= 3 and m["conflict_prediction"]["spacing_steps"] == [20, 20]


def test_the_end_of_run_columns_are_all_that_its_readers_need(tmp_path: Path) -> None:
    """The end of a run reads only ``trajectory_columns`` of trajectories.parquet (was: all 18 columns, ~670 MiB
    per simulated hour of sqm_w1): the SSM agreement, the time–space diagram and the rollout's contacts give on
    those columns alone what they give on the whole file, and the run's own results are those of the whole file."""
    from sim_bridge import loop_plots
    from sim_bridge.closed_loop import trajectory_columns
    from sim_bridge.ssm_agreement import CONTACT_COLUMNS, bbox_contacts, ssm_agreement
    net = build_single_lane_net(tmp_path / "net")
    cfg = user_scenario(str(net), str(write_rear_end_routes(tmp_path / "r.rou.xml")), duration_s=45)
    obs = ClosedLoopObserver([ConstantVelocity()], ClosedLoopConfig())
    out = tmp_path / "run"
    m = run(cfg, out, [obs], progress=False)
    path = out / rf.TRAJECTORIES
    full = pd.read_parquet(path)
    cols = trajectory_columns(ssm_agreement=True, plots=True)
    assert len(cols) <= len(full.columns) // 2 and trajectory_columns(False, False) == []
    part = rf.read_trajectories(path, cols)
    assert list(part.columns) == cols and len(part) == len(full)
    conflicts = pd.read_parquet(out / rf.CONFLICTS)
    whole, alone = (ssm_agreement(t, conflicts, breaks=obs.teleport_frames) for t in (full, part))
    assert whole[0] == alone[0] and whole[0]["pairs_ours"] == whole[0]["pairs_device"] == 1
    for a, b in zip(whole[1:], alone[1:]):
        pd.testing.assert_frame_equal(a, b)
    assert {k: v for k, v in m["ssm_agreement"].items() if k not in ("wall_s", "partial")} == whole[0]
    assert obs.plot_samples
    drawn = []
    for name, table in (("full", full), ("part", part)):
        (tmp_path / name).mkdir()
        drawn.append(loop_plots.time_space(table, obs.plot_samples, tmp_path / name / "time_space",
                                           run=f"{obs.meta.scenario} seed {obs.meta.seed}",
                                           lane_map=obs.meta.lane_map).read_bytes())
    assert drawn[0] == drawn[1] == next(out.glob(rf.TIME_SPACE_PLOTS)).read_bytes()   # and the run's own one
    pd.testing.assert_frame_equal(bbox_contacts(full), bbox_contacts(rf.read_trajectories(path, CONTACT_COLUMNS)))
    with pytest.raises(ValueError, match=r"trajectories\.parquet: missing column\(s\) \['flux'\]"):
        rf.read_trajectories(path, ["x", "flux"])


class _SleepyCV(ConstantVelocity):
    """Constant velocity that takes 30 ms a pass: the forward passes of a run's last block weigh."""

    def predict(self, batch):
        time.sleep(0.03)
        return super().predict(batch)


@pytest.mark.parametrize("predictor", [ConstantVelocity, _SleepyCV], ids=["cv", "sleepy_cv"])
def test_stage_costs_are_spans_inside_the_steps_and_sum_to_the_observers_wall(tmp_path: Path, predictor) -> None:
    """future_ring_and_resolve was the observe span less every scoring, but the futures cut short by the run's
    end are scored after the last step (and the last ticks collected then): negative (−0.25 ms per step here,
    every tick's future cut short; −2.98 ms in a --threads 2 run). Now every stage is a span inside the steps.
    So is the forward: the last block of ``--tick-group`` ticks (51 ticks here: three left over) is predicted after
    the last step, and hand_over_and_other went negative with the 90 ms of its passes counted in the steps."""
    obs = ClosedLoopObserver([predictor()], ClosedLoopConfig(plots=False))
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=8.0, warmup_s=0.0, seed=1)
    cl = run(cfg, tmp_path / "run", [obs], progress=False)["closed_loop"]
    stages, n = cl["stage_ms_per_step"], len(obs.timing["step"])
    assert cl["ticks"] > 0 and all(v >= 0 for v in stages.values()), stages
    assert sum(stages.values()) == pytest.approx(1e3 * cl["observer_wall_s"] / n, rel=1e-9)   # inline: all here
    assert cl["after_last_step_s"]["scoring"] > 0         # the futures cut short, scored after the last step


def test_a_run_from_python_gives_torch_its_thread_count_back(tmp_path: Path) -> None:
    """The loop predicts on one torch thread (``ClosedLoopConfig.threads``), and set it for the whole process: a
    notebook that trained or evaluated after a run did so on one thread. The count is now put back at the end."""
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        obs = ClosedLoopObserver(load_predictors(resolve_predictors(["cv"], None)), ClosedLoopConfig(plots=False))
        cl = run(load_scenario("sqm_w2").with_overrides(duration_s=4.0, warmup_s=0.0, seed=1), tmp_path / "run",
                 [obs], progress=False)["closed_loop"]
        assert cl["torch_threads"] == 1 and torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_sigterm_to_the_pool_is_one_line_and_exit_143(w2_run: Path, tmp_path: Path) -> None:
    """A SIGTERM ended sim_bridge.pool at once (returncode -15; a temp file of the one being written left in --out),
    Ctrl-C with a KeyboardInterrupt traceback. Now both are one line saying the pooling did not finish, exit 143 /
    130, no temp file left."""
    import time
    out = tmp_path / "pooled"
    proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.pool", str(w2_run), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while not out.is_dir() and time.time() < deadline:      # made once the imports are done: seconds of work left
            time.sleep(0.05)
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, err[-2000:]
    assert err.splitlines() == [f"interrupted (SIGTERM): the pooling did not finish; {out} may hold only some of its "
                                "files"], err[-2000:]
    assert not list(out.glob(".*.tmp"))


def test_a_run_that_fails_before_its_observers_start_stops_their_worker_process(tmp_path: Path) -> None:
    """The worker process is spawned with the observer (its start-up overlaps SUMO's) and was stopped only by
    ``on_end`` or the observer's collection: a run that failed before ``on_start`` (here an unknown network) left it
    alive as long as the observer lived, which the caller's variable, or the error's traceback a notebook keeps,
    makes as long as the session. Now ``run`` stops it on the way out."""
    from sim_bridge.simulation import SimulationError
    cfg = dataclasses.replace(load_scenario("sqm_w2"), net=str(tmp_path / "missing.net.xml"))
    loop = ClosedLoopObserver([ConstantVelocity()], ClosedLoopConfig(pipeline="process", plots=False))
    worker = loop._spawned
    with pytest.raises(SimulationError, match="missing.net.xml"):
        run(cfg, tmp_path / "run", [loop], progress=False)
    assert worker.closed and not worker.process.is_alive()
