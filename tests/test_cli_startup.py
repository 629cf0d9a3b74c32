"""A CLI's ``--help`` and usage errors answer before it loads torch (seconds of torch_geometric for nothing)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# Run a CLI as `python -m` would, then print which heavy packages it had imported when it exited.
HEAVY_AT_EXIT = """
import runpy, sys
sys.argv = sys.argv[1:]
try:
    runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
finally:
    top = {m.partition(".")[0] for m in sys.modules}
    print("sumo and tables:", sorted(top & {"libsumo", "pandas", "pyarrow"}))
    print("heavy:", sorted(top & {"torch", "torch_geometric", "matplotlib"}))
"""


@pytest.mark.parametrize("cli, args, rc", [
    ("lagat.train", ["--help"], 0),
    ("lagat.train", ["pretrain", "--data", "x.csv", "--model", "gat"], 2),
    ("lagat.evaluate", ["--help"], 0),
    ("lagat.reproduce", ["--help"], 0),
    ("lagat.train_bench", ["--help"], 0),
    ("lagat.bench", ["train", "--help"], 0),
    ("lagat.bench", ["train", "--model", "gat"], 2),
    ("lagat.attention", ["--help"], 0),
    ("lagat.compare", ["--help"], 0),
    ("sim_bridge.pool", ["--help"], 0),
])
def test_help_and_usage_errors_answer_before_torch_loads(cli: str, args: list[str], rc: int) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMP_", "GOMP_"))}
    proc = subprocess.run([sys.executable, "-c", HEAVY_AT_EXIT, cli, *args], cwd=REPO, capture_output=True,
                          text=True, env=env, timeout=120)
    assert proc.returncode == rc, proc.stderr
    assert "usage:" in proc.stdout + proc.stderr
    assert proc.stdout.splitlines()[-1] == "heavy: []"


def test_a_baselines_only_run_never_imports_torch_geometric(tmp_path: Path) -> None:
    """cv and ca read a scene's kinematics only: their run batches the scene fields without PyG, whose import
    (with torch._dynamo under it) took ~3 s of CPU of every such run."""
    proc = subprocess.run([sys.executable, "-c", HEAVY_AT_EXIT, "sim_bridge.run", "--scenario", "sqm_w2",
                           "--warmup", "1", "--duration", "4", "--predictors", "cv,ca", "--no-progress",
                           "--out", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "run" / "metrics.json").is_file()
    assert proc.stdout.splitlines()[-1] == "heavy: ['matplotlib', 'torch']"


def test_run_help_answers_before_sumo_and_pandas_load() -> None:
    """``sim_bridge.run --help`` (and a usage error) imports neither libsumo nor pandas / pyarrow: they took ~0.7 s
    of CPU, ~3 s of wall on the loaded two-core VM, before the usage text."""
    for args, rc in ((["--help"], 0), (["--predict-every", "0", "--scenario", "sqm_w2"], 2)):
        proc = subprocess.run([sys.executable, "-c", HEAVY_AT_EXIT, "sim_bridge.run", *args], cwd=REPO,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == rc, proc.stderr
        assert "usage:" in proc.stdout + proc.stderr
        assert proc.stdout.splitlines()[-2:] == ["sumo and tables: []", "heavy: []"]
