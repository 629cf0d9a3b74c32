"""Evaluation: all predictors on the same samples, JSON/Markdown/plots written, ground truth SSM beside."""
import hashlib
import json
import termios
from pathlib import Path

from lagat.baselines import ConstantAcceleration, ConstantVelocity
from lagat.evaluate import evaluate_predictors, markdown_table, write_outputs
from lagat.model import LAGAT
from lagat.normalisation import fit_normaliser
from lagat.predictors import ModelPredictor
from lagat.synthetic import synthetic_scenes
from fixtures_data import NO_SPACE, full_disk_at
from processes import terminal_stderr, written

REPO = Path(__file__).resolve().parent.parent


def test_evaluate_writes_table_and_plots(tmp_path):
    scenes = synthetic_scenes(5, seed=3, accel_std=0.4, n=10)
    preds = [ModelPredictor(LAGAT(normaliser=fit_normaliser(scenes))), ConstantVelocity(), ConstantAcceleration()]
    res = evaluate_predictors(preds, scenes, batch_size=2, progress=False)
    assert set(res["predictors"]) == {"lagat", "cv", "ca"}
    ns = {name: pr["metrics"]["5s"]["n"] for name, pr in res["predictors"].items()}
    assert len(set(ns.values())) == 1 and ns["cv"] == 50          # same samples for every predictor
    assert "nll" in res["predictors"]["lagat"]["metrics"]["1s"]
    assert "nll" not in res["predictors"]["cv"]["metrics"]["1s"]
    assert res["ground_truth_ssm"]["5s"]["n"] == 50
    # jitter beside the SSM rates: none for constant velocity, some for the random model and the noisy truth
    assert res["predictors"]["cv"]["ssm"]["5s"]["jitter_m"] < 1e-4            # float32 rounding only
    assert res["predictors"]["lagat"]["ssm"]["5s"]["jitter_m"] > 0 and res["ground_truth_ssm"]["5s"]["jitter_m"] > 0
    hist = [{"epoch": 1, "train_total": 3.0, "val_total": 3.5}, {"epoch": 2, "train_total": 2.0, "val_total": 2.5}]
    (tmp_path / "in.bin").write_bytes(b"abc")
    files = write_outputs({"synthetic": res}, tmp_path, {"lagat": hist}, inputs={"data.in": tmp_path / "in.bin"})
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov["inputs"]["data.in"]["sha256"] == hashlib.sha256(b"abc").hexdigest() and prov["packages"]["torch"]
    assert prov["cpu"]["model"] and prov["cpu"]["torch_capability"]   # where the numbers were computed
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["settings"]["synthetic"]["n_scenes"] == 5 and data["partial"] is False
    md = (tmp_path / "results.md").read_text()
    assert "*ground truth*" in md and "Constant velocity" in md and md == markdown_table({"synthetic": res})
    assert res["predictors"]["cv"]["metrics"]["first_step_n"] == res["predictors"]["lagat"]["metrics"]["first_step_n"] > 0
    assert "first predicted step (0.1 s, 1 s head; n = " in md
    for key in ("ade_fde", "loss_curves", "ssm_synthetic"):
        assert (tmp_path / files[key].split("/")[-1]).stat().st_size > 1000


def test_a_reused_out_folder_keeps_no_figure_of_the_earlier_table(tmp_path):
    scenes = synthetic_scenes(4, seed=3, accel_std=0.4, n=8)
    res = evaluate_predictors([ConstantVelocity()], scenes, batch_size=2, progress=False)
    hist = [{"epoch": 1, "train_total": 3.0, "val_total": 3.5}]
    write_outputs({"first data": res}, tmp_path, {"cv": hist})
    assert (tmp_path / "ssm_rates_first_data.png").is_file() and (tmp_path / "loss_curves.png").is_file()
    no_ssm = evaluate_predictors([ConstantVelocity()], scenes, batch_size=2, progress=False, ssm=False)
    write_outputs({"other data": no_ssm}, tmp_path)
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["ade_fde_by_horizon.png"]


class _InterruptedAt:
    """Constant velocity that raises KeyboardInterrupt (Ctrl-C) on its n-th batch."""
    probabilistic = False

    def __init__(self, n: int) -> None:
        self.name, self.n, self.cv = "late", n, ConstantVelocity()

    def predict(self, batch):
        self.n -= 1
        if self.n == 0:
            raise KeyboardInterrupt
        return self.cv.predict(batch)


