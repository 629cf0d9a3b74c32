"""The closed loop's figures against the numbers they show: read from the plotted matplotlib artists of a real
short SUMO run (its metrics.json and trajectories.parquet), not from pixels."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lagat.metrics import MetricAccumulator
from sim_bridge import loop_plots
from sim_bridge import run_folder as rf
from sim_bridge.closed_loop import ClosedLoopConfig, ClosedLoopObserver
from sim_bridge.network import load_lane_map
from sim_bridge.online import load_predictors, resolve_predictors
from sim_bridge.pool import load_run, pool, pool_plots
from sim_bridge.run import run
from sim_bridge.scenario import load_scenario
from sim_bridge.simulation import resolve_net


def _capture(mp: pytest.MonkeyPatch) -> dict[str, object]:
    """File name → figure of every figure ``loop_plots`` saves (still written whole)."""
    figs, save = {}, loop_plots.save_figure
    mp.setattr(loop_plots, "save_figure", lambda fig, path, dpi=110: (figs.update({Path(path).name: fig}),
                                                                       save(fig, path, dpi))[1])
    return figs


@pytest.fixture(scope="module")
def short_run(tmp_path_factory) -> tuple[Path, dict]:
    """12 s of sqm_w2 after a 30 s warm-up, constant velocity every second: no device conflict, so precision
    (no warning at 1 and 3 s) and recall are undefined at some horizons, as in any short run."""
    out = tmp_path_factory.mktemp("short")
    cfg = load_scenario("sqm_w2").with_overrides(duration_s=12.0, warmup_s=30.0, seed=2)
    loop = ClosedLoopObserver(load_predictors(resolve_predictors(["cv"], None)),
                              ClosedLoopConfig(predict_every=10, plot_every=20, pipeline=None, ssm_agreement=False))
    with pytest.MonkeyPatch.context() as mp:
        figs = _capture(mp)
        run(cfg, out, [loop], progress=False)
    return out, figs


def _suptitle(fig) -> str:
    return fig._suptitle.get_text() if fig._suptitle else fig.axes[0].get_title()


def test_every_figure_names_its_run(short_run) -> None:
    """The titles name the scenario and seed: a figure copied into a paper keeps which run it shows."""
    _, figs = short_run
    assert {"prediction_by_horizon.png", "conflict_pr_by_horizon.png", "conflict_leads.png"} <= set(figs)
    for name, fig in figs.items():
        assert _suptitle(fig).startswith("sqm_w2 seed 2 — "), name


def test_a_precision_or_recall_without_value_is_named_in_the_legend(short_run) -> None:
    """A precision of no warning or a recall of no device conflict is null: its point was left out without a
    trace (here constant velocity's at 1 and 3 s, and the ground truth's whole series, still in the legend);
    each panel's legend now says where."""
    out, figs = short_run
    cp = json.loads((out / rf.METRICS_JSON).read_text())["conflict_prediction"]
    fig = figs["conflict_pr_by_horizon.png"]
    missing = 0
    for ax, key in zip(fig.axes, ("precision", "recall")):
        lines = [ln for ln in ax.get_lines() if not ln.get_label().startswith("_")]
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        assert [ln.get_label() for ln in lines] == legend
        for ln, name in zip(lines, ("cv", "ground_truth")):
            want = [cp[name][h][key] for h in ("1s", "3s", "5s")]
            assert [None if math.isnan(v) else v for v in ln.get_ydata()] == want        # the values drawn
            gaps = [h for h, v in zip(("1s", "3s", "5s"), want) if v is None]
            assert ln.get_label() == (f"{name} (n/a at {', '.join(gaps)})" if gaps else name)
            missing += len(gaps)
    assert missing > 0                                   # the run has the case this test is about


def test_a_horizon_without_samples_is_named_in_the_legend(tmp_path: Path) -> None:
    """A run shorter than 3 s + 5 s has no 5 s sample (ADE null): its point is missing, so the legend says so."""
    empty = MetricAccumulator(probabilistic=False).result()["5s"]
    assert empty["n"] == 0 and math.isnan(empty["ade"])
    sec = {"1s": {"ade": 0.3, "fde": 0.6, "n": 4}, "3s": {"ade": 1.0, "fde": 2.0, "n": 4}, "5s": empty}
    with pytest.MonkeyPatch.context() as mp:
        figs = _capture(mp)
        loop_plots.prediction_by_horizon({"lagat": sec, "cv": sec}, tmp_path / "p.png")
    ax = figs["p.png"].axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["lagat (n/a at 5s)", "cv (n/a at 5s)"]
    assert list(ax.get_lines()[0].get_ydata()[:2]) == [0.3, 1.0]


