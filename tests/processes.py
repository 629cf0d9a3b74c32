"""Test helpers of the signal tests: whether a process of a session is left (they start the CLI in a session of
its own), and a CLI's output up to a line that says where it is."""
from __future__ import annotations

import os
import select
import subprocess
import time
from pathlib import Path


def session_state(sid: int) -> str:
    """"gone" when no process of session ``sid`` is left (a sweep's runs have process groups of their own)."""
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and os.getsid(int(entry.name)) == sid:
                return "alive"
        except OSError:                 # ended meanwhile
            pass
    return "gone"


def output_until(proc: subprocess.Popen, text: str, timeout: float = 120.0, count: int = 1) -> str:
    """What ``proc`` wrote to its stderr (a binary pipe) until ``text`` appeared ``count`` times (the rest stays in
    the pipe, for ``communicate``); an AssertionError with the output when it ended or ``timeout`` passed first."""
    fd, seen, deadline = proc.stderr.fileno(), b"", time.time() + timeout
    while seen.count(text.encode()) < count:
        ready, _, _ = select.select([fd], [], [], max(deadline - time.time(), 0.0))
        chunk = os.read(fd, 65536) if ready else b""
        if not chunk:
            raise AssertionError(f"no {text!r} in the output: {seen.decode(errors='replace')[-2000:]}")
        seen += chunk
    return seen.decode(errors="replace")
