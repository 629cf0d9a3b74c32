"""Checks the command lines share: a count flag below 1 is a usage error (exit 2) naming the flag, before any work, and
so is an output folder that cannot be made (``writable_out``); a write that fails later (a full disk) is one
``error:`` line naming the file, exit 1 (``write_failed``);
Ctrl-C is one line saying what was done, exit 130 (another signal that stopped the work: 128 + its number); a
SIGTERM (``kill``, ``timeout``, a batch scheduler) takes Ctrl-C's path (``stop_signals_interrupt``).

Each CLI had its own copy of this loop; a count of 0 or less otherwise ends in a traceback far from the flag (an
empty median, a division by zero, ``range`` of nothing) or is silently replaced (``max(1, K)``)."""
from __future__ import annotations

import argparse
import contextlib
import re
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

from lagat.atomic import OutputFolderError, WriteError, writable_folder


def refuse_below_one(parser: argparse.ArgumentParser, args: argparse.Namespace, *flags: str) -> None:
    """``parser.error`` for the first of ``flags`` (argparse dest names; None = not given, allowed) set below 1."""
    for flag in flags:
        value = getattr(args, flag)
        if value is not None and value < 1:
            parser.error(f"--{flag.replace('_', '-')} {value}: must be >= 1")


def writable_out(parser: argparse.ArgumentParser, path: str | Path, flag: str = "--out") -> Path:
    """``path`` made and writable (``lagat.atomic.writable_folder``), or its one ``error:`` line naming ``flag``,
    exit 2: the try / except of each CLI that makes one."""
    try:
        return writable_folder(path, flag)
    except OutputFolderError as exc:
        parser.exit(2, f"error: {exc}\n")


def write_failed(exc: WriteError) -> int:
    """A file the command could not write (a full disk, a quota: ``WriteError``, naming the file) as its one
    ``error:`` line, exit 1: it was an OSError traceback that named no file. The atomic writes left any earlier
    file at that path as it was."""
    say(f"error: {exc}", file=sys.stderr)
    return 1


def stop_name(signum: int) -> str:
    """How a line or a ``partial_reason`` names the signal that stopped the work: ``Ctrl-C`` or ``SIGTERM``."""
    return "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name


def stop_signal(name: str) -> int:
    """``stop_name``'s inverse: the signal of ``Ctrl-C`` or ``SIGTERM``."""
    return signal.SIGINT if name == "Ctrl-C" else signal.Signals[name]


def named_signal(reason: str | None) -> int:
    """The signal an ``interrupted (NAME)`` reason names (``stop_name``'s spelling); SIGINT for Ctrl-C or no name."""
    match = re.search(r"interrupted \((SIG[A-Z]+)\)", reason or "")
    return stop_signal(match.group(1)) if match else signal.SIGINT


def say(*args: object, **kwargs: object) -> None:
    """``print``, dropped where a terminal that hung up (its SIGHUP) refuses it: the work's output is on disk by
    then, and the OSError would have cost the exit code (a traceback, exit 1)."""
    with contextlib.suppress(OSError):
        print(*args, **kwargs)


def interrupted(done: str, signum: int = signal.SIGINT) -> int:
    """Print Ctrl-C's one line (``done``: what was measured or written, and what not) and return 130, the shell's
    code for SIGINT: the benchmarks' Ctrl-C was a KeyboardInterrupt traceback that said neither. Another signal
    ``signum`` that stopped the work (a SIGTERM, sweep_bench's SIGHUP) is named instead, and its code 128 + signum
    returned (what the shell reports for a CLI that signal ends)."""
    say(f"interrupted ({stop_name(signum)}): {done}", file=sys.stderr)
    return 128 + signum


class Stopped(KeyboardInterrupt):
    """A stop signal (SIGTERM, SIGHUP) raised as Ctrl-C's KeyboardInterrupt, so that it takes Ctrl-C's path
    (partial output kept and marked); it carries the signal for the line and the exit code. Also raised to pass on
    an interrupt that was caught and turned into partial output, with its signal (SIGINT too)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def signal_of(exc: BaseException) -> int:
    """The signal behind a KeyboardInterrupt: a ``Stopped``'s own, else SIGINT (Ctrl-C)."""
    return exc.signum if isinstance(exc, Stopped) else signal.SIGINT


@contextlib.contextmanager
def stop_signals_interrupt(signals: tuple[int, ...] = (signal.SIGTERM,)) -> Iterator[list[int]]:
    """Meanwhile each of ``signals`` raises ``Stopped``, i.e. takes Ctrl-C's path: by their default action a
    ``kill`` / ``timeout`` / batch scheduler's SIGTERM ended a command at once, a training run without its status
    marked interrupted, an evaluation without its partial results, temp files left behind. Only in the main thread
    (the only one handlers can be set from), and only for a signal nobody handles or ignores (``nohup``'s ignored
    SIGHUP stays ignored). Yields the signals it raised, in order: a library that turns the exception into a
    KeyboardInterrupt of its own (Ray's ``ray.wait``) loses the signal it carried."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def stop(signum: int, frame: object) -> None:
        received.append(signum)
        raise Stopped(signum)

    replaced = [s for s in signals if signal.getsignal(s) is signal.SIG_DFL]
    for s in replaced:
        signal.signal(s, stop)
    try:
        yield received
    finally:
        for s in replaced:
            signal.signal(s, signal.SIG_DFL)