def test_the_progress_bar_is_drawn_on_a_terminal_only(monkeypatch, capsys):
    """By default the bar was written wherever stderr went (a log, a pipe), unlike load_dataset's, the other
    long step of the command: now only to a terminal (here a pseudo-terminal), as load_dataset's."""
    scenes = synthetic_scenes(4, seed=1)
    evaluate_predictors([ConstantVelocity()], scenes, batch_size=2)
    assert "evaluate" not in capsys.readouterr().err                 # pytest's capture: not a terminal
    with terminal_stderr(monkeypatch) as (leader, tty):
        evaluate_predictors([ConstantVelocity()], scenes, batch_size=2, desc="on a tty")
        tty.flush()
        assert "on a tty: 100%" in written(leader)


def test_ctrl_c_in_a_batch_drops_the_whole_batch_for_every_predictor_and_the_truth():
    scenes = synthetic_scenes(6, seed=3, accel_std=0.4, n=10)
    res = evaluate_predictors([ConstantVelocity(), _InterruptedAt(2)], scenes, batch_size=2, progress=False)
    assert res["partial"] and res["n_scenes"] == 2
    ns = {name: pr["metrics"]["5s"]["n"] for name, pr in res["predictors"].items()}
    assert ns == {"cv": 20, "late": 20} and res["ground_truth_ssm"]["5s"]["n"] == 20


def test_provenance_names_the_code_at_the_start_of_a_long_job(tmp_path):
    """A job's provenance carries the git state taken when it started, not the checkout at write time."""
    from lagat.provenance import start_record
    scenes = synthetic_scenes(2, seed=1, n=6)
    res = evaluate_predictors([ConstantVelocity()], scenes, progress=False)
    start = {**start_record(), "started_utc": "2000-01-01T00:00:00Z"}
    start["git"] = {"commit": "0" * 40, "dirty": False}
    write_outputs({"s": res}, tmp_path, start=start)
    prov = json.loads((tmp_path / "provenance.json").read_text())
    assert prov["started_utc"] == "2000-01-01T00:00:00Z" and prov["git"] == start["git"]
    write_outputs({"s": res}, tmp_path / "now")
    assert json.loads((tmp_path / "now" / "provenance.json").read_text())["started_utc"] != "2000-01-01T00:00:00Z"


def test_checkpoints_of_different_r_max_each_predict_on_their_own_graphs(tmp_path):
    """Side by side on the same samples, a model trained with another R_max gets the scene graphs of its own
    R_max: its figures equal those of evaluating it alone (a dense three-lane UTE file: 12 vehicles, 10 s)."""
    from fixtures_data import ute_frame, write_csv
    from lagat.checkpoint import load_checkpoint, save_checkpoint
    from lagat.evaluate import main
    tracks = [{"id": 1 + 4 * lane + k, "x0": 25.0 * k + 7 * lane, "v": 20.0 + lane + 0.5 * k, "lane": lane + 1,
               "y": 1.75 + 3.5 * lane, "n": 240} for lane in range(3) for k in range(4)]
    data = write_csv(ute_frame(tracks), tmp_path / "dense.csv")
    ref = "results/reference/lagat_finetuned.pt"
    model, ck = load_checkpoint(ref)
    small = save_checkpoint(tmp_path / "small.pt", model, r_max=8.0, provenance=ck.get("provenance"))
    common = ["--data", str(data), "--split", "all", "--no-ssm", "--no-baselines", "--threads", "1",
              "--cache-dir", str(tmp_path / "cache")]
    assert main(["--checkpoint", f"ref={ref}", f"small={small}", *common, "--out", str(tmp_path / "both")]) == 0
    assert main(["--checkpoint", f"small={small}", *common, "--out", str(tmp_path / "alone")]) == 0
    both, alone = (json.loads((tmp_path / d / "results.json").read_text())["settings"] for d in ("both", "alone"))
    both, alone = next(iter(both.values()))["predictors"], next(iter(alone.values()))["predictors"]
    assert both["ref"]["r_max_m"] == round(ck["r_max"], 6) and both["small"]["r_max_m"] == 8.0
    assert both["small"]["metrics"] == alone["small"]["metrics"]
    assert both["small"]["metrics"]["5s"]["n"] == both["ref"]["metrics"]["5s"]["n"] > 0
    assert both["small"]["metrics"]["5s"]["ade"] != both["ref"]["metrics"]["5s"]["ade"]   # the graph matters


