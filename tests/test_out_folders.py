"""Output folders a user gets wrong: every CLI's ``--out`` (and reproduce's ``--data-dir``) at a file, or under one,
is one ``error:`` line naming the flag and the path, exit 2, before any work — each was a FileExistsError /
NotADirectoryError traceback, evaluate's and pool's only after the evaluation or pooling it was to hold."""
from __future__ import annotations

import importlib
from pathlib import Path

import pytest

from fixtures_data import NGSIM_SAMPLE

REPO = Path(__file__).resolve().parent.parent
CHECKPOINT = str(REPO / "results" / "reference" / "lagat_finetuned.pt")

# module, its command line before the output flag, the flag
COMMANDS = [
    ("sim_bridge.run", ["--scenario", "sqm_w2", "--no-predict", "--duration", "5"], "--out"),
    ("sim_bridge.record", ["--scenario", "sqm_w2", "--format", "ute", "--duration", "5"], "--out"),
    ("sim_bridge.sweep", [str(REPO / "scenarios" / "sweeps" / "demo.toml")], "--out"),
    ("sim_bridge.pool", ["{run}"], "--out"),              # a real run folder: the runs are checked first
    ("lagat.train", ["pretrain", "--data", str(NGSIM_SAMPLE), "--epochs", "1"], "--out"),
    ("lagat.evaluate", ["--checkpoint", CHECKPOINT, "--data", str(NGSIM_SAMPLE)], "--out"),
    ("lagat.reproduce", ["--quick"], "--data-dir"),
]


@pytest.fixture(scope="module")
def scored_run(tmp_path_factory) -> Path:
    """A real closed-loop run folder with scored predictions (5 s measured after 5 s of warm-up), for the pool."""
    from sim_bridge.run import main as run_main
    out = tmp_path_factory.mktemp("pool") / "run"
    assert run_main(["--scenario", "sqm_w2", "--duration", "5", "--warmup", "5", "--predictors", "cv",
                     "--pipeline", "off", "--no-plots", "--no-progress", "--out", str(out)]) == 0
    return out


def _exit_code(module: str, argv: list[str]) -> int:
    """The exit status of ``python -m module argv`` run in this process (parser errors raise SystemExit)."""
    try:
        return importlib.import_module(module).main(argv)
    except SystemExit as stop:
        return stop.code


@pytest.mark.parametrize("under", [False, True], ids=["a file", "under a file"])
@pytest.mark.parametrize("module, argv, flag", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_an_output_folder_that_cannot_be_made_is_one_error_line(tmp_path: Path, monkeypatch, capsys, request,
                                                                 module: str, argv: list[str], flag: str,
                                                                 under: bool) -> None:
    if "{run}" in argv:
        argv = [str(request.getfixturevalue("scored_run")) if a == "{run}" else a for a in argv]
    monkeypatch.chdir(tmp_path)         # the default folders of the other flags (reproduce's) land here
    blocker = tmp_path / "notes.txt"
    blocker.write_text("the user's")
    target = blocker / "run" if under else blocker
    assert _exit_code(module, [*argv, flag, str(target)]) == 2
    reason = "cannot make this folder (Not a directory)" if under else "a file, not a folder"
    assert capsys.readouterr().err.splitlines()[-1] == f"error: {flag} {target}: {reason}"
    assert blocker.read_text() == "the user's"


# module, a command line refused for an input (not its output folder), which made its output folders first
REFUSED = [
    ("lagat.evaluate", ["--checkpoint", "no-such.pt", "--data", str(NGSIM_SAMPLE)]),   # default --out results/evaluate
    ("lagat.evaluate", ["--redraw", "no-such.json", "--out", "figures"]),
    ("lagat.reproduce", ["--quick", "--work-dir", "notes.txt/runs"]),                  # after --out and --data-dir
    ("lagat.train", ["pretrain", "--data", "short.csv"]),                              # default --out results/train/…
    ("lagat.train", ["pretrain", "--data", str(NGSIM_SAMPLE), "--resume", "--out", "t"]),
    ("sim_bridge.pool", ["no-such-run", "--out", "pooled"]),
]


@pytest.mark.parametrize("module, argv", REFUSED, ids=["evaluate no checkpoint", "evaluate --redraw no file",
                                                        "reproduce --work-dir under a file", "train too short data",
                                                        "train --resume nothing", "pool no run folder"])
def test_a_refused_command_leaves_no_new_folder(tmp_path: Path, monkeypatch, capsys, module: str,
                                                argv: list[str]) -> None:
    """lagat.evaluate made its (default) --out before the checkpoint or the --redraw file was checked, lagat.train
    before its data was read (or --resume found no last.pt), lagat.reproduce --out and --data-dir before refusing
    --work-dir, sim_bridge.pool its --out before the run folders: each refused command left empty folders behind.
    Now the inputs are checked first."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    (cwd / "notes.txt").write_text("the user's")
    (cwd / "short.csv").write_text("".join(NGSIM_SAMPLE.read_text().splitlines(keepends=True)[:21]))  # no window
    before = sorted(cwd.rglob("*"))
    assert _exit_code(module, argv) == 2            # the dataset cache: $LAGAT_CACHE_DIR (conftest.py), not cwd
    assert capsys.readouterr().err.splitlines()[-1].startswith("error: ")
    assert sorted(cwd.rglob("*")) == before
