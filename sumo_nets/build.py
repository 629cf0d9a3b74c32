"""Build ``.net.xml`` from a site's plain-XML sources with netconvert, cached by a hash of the inputs.

Built nets are never edited by hand: the cache key covers the sources, the netconvert options and the
netconvert version, so a changed source (or tool) rebuilds. Writes are atomic (temp file + os.replace), so
two processes building the same site at once both end with a complete file.

CLI: ``python -m sumo_nets.build [SITE ...]`` builds the named sites (all by default) and prints the paths.
"""
from __future__ import annotations

import argparse
import functools
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from xml.etree import ElementTree

from lagat.cache import user_cache_dir

SOURCE_DIR = Path(__file__).resolve().parent
BUILD_DIR = SOURCE_DIR / "_build"
SITES: tuple[str, ...] = ("sqm_w1", "sqm_w2", "us101", "i80")
# Keep the sources' frame (x along the mainline from 0); no automatic junction joins or ramp guessing, so
# the built net is exactly what the sources say.
NETCONVERT_OPTIONS: tuple[str, ...] = (
    "--offset.disable-normalization", "true",
    "--no-turnarounds", "true",
    "--junctions.join", "false",
    "--ramps.guess", "false",
    "--geometry.remove", "false",
)


class NetBuildError(RuntimeError):
    """netconvert failed or a site is unknown; the message carries netconvert's own output."""


def site_sources(site: str, source_dir: Path = SOURCE_DIR) -> dict[str, Path]:
    """The nodes/edges/connections files of a site (connections optional)."""
    folder = source_dir / site
    if not folder.is_dir():
        valid = sorted(p.name for p in source_dir.iterdir() if p.is_dir() and not p.name.startswith("_"))
        raise NetBuildError(f"unknown site {site!r}; valid sites: {', '.join(valid)}")
    files = {"nodes": folder / f"{site}.nod.xml", "edges": folder / f"{site}.edg.xml",
             "connections": folder / f"{site}.con.xml"}
    for kind in ("nodes", "edges"):
        if not files[kind].is_file():
            raise NetBuildError(f"site {site!r}: missing {kind} file {files[kind]}")
    return {k: p for k, p in files.items() if p.is_file()}


def _netconvert() -> str:
    """netconvert on PATH, else the one of the installed eclipse-sumo package (a venv's python run without
    activating the venv has no venv/bin on PATH)."""
    exe = shutil.which("netconvert")
    if exe is None:
        try:
            import sumo
            exe = shutil.which("netconvert", path=str(Path(sumo.SUMO_HOME) / "bin"))
        except ImportError:
            pass
    if exe is None:
        raise NetBuildError("netconvert not found on PATH nor in the eclipse-sumo package (pip install eclipse-sumo)")
    return exe


@functools.lru_cache(maxsize=4)
def _netconvert_version(exe: str) -> str:
    out = subprocess.run([exe, "--version"], capture_output=True, text=True, check=False).stdout
    return out.splitlines()[0] if out else "unknown"


def _cache_key(sources: dict[str, Path], exe: str) -> str:
    h = hashlib.sha256()
    for kind in sorted(sources):
        h.update(kind.encode())
        h.update(sources[kind].read_bytes())
    h.update(" ".join(NETCONVERT_OPTIONS).encode())
    h.update(_netconvert_version(exe).encode())
    return h.hexdigest()[:16]


def _damage(net: Path) -> str | None:
    """Why a cached build is no well-formed XML (cut short by a copy, edited), or None: such a build is made again
    (read as it was, it stopped the run with "--net / the scenario's net must be a SUMO .net.xml", for a site's
    net the user never gave; a few ms to parse)."""
    try:
        ElementTree.parse(net)
    except ElementTree.ParseError as exc:
        return str(exc)
    return None


def user_build_dir() -> Path:
    """Where built nets go when ``sumo_nets/_build/`` cannot be written (a read-only checkout or install):
    ``$XDG_CACHE_HOME/lagat-merge-testbed/_build`` (default ``~/.cache/...``; ``lagat.cache.user_cache_dir``)."""
    return user_cache_dir() / "_build"


def build_net(site: str, source_dir: Path = SOURCE_DIR, build_dir: Path | None = None, force: bool = False) -> Path:
    """Return the built net of ``site``, running netconvert only when the cached build is missing or stale.
    Without ``build_dir`` the cache is ``sumo_nets/_build/``, or ``user_build_dir()`` where that cannot be
    written."""
    sources = site_sources(site, source_dir)
    exe = _netconvert()
    name = f"{site}-{_cache_key(sources, exe)}.net.xml"
    dirs = [build_dir] if build_dir is not None else [BUILD_DIR, user_build_dir()]
    if not force:
        for folder in dirs:
            cached = folder / name
            if cached.is_file():
                damage = _damage(cached)
                if damage is None:
                    return cached
                print(f"warning: {cached}: damaged built net ({damage}); building it again", file=sys.stderr)
                break
    refused = []
    for folder in dirs:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{site}-", suffix=".net.xml", dir=folder)
        except OSError as exc:
            refused.append(f"{folder} ({exc.strerror or exc})")
            continue
        build_dir = folder
        break
    else:
        raise NetBuildError(f"cannot write the built net of site {site!r}: {'; '.join(refused)}")
    target = build_dir / name
    os.close(fd)
    cmd = [exe, "--node-files", str(sources["nodes"]), "--edge-files", str(sources["edges"])]
    if "connections" in sources:
        cmd += ["--connection-files", str(sources["connections"])]
    cmd += [*NETCONVERT_OPTIONS, "--output-file", tmp]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        Path(tmp).unlink(missing_ok=True)
        raise NetBuildError(f"netconvert failed for site {site!r} (exit {proc.returncode}):\n{proc.stderr}{proc.stdout}")
    os.chmod(tmp, 0o644)      # mkstemp's 0600 kept the cache from the other users of a shared checkout
    os.replace(tmp, target)
    for stale in build_dir.glob(f"{site}-*.net.xml"):      # this site's older builds, not site "<site>-x"'s
        if stale != target and re.fullmatch(rf"{re.escape(site)}-[0-9a-f]+\.net\.xml", stale.name):
            stale.unlink(missing_ok=True)
    return target


def build_parser() -> argparse.ArgumentParser:
    """The command line, built apart from ``main`` so that tests/test_docs.py checks the docs' flags against it."""
    parser = argparse.ArgumentParser(prog="python -m sumo_nets.build",
                                     description="Build the SUMO networks of the sites (cached).")
    parser.add_argument("sites", nargs="*", default=list(SITES))
    parser.add_argument("--force", action="store_true", help="rebuild even when the cache is fresh")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for site in args.sites:
        print(build_net(site, force=args.force))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