def test_graphs_of_other_samples_are_refused():
    import pytest
    from torch_geometric.data import Batch
    from lagat.evaluate import same_samples
    from lagat.report import DataError
    a, b = (Batch.from_data_list(synthetic_scenes(2, seed=s, n=6)) for s in (1, 2))
    assert same_samples(a, a, 8.0) is a
    b.vehicle_id = a.vehicle_id.clone()
    with pytest.raises(DataError, match="R_max 8.0 m hold other samples"):
        same_samples(b, a, 8.0)                     # same ids, other positions


def test_cli_refuses_data_without_a_window_and_a_model_that_gives_nan(tmp_path, capsys):
    """Data too short for one 30-frame window is "no evaluation scenes", not an index error; a model whose
    outputs are NaN is refused, not scored (a NaN error would count as no miss) and no table is written."""
    import torch
    from fixtures_data import NGSIM_SAMPLE
    from lagat.evaluate import main
    short = tmp_path / "short.csv"
    short.write_text("".join(NGSIM_SAMPLE.read_text().splitlines(keepends=True)[:21]))
    ref = "results/reference/lagat_finetuned.pt"
    ck = torch.load(ref, weights_only=True)
    # finite but huge weights: inf outputs (a NaN weight is refused at load already, another error line)
    ck["state_dict"]["heads.heads.10.mlp.0.weight"].fill_(1e38)
    torch.save(ck, tmp_path / "nan.pt")
    cache = ["--cache-dir", str(tmp_path / "cache"), "--threads", "1"]
    for args, pattern in ((["--checkpoint", ref, "--data", str(short)], "short.csv: no evaluation scenes"),
                          (["--checkpoint", f"cv={ref}", "--data", str(short)], "'cv' is a baseline's name"),
                          (["--checkpoint", str(tmp_path / "nan.pt"), "--data", str(NGSIM_SAMPLE), "--split", "all"],
                           "predictor 'lagat' gave non-finite outputs")):
        assert main([*args, "--out", str(tmp_path / "out"), *cache]) == 2
        err = capsys.readouterr().err
        assert pattern in err and "Traceback" not in err, err
    assert not (tmp_path / "out" / "results.json").exists()


def _captured_figures(monkeypatch, module) -> list:
    """The figures ``module`` saves (still written: the plot runs whole, only kept for the asserts)."""
    from lagat import plots
    figs, save = [], plots.save_figure
    monkeypatch.setattr(module, "save_figure", lambda fig, path, dpi=110: (figs.append(fig), save(fig, path, dpi))[1])
    return figs


def test_a_horizon_without_samples_is_drawn_as_n_a_not_as_a_zero_bar(tmp_path, monkeypatch):
    import math

    from lagat import plots
    from lagat.metrics import MetricAccumulator
    empty = MetricAccumulator(probabilistic=False).result()["5s"]     # no sample with a full 5 s future
    assert empty["n"] == 0 and math.isnan(empty["ade"])
    metrics = {"1s": {"ade": 0.3, "fde": 0.6, "n": 4}, "3s": {"ade": 1.0, "fde": 2.0, "n": 4}, "5s": empty}
    figs = _captured_figures(monkeypatch, plots)
    plots.ade_fde_by_horizon({"short": {"predictors": {"cv": {"metrics": metrics}}}}, tmp_path / "a.png")
    for ax in figs[0].axes:
        heights = [p.get_height() for p in ax.patches]
        assert heights[:2] == [0.3, 1.0] if ax is figs[0].axes[0] else heights[:2] == [0.6, 2.0]
        assert math.isnan(heights[2])                    # no bar: 0 would read as a perfect score / a 0 % rate
        assert [t.get_text() for t in ax.texts] == ["n/a"]


def test_loss_curves_of_a_run_with_the_ttc_penalty_name_it_in_the_axis(tmp_path, monkeypatch):
    from lagat import plots
    figs = _captured_figures(monkeypatch, plots)
    plain = [{"epoch": e, "train_total": 1.0 / e, "val_total": 1.2 / e} for e in (1, 2)]
    ttc = [{**r, "train_ttc": 0.01, "val_ttc": 0.02} for r in plain]    # train.py keeps *_ttc only when λ₂ > 0
    plots.loss_curves({"paper loss": plain, "lambda_ttc": ttc}, tmp_path / "loss.png")
    assert [ax.get_ylabel() for ax in figs[0].axes] == ["loss (NLL + 0.5·ADE)",
                                                       "loss (NLL + 0.5·ADE + λ₂·TTC penalty)"]


