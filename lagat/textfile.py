"""A recording's text as providers ship it: compressed (``.gz``, ``.bz2``, ``.xz``, a ``.zip`` of one file — the
NGSIM download), with a BOM, CRLF line ends, and ``,`` / ``;`` / tab delimiters (European spreadsheet exports).

The readers sniff, count lines and parse through `open_binary`, so that the parser and every check see the same
bytes: a compressed file reads exactly as its extracted copy (its recording tag included, `inner_name`).
"""
from __future__ import annotations

import bz2
import gzip
import lzma
import re
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from .report import DataError

COMPRESSED = {".gz": gzip.open, ".bz2": bz2.open, ".xz": lzma.open}
DELIMITERS = (",", ";", "\t")
# what a damaged archive raises while it is read (a truncated .gz: EOFError; bad bytes: BadGzipFile, an OSError)
DECOMPRESS_ERRORS = (EOFError, OSError, zipfile.BadZipFile, lzma.LZMAError, zlib.error)
CHUNK = 1 << 20


def _zip_member(path: Path, zf: zipfile.ZipFile) -> zipfile.ZipInfo:
    """The archive's one file; several (the NGSIM site download holds many) must be extracted first."""
    files = [i for i in zf.infolist() if not i.is_dir()]
    if len(files) != 1:
        shown = ", ".join(i.filename for i in files[:5]) + (", ..." if len(files) > 5 else "")
        raise DataError(f"{path}: a zip archive of {len(files)} files ({shown or 'none'}); a recording is one "
                        "file: extract the trajectory file (or zip it alone)")
    return files[0]


@contextmanager
def open_binary(path: Path) -> Iterator[BinaryIO]:
    """The file's decompressed bytes; a damaged archive is a `DataError` naming the file."""
    try:
        if path.suffix.lower() == ".zip":
            with zipfile.ZipFile(path) as zf, zf.open(_zip_member(path, zf)) as fh:
                yield fh
        else:
            with COMPRESSED.get(path.suffix.lower(), open)(path, "rb") as fh:
                yield fh
    except DECOMPRESS_ERRORS as exc:
        if path.suffix.lower() not in (*COMPRESSED, ".zip"):
            raise
        raise DataError(f"{path}: cannot decompress: {exc} (a damaged or truncated download?)") from None


def inner_name(path: Path) -> Path:
    """The name of the data inside the compression (``a.txt.gz`` -> ``a.txt``, a zip's member), which tags the
    recording, as the extracted file's own name would."""
    suffix = path.suffix.lower()
    if suffix == ".zip":
        try:
            with zipfile.ZipFile(path) as zf:
                return Path(Path(_zip_member(path, zf).filename).name)
        except zipfile.BadZipFile as exc:
            raise DataError(f"{path}: cannot decompress: {exc} (a damaged or truncated download?)") from None
    return Path(path.stem) if suffix in COMPRESSED else Path(path.name)


def require_text(path: Path, probe_bytes: int = 1 << 16) -> None:
    """A recording is text: a NUL byte near its (decompressed) start marks a binary file (a checkpoint, a parquet
    table, an archive of another kind) or UTF-16 text, which read as a header of garbage or, with ``--format
    ngsim_txt``, as "looks like a UTE or NGSIM CSV file"."""
    with open_binary(path) as fh:
        nul = fh.read(probe_bytes).find(b"\x00")
    if nul >= 0:
        raise DataError(f"{path}: not a text file (a NUL byte at offset {nul}: binary, or UTF-16 text); a recording "
                        f"is NGSIM .txt / .csv or UTE .csv text in UTF-8 (plain, or .gz / .bz2 / .xz / .zip)")


def first_lines(path: Path, n: int = 1) -> list[str]:
    """The first ``n`` non-blank lines, decoded (a BOM dropped, CR/LF kept off); fewer in a shorter file."""
    lines: list[str] = []
    with open_binary(path) as fh:
        for raw in fh:
            line = raw.decode("utf-8-sig", errors="replace").strip("\r\n")
            if line.strip():
                lines.append(line)
                if len(lines) == n:
                    break
    return lines


def first_line(path: Path) -> str:
    """The first non-blank line ("" in a blank file)."""
    return next(iter(first_lines(path)), "")


def tail_line(path: Path, tail_bytes: int = 1 << 16) -> str:
    """The last non-blank line (a plain file: only its end is read; a compressed one is read through)."""
    with open_binary(path) as fh:
        if path.suffix.lower() in (*COMPRESSED, ".zip"):
            tail = b""
            while chunk := fh.read(CHUNK):
                tail = (tail + chunk)[-tail_bytes:]
        else:
            fh.seek(max(0, path.stat().st_size - tail_bytes))
            tail = fh.read()
    last = next((x for x in reversed(tail.split(b"\n")) if x.strip()), b"")
    return last.decode("utf-8-sig", errors="replace").strip()


def delimiter(header: str) -> str:
    """The CSV delimiter of a header line: of ``,`` ``;`` tab, the one that splits it into the most names."""
    return max(DELIMITERS, key=header.count) if any(d in header for d in DELIMITERS) else ","


def decimal_mark(line: str, sep: str) -> str:
    """``,`` where a ``;``/tab-delimited data line holds decimal commas (``12,5``), else ``.``. A comma before
    exactly three digits (``1,234``) may be a thousands separator: it alone decides nothing, so that such a file
    is refused naming the value instead of reading 1.234."""
    if sep == ",":
        return "."
    decimal = re.compile(r"[+-]?\d*,(\d{1,2}|\d{4,})")
    return "," if any(decimal.fullmatch(f.strip().strip('"')) for f in line.split(sep)) else "."


def csv_dialect(path: Path) -> dict[str, str]:
    """``read_csv``'s ``sep`` and ``decimal`` for a CSV file, from its header and its first data line."""
    lines = first_lines(path, 2)
    sep = delimiter(lines[0]) if lines else ","
    return {"sep": sep, "decimal": decimal_mark(lines[1], sep) if len(lines) > 1 else "."}


def line_count(path: Path) -> tuple[int, bool]:
    """Newlines in the file and whether it ends with one, read in chunks (never the whole file at once)."""
    count, last = 0, b""
    with open_binary(path) as fh:
        while chunk := fh.read(CHUNK):
            count += chunk.count(b"\n")
            last = chunk[-1:]
    return count, last == b"\n"


def nonblank_line_numbers(path: Path) -> Iterator[int]:
    """1-based numbers of the lines that hold more than whitespace."""
    with open_binary(path) as fh:
        yield from (i for i, line in enumerate(fh, 1) if line.strip())