def test_a_predictor_without_detection_at_a_horizon_stays_in_its_legend(tmp_path: Path) -> None:
    """The lead-time panel of a horizon listed only the predictors with a detection there: one without was
    missing from it without a word. Now it is there with its count, (0); a panel without any detection said
    "no detection" and had no legend, unlike the other figures: it lists each predictor with (0) too."""
    leads = pd.DataFrame({"horizon": ["1s", "3s", "3s"], "predictor": ["lagat", "lagat", "cv"],
                          "lead_s": [0.4, 1.2, 0.8]})
    with pytest.MonkeyPatch.context() as mp:
        figs = _capture(mp)
        loop_plots.conflict_leads(leads, ["lagat", "cv"], tmp_path / "l.png")
    axes = figs["l.png"].axes
    assert [t.get_text() for t in axes[0].get_legend().get_texts()] == ["lagat (1)", "cv (0)"]
    assert [t.get_text() for t in axes[1].get_legend().get_texts()] == ["lagat (1)", "cv (1)"]
    assert [t.get_text() for t in axes[2].get_legend().get_texts()] == ["lagat (0)", "cv (0)"]
    assert not axes[2].texts


def test_a_single_detection_is_drawn_as_a_marker(tmp_path: Path) -> None:
    """A predictor with one detection at a horizon had a step line of one point: no length, nothing drawn, its
    legend entry ``(1)`` beside an empty panel. Now that point is a marker; lines of more detections are as before."""
    leads = pd.DataFrame({"horizon": ["1s", "1s", "1s", "3s"], "predictor": ["lagat", "cv", "cv", "cv"],
                          "lead_s": [0.4, 0.2, 0.9, 1.5]})
    with pytest.MonkeyPatch.context() as mp:
        figs = _capture(mp)
        loop_plots.conflict_leads(leads, ["lagat", "cv"], tmp_path / "l.png")
    one_s, three_s = ({ln.get_label(): ln for ln in ax.get_lines()} for ax in figs["l.png"].axes[:2])
    for ln in (one_s["lagat (1)"], three_s["cv (1)"]):
        assert list(ln.get_xdata()) == [ln.get_xdata()[0]] and ln.get_marker() == "o" and ln.get_markersize() > 0
    assert one_s["cv (2)"].get_marker() in ("None", "", None) and list(one_s["cv (2)"].get_xdata()) == [0.2, 0.9]


def test_time_space_predictions_start_at_the_vehicle_at_its_tick_and_run_forward(short_run) -> None:
    """Each dashed prediction starts at a simulated vehicle's (t, x) on the drawn lane and runs 5 s forward;
    each black simulated future starts one step after its tick and lies on the simulated trajectories."""
    out, figs = short_run
    (name,) = [n for n in figs if n.startswith("time_space_lane")]
    lane = int(name.removeprefix("time_space_lane").removesuffix(".png"))
    traj = pd.read_parquet(out / rf.TRAJECTORIES)
    ax = figs[name].axes[0]
    dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    black = [ln for ln in ax.get_lines() if ln.get_color() == "black"]
    assert dashed and black
    for ln in dashed:
        t, x = ln.get_xdata(), ln.get_ydata()
        assert np.all(np.diff(t) > 0) and t[-1] - t[0] == pytest.approx(5.0)
        rows = traj[np.isclose(traj["t"], t[0]) & np.isclose(traj["x"], x[0], atol=1e-6)]
        assert len(rows) >= 1 and (rows["lane"] == lane).any()
    for ln in black:
        t, x = ln.get_xdata(), ln.get_ydata()
        assert np.all(np.diff(t) > 0)
        rows = traj[np.isclose(traj["t"], t[0]) & np.isclose(traj["x"], x[0], atol=1e-6)]
        assert len(rows) == 1


def test_pooled_figures_name_the_runs_pooled(short_run, tmp_path: Path) -> None:
    out, _ = short_run
    runs = [load_run(out)]
    with pytest.MonkeyPatch.context() as mp:
        figs = _capture(mp)
        pool_plots(pool(runs), runs, tmp_path)
    assert len(figs) == 3
    for name, fig in figs.items():
        assert _suptitle(fig).startswith("sqm_w2 seed 2 pooled — "), name


def test_time_space_marks_where_the_recorded_road_ends(short_run) -> None:
    """A prediction made near the road's end runs on past it (x > 386 m on sqm_w2) after its vehicle has left
    the trajectories, which read as a vehicle still on the road: the end (the network's recorded extent) is now
    a line, the plane beyond it shaded, both in the legend, and the predictions stay whole."""
    _, figs = short_run
    (name,) = [n for n in figs if n.startswith("time_space_lane")]
    ax = figs[name].axes[0]
    end = load_lane_map(resolve_net(load_scenario("sqm_w2").net)).carriageways[0].length
    (line,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("end of the recorded road")]
    assert set(line.get_ydata()) == {end} and line.get_label() == f"end of the recorded road (x = {end:.0f} m)"
    (band,) = [p for p in ax.patches if p.get_label() == "beyond the road: predictions only"]
    ys = band.get_patch_transform().transform(band.get_path().vertices)[:, 1]
    assert ys.min() == pytest.approx(end) and ys.max() == pytest.approx(ax.get_ylim()[1])
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {line.get_label(), band.get_label()} <= set(legend)
    dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert max(ln.get_ydata().max() for ln in dashed) > end          # the run has the case this test is about