def test_loss_curves_of_one_epoch_have_whole_epoch_ticks(tmp_path, monkeypatch):
    """``lagat.reproduce --quick`` trains one epoch: its loss panels were ticked 0.96, 0.98, … 1.04."""
    from lagat import plots
    figs = _captured_figures(monkeypatch, plots)
    plots.loss_curves({"pre-train": [{"epoch": 1, "train_total": 18.8, "val_total": 12.5}]}, tmp_path / "loss.png")
    ax = figs[0].axes[0]
    lo, hi = ax.get_xlim()
    ticks = [t for t in ax.get_xticks() if lo <= t <= hi]
    assert ticks == [1.0]


def test_a_checkpoint_path_holding_an_equals_sign_is_read_labelled_or_bare(tmp_path):
    """``--checkpoint LABEL=PATH``: the label ends at the first '=' (a folder named ``lr=0.1`` is common); a
    bare existing file whose path holds '=' is taken whole."""
    import shutil
    from lagat.evaluate import _checkpoint_predictors
    d = tmp_path / "lr=0.1"
    d.mkdir()
    ck = d / "best.pt"
    shutil.copy("results/reference/lagat_finetuned.pt", ck)
    labelled, bare = _checkpoint_predictors([f"mine={ck}", str(ck)])
    assert labelled.name == "mine" and bare.name != "mine"


def test_offline_bars_give_a_predictor_its_closed_loop_colour_in_every_setting(tmp_path, monkeypatch):
    """The committed table's three settings × five predictors are 15 bar series: matplotlib's 10-colour cycle
    gave setting 3's LA-GAT setting 1's blue (and its CV and CA setting 1's), and LA-GAT was blue here but red
    in the closed loop's figures. Now a predictor's colour is the closed loop's, the setting's hatch tells them
    apart, and ground truth is black as in the closed loop's precision / recall. The SSM figure's y labels
    were drawn over the panel to their left, its title over the panels' titles."""
    from matplotlib.colors import to_rgba

    from lagat import plots
    from sim_bridge.loop_plots import palette as loop_palette
    results = json.loads((REPO / "results" / "reference" / "results.json").read_text())["settings"]
    figs = _captured_figures(monkeypatch, plots)
    plots.ade_fde_by_horizon(results, tmp_path / "ade.png")
    setting = next(iter(results))
    plots.ssm_rates(results[setting], tmp_path / "ssm.png", setting)
    names = list(results[setting]["predictors"])
    closed_loop = loop_palette([*names, "ground_truth"])
    for ax in figs[0].axes:
        handles, labels = ax.get_legend_handles_labels()
        if not labels:
            continue
        assert len(labels) == 15
        styles = [(h.patches[0].get_facecolor(), h.patches[0].get_hatch()) for h in handles]
        assert len(set(styles)) == 15, labels            # every series told apart
        for label, (colour, _) in zip(labels, styles):
            assert colour == to_rgba(closed_loop[label.rsplit(": ", 1)[1]]), label
        assert {h.patches[0].get_hatch() for h in handles} == {"", "//", "xx"}   # one per setting
    handles, labels = figs[1].axes[-1].get_legend_handles_labels()
    assert labels == ["ground truth", *names]
    assert [h.patches[0].get_facecolor() for h in handles] == [to_rgba(closed_loop[n])
                                                               for n in ["ground_truth", *names]]
    ssm = figs[1]     # its four panels side by side: no axis label over a neighbour, the title over them all
    ssm.canvas.draw()
    for left, right in zip(ssm.axes, ssm.axes[1:]):
        assert right.get_tightbbox().x0 >= left.get_window_extent().x1
    assert ssm._suptitle.get_window_extent().y0 >= max(ax.title.get_window_extent().y1 for ax in ssm.axes)


