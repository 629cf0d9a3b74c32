"""Checks the command lines share: a count flag below 1 is a usage error (exit 2) naming the flag, before any work;
Ctrl-C is one line saying what was done, exit 130 (another signal that stopped the work: 128 + its number).

Each CLI had its own copy of this loop; a count of 0 or less otherwise ends in a traceback far from the flag (an
empty median, a division by zero, ``range`` of nothing) or is silently replaced (``max(1, K)``)."""
from __future__ import annotations

import argparse
import contextlib
import signal
import sys


def refuse_below_one(parser: argparse.ArgumentParser, args: argparse.Namespace, *flags: str) -> None:
    """``parser.error`` for the first of ``flags`` (argparse dest names; None = not given, allowed) set below 1."""
    for flag in flags:
        value = getattr(args, flag)
        if value is not None and value < 1:
            parser.error(f"--{flag.replace('_', '-')} {value}: must be >= 1")


def interrupted(done: str, signum: int = signal.SIGINT) -> int:
    """Print Ctrl-C's one line (``done``: what was measured or written, and what not) and return 130, the shell's
    code for SIGINT: the benchmarks' Ctrl-C was a KeyboardInterrupt traceback that said neither. Another signal
    ``signum`` that stopped the work (sweep_bench's SIGTERM / SIGHUP) is named instead, and its code 128 + signum
    returned (what the shell reports for a CLI that signal ends)."""
    name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
    with contextlib.suppress(OSError):      # a closed terminal (its SIGHUP) refuses the line
        print(f"interrupted ({name}): {done}", file=sys.stderr)
    return 128 + signum
