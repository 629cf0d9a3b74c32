"""A disk that fills up under a command's output: one ``error:`` line naming the file that could not be written, exit
1, earlier files whole and no temp file left — each was an OSError (or, from torch.save, a RuntimeError) traceback,
and a run left a truncated trajectories.parquet under its final name.

The tests that fill a real disk mount a 3 MiB tmpfs, which needs root: they are skipped elsewhere."""
from __future__ import annotations

import errno
import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from fixtures_data import NGSIM_SAMPLE, NO_SPACE
from lagat.atomic import atomic_write, read_json


def _no_space(tmp: str) -> None:
    Path(tmp).write_text("half a fi")
    raise OSError(errno.ENOSPC, NO_SPACE)


def _no_space_in_torch(tmp: str) -> None:
    """As torch.save fails on a full disk: a RuntimeError raised while handling the OSError of its file object."""
    try:
        _no_space(tmp)
    except OSError:
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598")


@pytest.mark.parametrize("write", [_no_space, _no_space_in_torch], ids=["OSError", "torch's RuntimeError"])
def test_a_write_that_fails_names_the_file_and_keeps_the_earlier_one(tmp_path: Path, write: Callable) -> None:
    path = tmp_path / "metrics.json"
    path.write_text("the earlier run's")
    with pytest.raises(OSError) as failed:
        atomic_write(path, write)
    assert str(failed.value) == f"{path}: cannot write ({NO_SPACE})"
    assert path.read_text() == "the earlier run's"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]     # the temp file removed


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Callable[[int], Path]]:
    """A 3 MiB tmpfs for the test, and a function that fills it up to ``kib`` KiB left and returns its folder."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("no tmpfs can be mounted here")

    def leave(kib: int) -> Path:
        (disk / "filler").write_bytes(bytes(shutil.disk_usage(disk).free - kib * 1024))
        return disk
    try:
        yield leave
    finally:
        subprocess.run(["umount", "--lazy", str(disk)], check=False)


def test_a_run_onto_a_full_disk_is_a_write_error_and_a_partial_folder(small_disk) -> None:
    """The trajectories (the run's largest file, written at the end) do not fit: their temp file is removed, not
    moved into place unreadable, and the room it took holds the rest of the folder, metrics.json marked partial.
    (``run`` itself: the CLI refuses a --duration this disk cannot hold before it starts, ``check_room``; its line is
    ``write_failed``'s, as for training below.)"""
    from sim_bridge.run import run
    from sim_bridge.scenario import load_scenario
    out = small_disk(100) / "run"
    trajectories = out / "trajectories.parquet"
    with pytest.raises(OSError) as failed:                       # lagat.atomic.WriteError
        run(load_scenario("sqm_w2").with_overrides(warmup_s=5.0, duration_s=30.0), out, progress=False)
    assert str(failed.value) == f"{trajectories}: cannot write ({NO_SPACE})"
    assert not trajectories.exists() and not list(out.glob(".*.tmp"))
    metrics = read_json(out / "metrics.json")
    assert metrics["partial"] and metrics["partial_reason"] == str(failed.value)
    # SUMO writes on silently where its outputs cannot be written: a file without its closing tag is named
    from sim_bridge.simulation import cut_short_outputs
    assert cut_short_outputs(out) == []
    ssm = out / "ssm.xml"
    ssm.write_bytes(ssm.read_bytes()[:-12])
    assert cut_short_outputs(out) == [ssm]


def test_training_onto_a_full_disk_warns_for_the_cache_and_is_one_error_line(small_disk, capsys) -> None:
    """The dataset cache that cannot be written is the documented warning (torch.save's RuntimeError was a
    traceback), the checkpoint one error line."""
    from lagat.train import main
    disk = small_disk(100)
    with pytest.warns(UserWarning, match="dataset cache not written"):
        code = main(["pretrain", "--data", str(NGSIM_SAMPLE), "--epochs", "1", "--threads", "1", "--no-progress",
                     "--cache-dir", str(disk / "cache"), "--out", str(disk / "train")])
    assert code == 1
    assert capsys.readouterr().err.splitlines()[-1] == (f"error: {disk / 'train' / 'best.pt'}: cannot write "
                                                        f"({NO_SPACE}); no epoch in {disk / 'train'} to --resume from")
    assert not list(disk.rglob(".*.tmp"))


def test_a_sweep_run_onto_a_full_disk_is_a_failed_row(small_disk) -> None:
    """The run's own error line (here its refusal of a --duration the disk cannot hold) is its row's error; writing
    the run's log into the full folder raised out of ``execute`` (documented never to raise), and the sweep ended
    in a traceback without its table."""
    from sim_bridge.sweep import RunSpec, execute
    root = small_disk(0)
    row = execute(RunSpec("sqm_w2", 1, duration=5.0), str(root))
    assert row["status"] == "failed" and row["error"].startswith("error: --duration 5 s: the run folder would take")
    assert not list(root.rglob(".*.tmp"))


def test_reproduce_onto_a_full_disk_is_one_error_line(small_disk, tmp_path, capsys) -> None:
    """The fine-tuned checkpoint that does not fit in --out: one line naming it, exit 1, no temp file (it was an
    OSError traceback from its copy, a ``.pt.tmp`` left behind); the training runs stay for the next call. The
    earlier results.json there, of the checkpoints being replaced, is removed first (write_outputs' last file)."""
    from lagat.reproduce import main
    from test_reproduce import _sample_recordings
    data, out = tmp_path / "data", small_disk(16) / "ref"
    out.mkdir()
    (out / "results.json").write_text("{}")
    (out.parent / "rest").write_bytes(bytes(shutil.disk_usage(out).free))
    _sample_recordings(data)
    assert main(["--quick", "--models", "lstm", "--data-dir", str(data), "--work-dir", str(tmp_path / "runs"),
                 "--out", str(out), "--stride", "20", "--cache-dir", str(tmp_path / "cache"), "--threads", "1"]) == 1
    assert capsys.readouterr().err.splitlines()[-1] == f"error: {out / 'lstm_finetuned.pt'}: cannot write ({NO_SPACE})"
    assert list(out.iterdir()) == [] and (tmp_path / "runs" / "finetune-lstm" / "best.pt").is_file()


def test_reproduce_with_a_full_data_dir_is_an_error_line_after_the_recorders(small_disk, tmp_path, capsys) -> None:
    """sim_bridge.record refuses the recording its --data-dir has no room for (its own line); lagat.reproduce then
    ended in a CalledProcessError traceback. Now one line naming the recording, exit 1."""
    from lagat.reproduce import main
    data = small_disk(0) / "data"
    with pytest.raises(SystemExit) as stop:
        main(["--quick", "--models", "lstm", "--data-dir", str(data), "--work-dir", str(tmp_path / "runs"),
              "--out", str(tmp_path / "ref"), "--cache-dir", str(tmp_path / "cache")])
    assert stop.value.code == (f"error: sim_bridge.record failed (exit 2) to record us101 into "
                               f"{data / 'us101-s1-d60'}")