def test_the_offline_ade_fde_figure_names_each_setting_and_its_sample_count(tmp_path, monkeypatch):
    """It had no title, where the closed loop's figures name their run: a copied figure said neither which data
    nor how many samples its bars stand for."""
    from lagat import plots
    results = json.loads((REPO / "results" / "reference" / "results.json").read_text())["settings"]
    figs = _captured_figures(monkeypatch, plots)
    plots.ade_fde_by_horizon(results, tmp_path / "all.png")
    one, res = next(iter(results.items()))
    plots.ade_fde_by_horizon({one: {**res, "partial": True}}, tmp_path / "one.png")
    title = figs[0]._suptitle.get_text().splitlines()
    assert title[0] == "Offline displacement error by horizon" and len(title) == 1 + len(results)
    for line, (setting, r) in zip(title[1:], results.items()):
        assert line == f"{setting}: n at 5 s = {r['predictors']['lagat']['metrics']['5s']['n']}, {r['n_scenes']} scenes"
    assert title[1] == "1 NGSIM-layout us101+i80 (pre-train test split): n at 5 s = 25718, 3588 scenes"
    assert figs[1]._suptitle.get_text() == (f"Offline displacement error by horizon — {one}: n at 5 s = 25718, "
                                            "3588 scenes (PARTIAL)")
    fig = figs[0]
    fig.canvas.draw()                                       # the title clears the panels' own titles
    assert fig._suptitle.get_window_extent().y0 >= max(ax.title.get_window_extent().y1 for ax in fig.axes)


