"""Test helpers of the signal tests: whether a process of a session is left (they start the CLI in a session of
its own), and a CLI's output up to a line that says where it is; and of the progress-bar tests: stderr on a
pseudo-terminal."""
from __future__ import annotations

import contextlib
import io
import os
import re
import select
import signal
import subprocess
import termios
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Callable, TextIO

import pytest


def hangup_as_default() -> None:
    """A child's ``preexec_fn`` for the tests of SIGHUP's path: a suite started under ``nohup`` (or by a runner
    that ignores SIGHUP) hands its children SIG_IGN, which a run keeps (as it should), so it never hung up."""
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def session_state(sid: int) -> str:
    """"gone" when no process of session ``sid`` is left (a sweep's runs have process groups of their own)."""
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and os.getsid(int(entry.name)) == sid:
                return "alive"
        except OSError:                 # ended meanwhile
            pass
    return "gone"


def output_until(proc: subprocess.Popen, text: str, timeout: float = 120.0, count: int = 1, fd: int | None = None
                 ) -> str:
    """What ``proc`` wrote to its stderr (a binary pipe, or the pseudo-terminal ``fd`` it writes to) until ``text``
    appeared ``count`` times (the rest stays unread, for ``communicate`` / ``read_rest``); an AssertionError with the
    output when it ended or ``timeout`` passed first."""
    return _output_while(proc, lambda seen: seen.count(text.encode()) < count, repr(text), timeout, fd)


def output_until_bar_at(proc: subprocess.Popen, total: int, done: int, fd: int, timeout: float = 120.0) -> str:
    """What ``proc`` wrote to the pseudo-terminal ``fd`` (its bar is drawn on a terminal only) until its progress bar
    (tqdm's ``N/TOTAL [``) showed ``done`` or more of ``total``: steps known done, where a fixed wait might find too
    few on a loaded machine or waste seconds."""
    bar = re.compile(rf"(\d+)/{total} \[".encode())
    return _output_while(proc, lambda seen: all(int(n) < done for n in bar.findall(seen)), f"bar at {done}/{total}",
                         timeout, fd)


def _output_while(proc: subprocess.Popen, more: Callable[[bytes], bool], what: str, timeout: float,
                  fd: int | None) -> str:
    """``output_until``'s reading: ``proc``'s stderr (or ``fd``) while ``more(what was read so far)``."""
    fd = proc.stderr.fileno() if fd is None else fd
    seen, deadline = b"", time.time() + timeout
    while more(seen):
        ready, _, _ = select.select([fd], [], [], max(deadline - time.time(), 0.0))
        chunk = _read(fd) if ready else b""
        if not chunk:
            raise AssertionError(f"no {what} in the output: {seen.decode(errors='replace')[-2000:]}")
        seen += chunk
    return seen.decode(errors="replace")


def read_rest(fd: int) -> bytes:
    """Everything left to read from ``fd`` once its writers have ended."""
    rest = b""
    while chunk := _read(fd):
        rest += chunk
    return rest


def _read(fd: int) -> bytes:
    try:
        return os.read(fd, 65536)
    except OSError:          # a pseudo-terminal whose other end closed reads EIO, not b""
        return b""


@contextlib.contextmanager
def terminal_stderr(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[int, TextIO]]:
    """Meanwhile ``sys.stderr`` is a pseudo-terminal 80 columns wide (a new one is 0 wide: no bar fits); yields its
    leader end (read what was written with ``read_rest`` once the writer is done) and the stream."""
    leader, follower = os.openpty()
    termios.tcsetwinsize(follower, (24, 80))
    try:
        with io.open(follower, "w") as tty, monkeypatch.context() as mp:
            mp.setattr("sys.stderr", tty)
            yield leader, tty
    finally:
        os.close(leader)


def written(leader: int) -> str:
    """What was written to the pseudo-terminal of ``leader`` so far (its writer is still open: no EOF to wait for)."""
    seen = b""
    while select.select([leader], [], [], 0.2)[0] and (chunk := _read(leader)):
        seen += chunk
    return seen.decode(errors="replace")
