"""Training: the loss goes down, seeded runs repeat, resume equals an uninterrupted run, finetune freezes
the encoder, outputs (log, checkpoints, status) are written."""
import json
from dataclasses import replace
import re

import pytest
import torch

from lagat.checkpoint import CheckpointError, load_checkpoint
from lagat.train import TrainConfig, main, train
from lagat.synthetic import synthetic_scenes


def _data():
    return (synthetic_scenes(24, seed=1, accel_std=0.5, drift=0.4, n=8),
            synthetic_scenes(6, seed=2, accel_std=0.5, drift=0.4, n=8))


def _cfg(**kw):
    base = dict(epochs=3, batch_size=8, seed=0, threads=1, progress=False)
    base.update(kw)
    return TrainConfig(**base)


def test_the_epoch_bar_is_drawn_on_a_terminal_only_and_the_epoch_line_always(tmp_path, capsys, monkeypatch):
    """The bar was written wherever stderr went: a batch log got carriage-return garbage (``\\r pretrain lagat epoch
    1/1: 0%| ...``), unlike lagat.evaluate's and the dataset loader's; now on a terminal only (here a pseudo-terminal).
    The plain line per epoch, which batch logs rely on, is written either way."""
    from processes import terminal_stderr, written
    tr, va = _data()
    train(_cfg(epochs=1, progress=True), tr, va, 60.0, tmp_path / "log")
    err = capsys.readouterr().err                                   # pytest's capture: not a terminal
    assert "\r" not in err and "epoch 1/1" not in err and "[pretrain lagat] epoch 1: train" in err
    with terminal_stderr(monkeypatch) as (leader, tty):
        train(_cfg(epochs=1, progress=True), tr, va, 60.0, tmp_path / "tty")
        tty.flush()
        seen = written(leader)
    assert "pretrain lagat epoch 1/1:" in seen and "[pretrain lagat] epoch 1: train" in seen


def test_tiny_training_lowers_loss_and_writes_outputs(tmp_path):
    tr, va = _data()
    res = train(_cfg(epochs=4), tr, va, r_max=60.0, out_dir=tmp_path, provenance={"files": ["synthetic"]})
    h = res.history
    assert len(h) == 4 and not res.partial
    assert h[-1]["train_total"] < h[0]["train_total"]
    assert h[-1]["val_total"] < h[0]["val_total"]
    assert min(r["val_total"] for r in h) == pytest.approx(res.best_val)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4]
    assert (tmp_path / "metrics.csv").read_text().startswith("epoch,")
    assert json.loads((tmp_path / "status.json").read_text())["partial"] is False
    model, ck = load_checkpoint(res.best_path)
    assert ck["r_max"] == 60.0 and ck["provenance"]["files"] == ["synthetic"]
    assert ck["training"]["best_val"] == pytest.approx(res.best_val)


def test_same_seed_same_numbers_and_resume_matches(tmp_path):
    tr, va = _data()
    full = train(_cfg(), tr, va, 60.0, tmp_path / "a")
    again = train(_cfg(), tr, va, 60.0, tmp_path / "b")
    assert [r["val_total"] for r in full.history] == [r["val_total"] for r in again.history]
    # "interrupted" after 2 epochs, then resumed to 3
    first = train(_cfg(epochs=2), tr, va, 60.0, tmp_path / "c")
    resumed = train(_cfg(), tr, va, 60.0, tmp_path / "c", resume=True)
    assert len(resumed.history) == 3
    assert resumed.wall_s > first.wall_s      # the kept epochs' time counts: a resumed run reports all of it
    assert resumed.history[-1]["val_total"] == full.history[-1]["val_total"]     # bit for bit, same threads
    a, _ = load_checkpoint(full.last_path)
    c, _ = load_checkpoint(resumed.last_path)
    assert all(torch.equal(a.state_dict()[k], v) for k, v in c.state_dict().items())