def test_the_figures_are_redrawn_from_results_json_alone(tmp_path, capsys):
    """The loss histories were only in the checkpoints / training runs, not in results.json, so a results folder's
    loss curves could not be drawn again without them. Now results.json keeps them and ``--redraw`` draws every
    figure from it alone: the same files, the loss curves byte for byte, with the checkpoint and its run deleted."""
    import shutil

    from fixtures_data import ute_frame, write_csv
    from lagat.evaluate import main
    from lagat.train import TrainConfig, train
    run = train(TrainConfig(epochs=2, batch_size=8, seed=0, threads=1, progress=False),
                synthetic_scenes(16, seed=1, n=6), synthetic_scenes(4, seed=2, n=6), 60.0, tmp_path / "run",
                provenance={"files": ["synthetic"]})
    tracks = [{"id": 1 + 4 * lane + k, "x0": 25.0 * k + 7 * lane, "v": 20.0 + lane + 0.5 * k, "lane": lane + 1,
               "y": 1.75 + 3.5 * lane, "n": 240} for lane in range(2) for k in range(3)]
    data = write_csv(ute_frame(tracks), tmp_path / "dense.csv")
    assert main(["--checkpoint", str(run.best_path), "--data", str(data), "--split", "all", "--no-baselines",
                 "--no-ssm", "--threads", "1", "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "eval")]) == 0
    payload = json.loads((tmp_path / "eval" / "results.json").read_text())
    losses = ("epoch", "train_total", "train_nll", "train_ade", "val_total", "val_nll", "val_ade")   # λ₂ = 0: no ttc
    assert payload["loss_histories"] == {"lagat": [{k: r[k] for k in losses} for r in run.history]}
    shutil.rmtree(tmp_path / "run")
    capsys.readouterr()
    assert main(["--redraw", str(tmp_path / "eval" / "results.json"), "--out", str(tmp_path / "again")]) == 0
    drawn = json.loads(capsys.readouterr().out)
    figures = sorted(p.name for p in (tmp_path / "eval").glob("*.png"))
    assert figures == sorted(p.name for p in (tmp_path / "again").glob("*.png")) == sorted(
        Path(f).name for f in drawn.values())
    assert figures == ["ade_fde_by_horizon.png", "loss_curves.png"]
    assert (tmp_path / "again" / "loss_curves.png").read_bytes() == (tmp_path / "eval" / "loss_curves.png").read_bytes()
    # an older results.json (no loss histories) draws the rest and says so; no evaluation output is an error line
    del payload["loss_histories"]
    (tmp_path / "old.json").write_text(json.dumps(payload))
    assert main(["--redraw", str(tmp_path / "old.json"), "--out", str(tmp_path / "old")]) == 0
    assert "holds no loss_histories" in capsys.readouterr().err
    assert not (tmp_path / "old" / "loss_curves.png").exists() and (tmp_path / "old" / "ade_fde_by_horizon.png").is_file()
    (tmp_path / "other.json").write_text('{"partial": false}')
    for bad, pattern in (("other.json", "other.json: no 'settings' of evaluated predictors"),
                         ("missing.json", "missing.json: missing")):
        assert main(["--redraw", str(tmp_path / bad), "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert pattern in err and "Traceback" not in err, err


def test_sigterm_mid_evaluation_writes_the_scenes_scored_so_far_marked_partial(tmp_path):
    """The SIGTERM of `kill`, `timeout` or a batch scheduler ended lagat.evaluate at once (returncode -15, nothing
    written); Ctrl-C writes what it has. Now a SIGTERM does the same: results.json / results.md partial, with the
    reason, and exit 143. stderr is a pseudo-terminal: the scoring's bar, which says where it is, is drawn on one only."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from fixtures_data import NGSIM_SAMPLE
    from processes import output_until, read_rest
    out = tmp_path / "eval"
    leader, follower = os.openpty()
    termios.tcsetwinsize(follower, (24, 80))                          # a new one is 0 columns wide: no bar fits
    proc = subprocess.Popen([sys.executable, "-m", "lagat.evaluate", "--checkpoint",
                             str(REPO / "results" / "reference" / "lagat_finetuned.pt"), "--data", str(NGSIM_SAMPLE),
                             "--split", "all", "--batch-size", "1", "--threads", "1", "--out", str(out),
                             "--cache-dir", str(tmp_path / "cache")], stdout=subprocess.DEVNULL, stderr=follower)
    os.close(follower)
    try:
        output_until(proc, "/253 [", fd=leader)         # the scoring's bar: one scene a batch, ~5 s of them
        time.sleep(1.0)
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
        err = read_rest(leader)
    finally:
        proc.kill()
        os.close(leader)
    assert proc.returncode == 143 and b"Traceback" not in err, (proc.returncode, err.decode()[-2000:])
    res = json.loads((out / "results.json").read_text())
    (setting,) = res["settings"].values()
    assert res["partial"] is True and setting["partial_reason"].startswith("interrupted (SIGTERM) after ")
    assert setting["partial_reason"].endswith(" of 253 scenes") and 0 < setting["n_scenes"] < 253
    assert "**PARTIAL**" in (out / "results.md").read_text() and not list(out.glob(".*.tmp"))


def test_a_results_json_that_cannot_be_written_leaves_none_beside_the_new_files(tmp_path, monkeypatch):
    """results.json is an evaluation's last file: where it cannot be written (the disk full by then, simulated as in
    test_full_disk) the earlier evaluation's results.json is gone, not left beside the new provenance.json."""
    import pytest
    from lagat.atomic import WriteError
    from lagat.provenance import start_record
    scenes = synthetic_scenes(2, seed=1, n=6)
    old = evaluate_predictors([ConstantVelocity()], scenes, progress=False)
    write_outputs({"earlier": old}, tmp_path, start={**start_record(), "started_utc": "2000-01-01T00:00:00Z"})
    full_disk_at(monkeypatch, "results.json")
    with pytest.raises(WriteError) as failed:
        write_outputs({"new": evaluate_predictors([ConstantVelocity()], scenes[:1], progress=False)}, tmp_path)
    assert not (tmp_path / "results.json").exists() and not list(tmp_path.glob(".*.tmp"))
    assert str(failed.value) == (f"{tmp_path / 'results.json'}: cannot write ({NO_SPACE}); "
                                 f"{tmp_path} holds no results.json: its other files are incomplete")
    assert json.loads((tmp_path / "provenance.json").read_text())["started_utc"] != "2000-01-01T00:00:00Z"


def test_a_test_part_without_vehicles_is_named_not_blamed_on_short_data(tmp_path, capsys):
    """Two 12 s tracks: the 70/15/15 split gives the test part neither vehicle. The error asked whether the data
    was too short for a 30-frame window (it holds 95 of them) and never named --split all."""
    from fixtures_data import ute_frame, write_csv
    from lagat.evaluate import main
    two = [dict(id=1, x0=40.0, v=20.0, lane=1, n=300), dict(id=2, x0=10.0, v=20.0, lane=1, n=300)]
    data = write_csv(ute_frame(two), tmp_path / "two.csv")
    args = ["--checkpoint", "results/reference/lagat_finetuned.pt", "--data", str(data), "--out", str(tmp_path / "e"),
            "--cache-dir", str(tmp_path / "cache"), "--threads", "1", "--no-ssm"]
    assert main(args) == 2
    last = capsys.readouterr().err.splitlines()[-1]
    assert last == (f"error: {data}: the 70/15/15 split (seed 0) gave the test part none of the 2 vehicles: "
                    "evaluate the whole recording with --split all"), last
    assert main([*args, "--split", "all"]) == 0 and (tmp_path / "e" / "results.json").is_file()
