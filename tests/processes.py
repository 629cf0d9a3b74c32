"""Test helper: whether a process of a session is left (the signal tests start the CLI in a session of its own)."""
from __future__ import annotations

import os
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