def test_each_epoch_records_the_torch_threads_it_trained_with(tmp_path):
    """The thread count changes a run's float sums (another --threads gives other weights) and --resume may
    take another one, which the config does not keep (None for the default, $LAGAT_THREADS or all cores): the
    log and the checkpoint say which epochs trained with how many threads."""
    tr, va = _data()
    train(_cfg(epochs=2, threads=1), tr, va, 60.0, tmp_path)
    res = train(_cfg(threads=2), tr, va, 60.0, tmp_path, resume=True)
    assert [r["threads"] for r in res.history] == [1, 1, 2]
    _, ck = load_checkpoint(res.last_path)
    assert [r["threads"] for r in ck["training"]["history"]] == [1, 1, 2]
    assert (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")[:3] == ["epoch", "lr", "threads"]


def test_finetune_freezes_encoder_and_keeps_normalisation(tmp_path):
    tr, va = _data()
    pre = train(_cfg(epochs=1), tr, va, 60.0, tmp_path / "pre")
    before, _ = load_checkpoint(pre.best_path)
    ft = train(_cfg(stage="finetune", init=str(pre.best_path), epochs=2, lr=3e-4), tr[:12], va, 60.0,
               tmp_path / "ft")
    after, _ = load_checkpoint(ft.best_path)
    sb, sa = before.state_dict(), after.state_dict()
    assert all(torch.equal(sb[k], sa[k]) for k in sb if k.startswith("encoder.") or k.startswith("normaliser."))
    assert any(not torch.equal(sb[k], sa[k]) for k in sb if k.startswith("gat.") or k.startswith("heads."))


def test_lambda_ttc_and_ablation_models_train(tmp_path):
    tr, va = _data()
    for kind in ("lstm", "nolane"):
        res = train(_cfg(epochs=1, model=kind, lambda_ttc=1.0), tr, va, 60.0, tmp_path / kind)
        assert "train_ttc" in res.history[0]
        assert load_checkpoint(res.best_path)[0].config.kind == kind


def test_bad_configuration_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="--init"):
        TrainConfig(stage="finetune")
    with pytest.raises(ValueError, match="no validation scenes"):
        train(_cfg(), _data()[0], [], 60.0, tmp_path)
    assert main(["finetune", "--data", "x.txt"]) == 2


def test_resume_with_other_settings_or_data_is_refused(tmp_path):
    """A resumed run must be the run it continues: other settings would be claimed by its log and checkpoint
    while the optimizer state kept the stored ones; other data would mix two datasets under one provenance."""
    tr, va = _data()
    train(_cfg(epochs=1), tr, va, 60.0, tmp_path, provenance={"cache_key": "A"})
    with pytest.raises(CheckpointError, match=r"other settings .*'lr': \(0\.001, 0\.5\)"):
        train(_cfg(epochs=2, lr=0.5), tr, va, 60.0, tmp_path, provenance={"cache_key": "A"}, resume=True)
    with pytest.raises(CheckpointError, match=r"other settings .*'model': \('lagat', 'lstm'\)"):
        train(_cfg(epochs=2, model="lstm"), tr, va, 60.0, tmp_path, provenance={"cache_key": "A"}, resume=True)
    with pytest.raises(CheckpointError, match="other data"):
        train(_cfg(epochs=2), tr, va, 60.0, tmp_path, provenance={"cache_key": "B"}, resume=True)
    res = train(_cfg(epochs=2, threads=2), tr, va, 60.0, tmp_path, provenance={"cache_key": "A"}, resume=True)
    assert len(res.history) == 2                             # more epochs and other threads: allowed


def test_resume_with_a_damaged_status_json_names_it(tmp_path):
    """status.json (the kept epochs' wall time) cut short: the resume said "Expecting value: line 1 column 1"
    and no file; the checkpoints stay as they were."""
    tr, va = _data()
    train(_cfg(epochs=1), tr, va, 60.0, tmp_path)
    status = tmp_path / "status.json"
    status.write_text(status.read_text()[:40])
    last = (tmp_path / "last.pt").read_bytes()
    with pytest.raises(ValueError, match=f"{re.escape(str(status))}: not valid JSON"):
        train(_cfg(epochs=2), tr, va, 60.0, tmp_path, resume=True)
    assert (tmp_path / "last.pt").read_bytes() == last


