"""The reproduce pipeline end to end on real NGSIM rows (shared Peachtree sample standing in for every
recording, so no SUMO is needed): three settings, all predictors, table + checkpoint written."""
import json
import re

import pandas as pd
import pytest

from fixtures_data import NGSIM_SAMPLE
from lagat.checkpoint import load_checkpoint
from lagat.reproduce import build_parser, main, plan_from_args

SAMPLE = NGSIM_SAMPLE


@pytest.mark.slow  # ~20 s on an idle 2-core machine (six trainings, three evaluations)
@pytest.mark.skipif(not SAMPLE.is_file(), reason="shared NGSIM sample not available")
def test_reproduce_quick_pipeline(tmp_path):
    data = tmp_path / "data"
    _sample_recordings(data)
    out = tmp_path / "ref"
    rc = main(["--quick", "--data-dir", str(data), "--work-dir", str(tmp_path / "runs"), "--out", str(out),
               "--stride", "10", "--cache-dir", str(tmp_path / "cache"), "--threads", "2"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert len(res["settings"]) == 3 and res["partial"] is False
    for setting in res["settings"].values():
        assert set(setting["predictors"]) == {"lagat", "nolane", "lstm", "cv", "ca"}
        ns = {p["metrics"]["1s"]["n"] for p in setting["predictors"].values()}
        assert len(ns) == 1 and ns.pop() > 0
    model, ck = load_checkpoint(out / "lagat_finetuned.pt")
    assert model.config.kind == "lagat" and ck["training"]["stage"] == "finetune"
    assert "LA-GAT trainable parameters: 336,458" in (out / "results.md").read_text()
    # a second call reuses the finished training runs
    assert main(["--quick", "--data-dir", str(data), "--work-dir", str(tmp_path / "runs"), "--out", str(out),
                 "--stride", "10", "--cache-dir", str(tmp_path / "cache"), "--threads", "2"]) == 0
    assert "(reused)" in (out / "results.md").read_text()


def test_stored_run_is_reused_only_with_the_same_settings_and_data(tmp_path):
    """A finished run in the work dir is reused only for the same training config (threads aside) on the same
    data; other settings, other data or a redone pre-training train it again."""
    from dataclasses import replace

    from lagat.reproduce import _train_or_reuse
    from lagat.synthetic import synthetic_scenes
    from lagat.train import TrainConfig

    tr, va = synthetic_scenes(16, seed=1, n=6), synthetic_scenes(4, seed=2, n=6)
    cfg = TrainConfig(epochs=1, batch_size=8, seed=0, threads=1, progress=False)
    run, data = tmp_path / "run", {"cache_key": "A"}
    assert not _train_or_reuse(cfg, tr, va, 60.0, run, data)["reused"]
    assert _train_or_reuse(replace(cfg, threads=2), tr, va, 60.0, run, data)["reused"]
    assert not _train_or_reuse(cfg, tr, va, 60.0, run, {"cache_key": "B"})["reused"]        # other data
    assert not _train_or_reuse(replace(cfg, lr=5e-4), tr, va, 60.0, run, {"cache_key": "B"})["reused"]
    assert _train_or_reuse(replace(cfg, lr=5e-4), tr, va, 60.0, run, {"cache_key": "B"})["reused"]
    assert not _train_or_reuse(replace(cfg, lr=5e-4), tr, va, 60.0, run, {"cache_key": "B"},
                               may_reuse=False)["reused"]


def test_a_fine_tune_is_reused_by_its_init_checkpoints_content_not_its_path(tmp_path):
    """A work dir copied elsewhere keeps its fine-tunes: the --init path there differs, its bytes do not (the
    thirty-second session's copied seed-1 work dir trained its fine-tune again); other bytes train it again."""
    import shutil
    from dataclasses import replace

    from lagat.reproduce import _train_or_reuse
    from lagat.synthetic import synthetic_scenes
    from lagat.train import TrainConfig

    tr, va = synthetic_scenes(16, seed=1, n=6), synthetic_scenes(4, seed=2, n=6)
    pre = TrainConfig(epochs=1, batch_size=8, seed=0, threads=1, progress=False)
    data = {"cache_key": "A"}
    init = _train_or_reuse(pre, tr, va, 60.0, tmp_path / "pre", data)["best"]
    other = _train_or_reuse(replace(pre, seed=1), tr, va, 60.0, tmp_path / "pre1", data)["best"]
    moved = tmp_path / "moved" / "best.pt"
    moved.parent.mkdir()
    shutil.copyfile(init, moved)
    ft = replace(pre, stage="finetune", lr=3e-4, init=str(init))
    run = tmp_path / "ft"
    assert not _train_or_reuse(ft, tr, va, 60.0, run, data)["reused"]
    assert _train_or_reuse(replace(ft, init=str(moved)), tr, va, 60.0, run, data)["reused"]
    assert not _train_or_reuse(replace(ft, init=str(other)), tr, va, 60.0, run, data)["reused"]


def test_a_damaged_stored_run_is_trained_again_saying_what_is_damaged(tmp_path, capsys):
    """A status.json cut short read as "stored run has other settings, data or initialisation"."""
    from lagat.reproduce import _train_or_reuse
    from lagat.synthetic import synthetic_scenes
    from lagat.train import TrainConfig

    tr, va = synthetic_scenes(16, seed=1, n=6), synthetic_scenes(4, seed=2, n=6)
    cfg = TrainConfig(epochs=1, batch_size=8, seed=0, threads=1, progress=False)
    run, data = tmp_path / "run", {"cache_key": "A"}
    _train_or_reuse(cfg, tr, va, 60.0, run, data)
    status = run / "status.json"
    status.write_text(status.read_text()[:30])
    capsys.readouterr()
    assert not _train_or_reuse(cfg, tr, va, 60.0, run, data)["reused"]
    assert f"{run}: stored run not reused ({status}: not valid JSON (" in capsys.readouterr().err
    assert _train_or_reuse(cfg, tr, va, 60.0, run, data)["reused"]       # trained again: whole files


def _sample_recordings(data) -> None:
    """The shared sample as every recording; the pre-training pair must be two different recordings, so the
    i80 copy's clock is shifted by one hour."""
    for s in ("us101", "sqm_w1", "sqm_w2"):
        (data / s).mkdir(parents=True)
        (data / s / "NGSIM.csv").symlink_to(SAMPLE)
    (data / "i80").mkdir()
    df = pd.read_csv(SAMPLE)
    df["Global_Time"] += 3_600_000
    df.to_csv(data / "i80" / "NGSIM.csv", index=False)


@pytest.mark.skipif(not SAMPLE.is_file(), reason="shared NGSIM sample not available")
def test_ablations_alone_need_their_own_out_dir(tmp_path):
    """``--models`` without lagat (an ablation trained at another budget) writes only its own checkpoints, and
    only into a named ``--out``: the default results/reference keeps its LA-GAT checkpoint."""
    with pytest.raises(SystemExit):
        main(["--models", "lstm"])
    data, out = tmp_path / "data", tmp_path / "ref"
    _sample_recordings(data)
    assert main(["--quick", "--models", "lstm", "--data-dir", str(data), "--work-dir", str(tmp_path / "runs"),
                 "--out", str(out), "--stride", "20", "--cache-dir", str(tmp_path / "cache"), "--threads", "1"]) == 0
    res = json.loads((out / "results.json").read_text())
    for setting in res["settings"].values():
        assert set(setting["predictors"]) == {"lstm", "cv", "ca"}
    assert sorted(p.name for p in out.glob("*.pt")) == ["lstm_finetuned.pt"]
    assert "LSTM-only trainable parameters:" in (out / "results.md").read_text()
    # results.json keeps the loss curves' histories: the figure is drawn again from it alone, byte for byte
    from lagat.plots import loss_curves
    assert list(res["loss_histories"]) == ["pre-train (LSTM-only)", "fine-tune (LSTM-only)"]
    again = loss_curves(res["loss_histories"], tmp_path / "loss_curves.png")
    assert again.read_bytes() == (out / "loss_curves.png").read_bytes()


@pytest.mark.skipif(not SAMPLE.is_file(), reason="shared NGSIM sample not available")
def test_the_header_gives_the_threads_the_reused_runs_trained_with(tmp_path):
    """A call with --threads 1 that reused runs trained with 2 threads said '× 1 thread(s)' of them: results.md
    and results.json now give each run's own thread counts (its metrics rows), and the header says they differ."""
    import torch

    data, out = tmp_path / "data", tmp_path / "ref"
    _sample_recordings(data)
    argv = ["--quick", "--models", "lstm", "--data-dir", str(data), "--work-dir", str(tmp_path / "runs"),
            "--out", str(out), "--stride", "60", "--pretrain-stride", "60", "--cache-dir", str(tmp_path / "cache"),
            "--threads"]
    before = torch.get_num_threads()
    try:
        assert main(argv + ["2"]) == 0
        md = (out / "results.md").read_text()
        assert "× 2 thread(s); cv_residual" in md and "| Training run | epochs | threads | wall (s) |" in md
        assert "| finetune/lstm | 1 | 2 |" in md
        assert main(argv + ["1"]) == 0
    finally:
        torch.set_num_threads(before)          # reproduce sets this process's threads
    md = (out / "results.md").read_text()
    assert "× 1 thread(s) in this call; its training runs' epochs trained with 2 (per run" in md, md[:900]
    assert "| pretrain/lstm | 1 | 2 |" in md and "| finetune/lstm | 1 | 2 |" in md and "(reused)" in md
    summary = json.loads((out / "results.json").read_text())["summary"]
    assert summary["threads"] == 1 and {k: v["threads"] for k, v in summary["training"].items()} == {
        "pretrain/lstm": [2], "finetune/lstm": [2]}


@pytest.mark.skipif(not SAMPLE.is_file(), reason="shared NGSIM sample not available")
def test_parallel_chains_train_the_same_models_as_one_process(tmp_path):
    """``--jobs 2`` trains each kind's pre-train + fine-tune chain in its own process, loading the data
    there; the checkpoints equal those of the same chains trained one after another in this process."""
    import torch

    from lagat.reproduce import QUICK, DataSpec, train_chains

    sample = str(SAMPLE)
    pre = DataSpec((sample,), 20, "70/15/15", 0, None, str(tmp_path / "cache"))
    r_max = pre.load().r_max
    fine = DataSpec((sample,), 20, "70/30", 0, r_max, str(tmp_path / "cache"))
    common = dict(seed=0, batch_size=16, cv_residual=False, lambda_ttc=0.0, threads=1)
    runs = {jobs: train_chains(("nolane", "lstm"), jobs, pre, fine, QUICK, common, tmp_path / f"j{jobs}", "")
            for jobs in (1, 2)}
    assert set(runs[1]) == set(runs[2]) == {"pretrain/nolane", "finetune/nolane", "pretrain/lstm", "finetune/lstm"}
    for name in runs[1]:
        a, b = (torch.load(runs[j][name]["best"], weights_only=True)["state_dict"] for j in (1, 2))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
        assert runs[1][name]["history"][-1]["val_total"] == runs[2][name]["history"][-1]["val_total"]


def test_pretrain_duration_lengthens_only_the_pretraining_recordings():
    plan = plan_from_args(build_parser().parse_args(["--pretrain-duration", "3600"]))
    durations = {r.scenario: r.duration_s for r in plan.recordings}
    assert durations == {"us101": 3600, "i80": 3600, "sqm_w1": 333, "sqm_w2": 400}
    assert {r.folder for r in plan.recordings} >= {"us101-s1-d3600", "i80-s2-d3600"}   # recorded apart from 1800 s
    with pytest.raises(SystemExit):
        main(["--pretrain-duration", "0"])


@pytest.mark.parametrize("argv, pattern", [
    (["--pretrain-duration", "nan"], r"--pretrain-duration must be a finite number > 0"),
    (["--pretrain-duration", "inf"], r"--pretrain-duration must be a finite number > 0"),
    (["--lambda-ttc", "nan"], r"--lambda-ttc must be a finite number >= 0"),
    (["--lambda-ttc", "-1"], r"--lambda-ttc must be a finite number >= 0"),
    (["--jobs", "0"], r"--jobs 0: must be >= 1"),
    (["--threads", "-2"], r"--threads -2: must be >= 1"),
])
def test_bad_numbers_are_refused_before_recording(monkeypatch, capsys, argv, pattern):
    """NaN slipped through ``x <= 0`` (it compares false) into the recordings; a NaN / negative λ₂ into training;
    ``--jobs 0`` was silently 1 and ``--threads -2`` torch's error after the recordings: usage errors, exit 2."""
    import lagat.reproduce as rp
    monkeypatch.setattr(rp, "run", lambda *a, **k: pytest.fail("run() reached"))
    with pytest.raises(SystemExit) as exc:
        rp.main(["--quick", *argv])
    assert exc.value.code == 2 and re.search(pattern, capsys.readouterr().err)


@pytest.mark.skipif(not SAMPLE.is_file(), reason="shared NGSIM sample not available")
@pytest.mark.parametrize("how", ["SIGTERM", "Ctrl-C"])
def test_sigterm_or_ctrl_c_stops_the_training_processes_with_their_runs_marked(tmp_path, how):
    """A SIGTERM to lagat.reproduce ended it at once (returncode -15), and its pool's terminate() killed the training
    processes mid-epoch, their status.json not marked interrupted. Now it is Ctrl-C's path: the processes are
    stopped as at Ctrl-C (each run saved and marked interrupted; the queued chain not started), one line, exit 143,
    no process of it left. A terminal's Ctrl-C (SIGINT to the whole foreground group) reached the training
    processes and the parent at once, and the parent's terminate() killed them before they marked their runs:
    the training processes now have a process group of their own and get the SIGINT once, from the parent. Killed
    by terminate(), a training process also left tqdm's lock to the resource tracker, whose leaked-semaphore
    warning followed the last line (at Ctrl-C and at SIGTERM alike); they now exit on their own."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from processes import output_until, session_state
    signum = signal.SIGTERM if how == "SIGTERM" else signal.SIGINT
    data, runs = tmp_path / "data", tmp_path / "runs"
    _sample_recordings(data)
    proc = subprocess.Popen([sys.executable, "-m", "lagat.reproduce", "--quick", "--jobs", "2", "--pretrain-epochs",
                             "50", "--threads", "1", "--stride", "20", "--data-dir", str(data), "--work-dir", str(runs),
                             "--out", str(tmp_path / "ref"), "--cache-dir", str(tmp_path / "cache")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        seen = output_until(proc, " epoch 1: ", timeout=180, count=2)    # both processes in their 50 epochs
        if how == "SIGTERM":
            os.kill(proc.pid, signum)
        else:                                               # a terminal's Ctrl-C: the whole foreground group
            os.killpg(proc.pid, signum)
        _, err = proc.communicate(timeout=90)
    finally:
        proc.kill()
    err = seen + err.decode()
    assert proc.returncode == 128 + signum and "Traceback" not in err, (proc.returncode, err[-3000:])
    assert err.splitlines()[-1] == f"interrupted ({how}): finished training runs are kept and reused on the next " \
                                   "call", err[-3000:]               # the last line: no leaked-semaphore warning
    started = sorted(p.name for p in runs.iterdir())
    assert started == ["pretrain-lagat", "pretrain-nolane"], started      # two processes; lstm's chain queued
    for name in started:
        assert json.loads((runs / name / "status.json").read_text())["interrupted"] is True, name
    assert not list(runs.glob("*/.*.tmp"))
    deadline = time.time() + 10                          # the pool's resource tracker ends just after it
    while session_state(proc.pid) == "alive" and time.time() < deadline:
        time.sleep(0.2)
    assert session_state(proc.pid) == "gone"
