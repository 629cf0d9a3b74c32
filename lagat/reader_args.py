"""The reader options a command line can set — shared by ``lagat.data inspect``, ``lagat.train`` and
``lagat.evaluate`` so that data a reader needs told about (feet, bad rows to drop, merge lanes) can be trained
and evaluated on, not only inspected. Light on imports: the training CLI loads the data layer lazily."""
from __future__ import annotations

import argparse

from .formats import ute_field_problem


def lane_number(text: str) -> int:
    """A ``--merge-lanes`` value: lane numbers count from 1 (leftmost), so 0 or a negative one names no lane."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a lane number (an integer >= 1), got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a lane number (an integer >= 1; 1 = leftmost), got {value}")
    return value


def ute_alias(text: str) -> tuple[str, str]:
    """A ``--ute-alias FIELD=COLUMN`` value: a UTE field (a key of ``formats.UTE_ALIASES``) and the file's name
    for it, as ``aliases={FIELD: [COLUMN]}`` gives from Python."""
    field, sep, column = text.partition("=")
    if not sep or not column.strip():
        raise argparse.ArgumentTypeError(f"expected FIELD=COLUMN (e.g. x=PosX), got {text!r}")
    problem = ute_field_problem(field)          # the reader's own check
    if problem is not None:
        raise argparse.ArgumentTypeError(problem)
    return field, column


def add_reader_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags for ``ReaderOptions`` fields (defaults as there)."""
    g = parser.add_argument_group("reader options")
    g.add_argument("--merge-lanes", type=lane_number, nargs="*", default=None, help="merge/ramp lane numbers")
    g.add_argument("--units", choices=("m", "ft"), default="m", help="UTE position units (default m)")
    g.add_argument("--on-bad", choices=("error", "drop"), default="error",
                   help="stop at the first bad value (default) or drop bad rows with counts")
    g.add_argument("--resample", choices=("linear", "nearest"), default="linear",
                   help="24 fps -> 10 Hz: interpolate to exact grid times (default) or paper eq. 5")
    g.add_argument("--quality", action="store_true", help="run the optional quality filter")
    g.add_argument("--ute-alias", type=ute_alias, action="append", default=None, metavar="FIELD=COLUMN",
                   help="UTE: the file's column for a field (e.g. x=PosX), tried first; repeatable")


def reader_options(args: argparse.Namespace) -> dict:
    """The reader options the command line changed from their defaults (defaults stay out, so a dataset read
    with them has the same cache key and provenance as one read without flags)."""
    defaults = {"merge_lanes": None, "units": "m", "on_bad": "error", "resample": "linear"}
    opts = {k: getattr(args, k) for k, v in defaults.items() if getattr(args, k) != v}
    for k in ("location", "recording"):
        if getattr(args, k, None) is not None:
            opts[k] = getattr(args, k)
    if args.ute_alias:
        aliases: dict[str, list[str]] = {}
        for field, column in args.ute_alias:
            aliases.setdefault(field, []).append(column)
        opts["aliases"] = aliases
    if args.quality:
        from .quality import QualityConfig        # the data layer, imported only when asked for
        opts["quality"] = QualityConfig()
    return opts