def test_cli_errors_are_one_line_and_zero_is_not_the_default(tmp_path, capsys):
    """Errors raised while training (a short file, a missing resume state) are ``error:`` lines with exit status
    2, not tracebacks (a zero epoch count, a usage error: test_bad_input's counts below one)."""
    from fixtures_data import NGSIM_SAMPLE
    short = tmp_path / "short.csv"
    short.write_text("".join(NGSIM_SAMPLE.read_text().splitlines(keepends=True)[:21]))   # 20 rows: no window
    cache = ["--cache-dir", str(tmp_path / "cache"), "--threads", "1", "--no-progress"]
    for args, pattern in ((["--data", str(short)], r"short\.csv: (no training scenes|cannot compute R_max)"),
                          (["--data", str(NGSIM_SAMPLE), "--resume"], r"last\.pt does not exist")):
        assert main(["pretrain", *args, "--out", str(tmp_path / "t"), *cache]) == 2
        err = capsys.readouterr().err
        assert re.search(pattern, err) and "Traceback" not in err, err


def test_the_cli_caches_its_dataset_in_the_users_cache_not_the_working_directory(tmp_path, monkeypatch):
    """--cache-dir's default was .cache/lagat under the working directory: the same training started from two
    folders built two caches and left a .cache/ in the user's folder. Now $LAGAT_CACHE_DIR, else the user's
    cache folder (lagat.cache.dataset_cache_dir)."""
    from fixtures_data import NGSIM_SAMPLE
    monkeypatch.setenv("LAGAT_CACHE_DIR", str(tmp_path / "cache"))
    for k, cwd in enumerate((tmp_path / "a", tmp_path / "b")):
        cwd.mkdir()
        monkeypatch.chdir(cwd)
        assert main(["pretrain", "--data", str(NGSIM_SAMPLE), "--epochs", "1", "--out", str(tmp_path / f"t{k}"),
                     "--threads", "1", "--no-progress"]) == 0
        assert not list(cwd.iterdir())
    assert len(list((tmp_path / "cache").glob("scenes-*.pt"))) == 1


def test_reader_options_reach_the_dataset_and_its_provenance(tmp_path):
    """What ``lagat.data inspect`` can tell the readers (feet, drop bad rows, quality filter), training can too."""
    from fixtures_data import NGSIM_SAMPLE
    out = tmp_path / "t"
    assert main(["pretrain", "--data", str(NGSIM_SAMPLE), "--on-bad", "drop", "--epochs", "1", "--out", str(out),
                 "--cache-dir", str(tmp_path / "cache"), "--threads", "1", "--no-progress"]) == 0
    _, ck = load_checkpoint(out / "best.pt")
    assert ck["provenance"]["settings"]["reader_options"] == {"on_bad": "drop"}


def test_each_epoch_logs_the_learning_rate_it_trained_at(tmp_path):
    """ReduceLROnPlateau (patience 0) steps after validation: the row is the epoch's own rate, not the next's."""
    tr = synthetic_scenes(48, seed=1, accel_std=0.5, drift=0.3)
    va = synthetic_scenes(16, seed=2, accel_std=3.0, drift=2.0)
    h = train(_cfg(epochs=6, batch_size=16, patience=0, lr=3e-3), tr, va, 60.0, tmp_path).history
    lr, best = 3e-3, float("inf")
    for row in h:
        assert row["lr"] == pytest.approx(lr), (row["epoch"], row["lr"], lr)
        if row["val_total"] < best * (1 - 1e-4):       # the scheduler's default relative threshold
            best = row["val_total"]
        else:
            lr *= 0.5
    assert lr < 3e-3, "the rate was cut at least once, so the check above is not vacuous"


