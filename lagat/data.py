"""CLI: ``python -m lagat.data inspect PATH... [--format F] [--json]`` prints the data report.

The report counts what reading and harmonisation did (rows read, duplicates dropped, gaps filled, tracks
split, rows rejected and why) and the SI ranges of the harmonised table. Bad input exits with status 2 and
a message naming the file, column and first bad row.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .reader_args import add_reader_arguments, reader_options
from .readers import FORMATS, read_tables
from .report import DataError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m lagat.data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ins = sub.add_parser("inspect", help="read, harmonise and report on trajectory files")
    ins.add_argument("paths", nargs="+", type=Path, metavar="PATH")
    ins.add_argument("--format", choices=FORMATS, default=None, help="default: detected from the content")
    ins.add_argument("--json", action="store_true", help="print the report as JSON")
    ins.add_argument("--location", default=None, help="location tag (default: from the data or file name)")
    ins.add_argument("--recording", default=None, help="recording tag (default: from the data or file stem)")
    add_reader_arguments(ins)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    opts = reader_options(args)
    try:
        _, report = read_tables(args.paths, args.format, opts)
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report.to_json() if args.json else report.format_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
