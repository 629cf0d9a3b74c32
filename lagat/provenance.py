"""What produced a result: command, software versions, git commit, digests of the input files.

Figures depend on the SUMO and torch versions as much as on the code, so every run folder and evaluation
output records them (``provenance.json``). Nothing here fails a run: a missing git or package is recorded
as null.
"""
from __future__ import annotations

import hashlib
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

PROJECT = "lagat-merge-testbed"
PACKAGES = (PROJECT, "torch", "torch_geometric", "numpy", "pandas", "pyarrow", "gymnasium", "eclipse-sumo",
            "libsumo", "sumolib", "traci")
REPO = Path(__file__).resolve().parent.parent


def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_state(path: Path = REPO) -> dict | None:
    """``{commit, dirty}`` of the checkout the code runs from; None outside a git checkout. ``dirty`` means
    edited tracked files outside ``results/`` (a command that rewrites results/reference/ does not count)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(path), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)results"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def file_digest(path: str | Path) -> dict:
    """Path, size and sha256 of an input file (a checkpoint, a scenario, a recording)."""
    p = Path(path)
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return {"path": str(p), "bytes": p.stat().st_size, "sha256": h.hexdigest()}


def start_record() -> dict:
    """UTC time and git state now: taken when a long job starts, so that provenance written at its end names
    the code that ran, not a checkout edited meanwhile."""
    return {"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "git": git_state()}


def cpu_record() -> dict[str, str | None]:
    """The CPU and the SIMD level torch dispatches to: the same seed gives the same weights on one machine
    (tested), but another CPU's kernels round differently and a training run then diverges (measured: the
    λ₂ = 10 variant retrained with the same command, code and data on another VM), so a reader of a result
    needs to know where it was computed. The SIMD level is null in a process that never loaded torch (a run
    without prediction computes nothing with it): importing torch only to ask cost every such run seconds."""
    torch = sys.modules.get("torch")
    model = platform.processor()
    try:
        model = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                      if ln.startswith("model name")), model)
    except OSError:
        pass
    return {"model": model, "torch_capability": torch.backends.cpu.get_cpu_capability() if torch else None}


def provenance(inputs: dict[str, str | Path | None] | None = None, command: list[str] | None = None,
               start: dict | None = None, **extra: object) -> dict:
    """The provenance record: command line (default: this process's), UTC start and git state (``start``,
    default: now), Python / platform / packages, and the digest of each named input file (None stays None:
    e.g. a baseline predictor has no checkpoint)."""
    start = start or start_record()
    return {
        "command": list(command) if command is not None else list(getattr(sys, "orig_argv", sys.argv)),
        "started_utc": start["started_utc"],
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_record(),
        "packages": package_versions(),
        "git": start["git"],
        "inputs": {k: (None if v is None else file_digest(v)) for k, v in (inputs or {}).items()},
        **extra,
    }