def test_a_fresh_start_leaves_no_earlier_checkpoint_to_be_resumed(tmp_path, capsys):
    """Training again into a folder (no --resume) that fails in its first epoch must not leave the earlier run's
    last.pt / best.pt there: a later --resume (or lagat.reproduce's reuse) would take them for this run's. That
    they are replaced is said (they went without a word)."""
    tr, va = _data()
    train(_cfg(epochs=1), tr, va, 60.0, tmp_path)
    assert (tmp_path / "last.pt").is_file() and (tmp_path / "best.pt").is_file()
    assert "earlier training run" not in capsys.readouterr().err
    with pytest.raises(Exception):
        train(_cfg(epochs=1), tr, [object()], 60.0, tmp_path)       # fails at its first validation
    assert not (tmp_path / "last.pt").exists() and not (tmp_path / "best.pt").exists()
    assert capsys.readouterr().err == (f"note: {tmp_path} held an earlier training run; its checkpoints are replaced "
                                       "by this run's (--resume continues one)\n")


def test_resume_from_another_init_checkpoint_at_the_same_path_is_refused(tmp_path):
    """A fine-tune resumed after its pre-training was redone into the same file would mix two initialisations."""
    tr, va = _data()
    pre = train(_cfg(epochs=1), tr, va, 60.0, tmp_path / "pre")
    ft = _cfg(stage="finetune", init=str(pre.best_path), epochs=1, lr=3e-4)
    train(ft, tr, va, 60.0, tmp_path / "ft")
    train(_cfg(epochs=2, seed=5), tr, va, 60.0, tmp_path / "pre")      # the pre-training redone, same path
    with pytest.raises(CheckpointError, match=r"fine-tuned from another --init checkpoint"):
        train(replace(ft, epochs=2), tr, va, 60.0, tmp_path / "ft", resume=True)


def test_the_cli_says_what_the_data_report_notes(tmp_path, capsys):
    """An NGSIM-layout file of a site the readers do not know has no merge-lane information: a model trained on it
    has no merging edges, so training says so (as ``lagat.data inspect`` does)."""
    from lagat.bench import synthetic_traffic, write_ngsim_txt
    data = tmp_path / "mysite_seed1.txt"
    write_ngsim_txt(synthetic_traffic(30, frames=300, seed=4), data)
    assert main(["pretrain", "--data", str(data), "--epochs", "1", "--out", str(tmp_path / "t"), "--threads", "1",
                 "--no-progress", "--cache-dir", str(tmp_path / "cache")]) == 0
    assert "note: no merge-lane information for mysite" in capsys.readouterr().err


def test_a_recording_too_short_for_a_window_is_refused_for_that_even_with_no_validation_part(tmp_path, capsys):
    """A 6 s recording of four vehicles (sim_bridge.record --duration 6 of a quiet road) gave the validation part
    no vehicle with a scene; the error blamed the split ("the split gave the validation part no samples")
    instead of the recording's length."""
    from fixtures_data import ute_frame, write_csv
    short = [dict(id=i + 1, x0=10.0 + 25.0 * i, v=20.0, lane=1 + i % 2, y=1.8 + 3.6 * (i % 2), n=144)
             for i in range(4)]
    data = write_csv(ute_frame(short), tmp_path / "short6s.csv")
    rc = main(["pretrain", "--data", str(data), "--epochs", "1", "--out", str(tmp_path / "t"),
               "--cache-dir", str(tmp_path / "cache"), "--threads", "1", "--no-progress"])
    last = capsys.readouterr().err.splitlines()[-1]
    assert rc == 2 and "short6s.csv: no training target has a full 5 s future (the longest has 2.9 s)" in last, last


def test_a_recording_without_any_leader_says_so_in_the_clis_terms(tmp_path, capsys):
    """Two vehicles side by side (a quiet road): the error ended "pass r_max=", an argument of the API that the
    CLI has no flag for."""
    from fixtures_data import ute_frame, write_csv
    alone = [dict(id=i + 1, x0=10.0, v=20.0, lane=1 + i, y=1.8 + 3.6 * i, n=240) for i in range(2)]
    data = write_csv(ute_frame(alone), tmp_path / "quiet.csv")
    rc = main(["pretrain", "--data", str(data), "--epochs", "1", "--out", str(tmp_path / "t"),
               "--cache-dir", str(tmp_path / "cache"), "--threads", "1", "--no-progress"])
    last = capsys.readouterr().err.splitlines()[-1]
    assert rc == 2 and last.startswith(f"error: {data}: cannot compute R_max") and "no training vehicle follows " \
        "another; record more traffic, or fine-tune from a checkpoint (--init)" in last, last


def test_data_without_a_full_5s_future_is_refused_with_the_reason(tmp_path, capsys):
    """A recording shorter than one window (3 s of history + 5 s of future) used to train without a word: the
    masked futures gave the 5 s head no target and the log an ``ADE@5s nan``. It is an ``error:`` line that
    says why (exit 2), for the training and the validation part alike."""
    from fixtures_data import ute_frame, write_csv
    short = [dict(id=i + 1, x0=10.0 + 25.0 * i, v=20.0, lane=1 + i % 2, y=1.8 + 3.6 * (i % 2), n=144)
             for i in range(12)]                                  # 6 s tracks at 24 fps: 3 s history + 3 s future
    data = write_csv(ute_frame(short), tmp_path / "short6s.csv")
    rc = main(["pretrain", "--data", str(data), "--epochs", "1", "--out", str(tmp_path / "t"),
               "--cache-dir", str(tmp_path / "cache"), "--threads", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err, err
    assert re.search(r"short6s\.csv: no training target has a full 5 s future \(the longest has 2\.\d s\).*"
                     r"3 s of history and 5 s of future", err), err
    tr, va = _data()
    with pytest.raises(ValueError, match="no validation target has a full 5 s future"):
        train(_cfg(epochs=1), tr, synthetic_scenes(4, seed=3, n=6, fut_valid=30), 60.0, tmp_path / "v")


def test_sigterm_mid_training_takes_the_ctrl_c_path(tmp_path):
    """The SIGTERM of `kill`, `timeout` or a batch scheduler ended lagat.train at once (returncode -15): no line,
    status.json not marked interrupted. Now it is Ctrl-C's path: the epochs done saved, the status interrupted,
    one line, exit 143, and the run resumes from its last.pt."""
    import os
    import signal
    import subprocess
    import sys
    from fixtures_data import NGSIM_SAMPLE
    from processes import output_until
    out = tmp_path / "t"
    common = ["pretrain", "--data", str(NGSIM_SAMPLE), "--out", str(out), "--threads", "1", "--no-progress",
              "--cache-dir", str(tmp_path / "cache")]
    proc = subprocess.Popen([sys.executable, "-m", "lagat.train", *common, "--epochs", "50"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        seen = output_until(proc, "epoch 1: ")           # 50 epochs of ~0.5 s: far from the end
        os.kill(proc.pid, signal.SIGTERM)
        stdout, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    err = seen + err.decode()
    assert proc.returncode == 143 and "Traceback" not in err, (proc.returncode, err)
    status = json.loads((out / "status.json").read_text())
    assert status["partial"] is True and status["interrupted"] is True and 1 <= status["epochs_done"] < 50
    assert err.strip().splitlines()[-1] == (f"interrupted (SIGTERM): {status['epochs_done']} epoch(s) saved in {out} "
                                            "(resume with --resume)")
    assert json.loads(stdout)["partial"] is True and not list(out.glob(".*.tmp"))
    assert main([*common, "--epochs", str(status["epochs_done"] + 1), "--resume"]) == 0
    assert json.loads((out / "status.json").read_text())["epochs_done"] == status["epochs_done"] + 1


def test_a_diverging_training_stops_at_the_first_nan_loss_and_saves_no_nan_checkpoint(tmp_path):
    """A huge --lr made the loss NaN / inf from the second batch on; the run went on to its last epoch, wrote NaN
    weights as last.pt (which --resume continued and every loader refused), no best.pt, and an infinite best loss.
    Now it stops at that batch, naming epoch, batch and --lr, and keeps no checkpoint of NaN weights."""
    tr, va = _data()
    with pytest.raises(ValueError, match=r"loss is (nan|inf) at epoch 1, batch 2 of 3 \(--lr 1000\).*lower --lr"):
        train(_cfg(epochs=2, lr=1e3), tr, va, 60.0, tmp_path)
    assert not (tmp_path / "last.pt").exists() and not (tmp_path / "best.pt").exists()
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["partial"] is True and status["epochs_done"] == 0 and "diverged" in status["diverged"]
