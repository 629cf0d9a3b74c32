"""Atomic writes for lagat: temp file in the target folder, then ``os.replace`` — never a half-written file;
and ``read_json``, which reads such a JSON file back with an error naming it when it was damaged since.
A write that fails (a full disk, a quota) is a ``WriteError`` naming the file, its temp file removed and any
earlier file at the path left as it was.

Files are made group/world-readable (mkstemp creates 0600) because checkpoints, caches and logs are shared.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any


class WriteError(OSError):
    """A file that could not be written (a full disk, a quota, an I/O error); the message names it, so that a CLI
    can print it as its one ``error:`` line (``OSError: [Errno 28] No space left on device`` named no file)."""


def write_error(path: str | Path, exc: BaseException) -> WriteError | None:
    """``exc`` as a ``WriteError`` naming ``path``, where an OSError is behind it (``exc`` itself, or what it was
    raised from or during: torch.save turns the failed write of its file object into a RuntimeError); None
    otherwise (not a failure of the write: a bug, Ctrl-C)."""
    while exc is not None and not isinstance(exc, OSError):
        exc = exc.__cause__ or exc.__context__
    if exc is None:
        return None
    if isinstance(exc, WriteError):
        return exc
    failure = WriteError(f"{path}: cannot write ({os.strerror(exc.errno) if exc.errno else exc.strerror or exc})")
    failure.errno = exc.errno
    return failure


def temp_path(path: str | Path) -> Path:
    """A fresh, readable (0644) temp file beside ``path`` — for writers that stream into it before the
    final ``os.replace`` (e.g. a parquet writer kept open during a run)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)
    return Path(tmp)


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` and move the result onto ``path``; on any failure the temp file is removed (and
    an OSError behind it raised as a ``WriteError`` naming ``path``)."""
    path = Path(path)
    tmp: str | None = None
    try:
        tmp = str(temp_path(path))
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        failure = write_error(path, exc)
        if failure is None or failure is exc:
            raise
        raise failure from exc
    return path


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` atomically (checkpoints, dataset caches), into a file object: given a path, a full disk was
    a RuntimeError ("basic_ios::clear: iostream error") with no OSError behind it to say so."""
    import torch

    def save(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
    return atomic_write(path, save)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Text atomically (training logs)."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


@contextlib.contextmanager
def marked_outputs(folder: Path, marker: str, stale: tuple[str, ...] = ()) -> Iterator[None]:
    """Around the writes of a folder whose file ``marker`` says it is whole (results.json, pooled.json), which the
    block writes last: the earlier ``marker`` and the ``stale`` files are removed first, so that a write that fails
    (a full disk) or an interrupt leaves no ``marker`` beside files of another output; the ``WriteError`` says so."""
    for name in (marker, *stale):
        (folder / name).unlink(missing_ok=True)
    try:
        yield
    except WriteError as exc:
        raise WriteError(f"{exc}; {folder} holds no {marker}: its other files are incomplete") from exc


def read_json(path: str | Path, error: type[ValueError] = ValueError) -> dict:
    """A JSON object a command wrote (results, status, a run's metrics / config / provenance), read back; missing,
    damaged (truncated, not UTF-8) or not an object is ``error`` naming the file — a bare JSONDecodeError said
    "Expecting value: line 183 column 8" and no file."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: missing")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise error(f"{path}: not a JSON object (a {type(data).__name__})")
    return data


class OutputFolderError(ValueError):
    """An output folder that cannot be made or written; the message names the flag and the path."""


def writable_folder(path: str | Path, flag: str = "--out") -> Path:
    """``path``, made with its parents and shown writable by a temp file in it, or ``OutputFolderError`` naming
    ``flag``: a file at that path, a file above it, no permission or a read-only disk were a FileExistsError /
    PermissionError traceback, some only after the work whose results it was to hold (an evaluation)."""
    return writable_folders((path, flag))[0]


def writable_folders(*folders: tuple[str | Path, str]) -> list[Path]:
    """Each ``(path, flag)`` as ``writable_folder`` makes it, or ``OutputFolderError`` for the first that cannot be
    made; the folders this call made before it are removed again, so that a command refused for its third folder
    (``lagat.reproduce --work-dir``) leaves no empty first and second one behind."""
    made: list[Path] = []
    try:
        for path, flag in folders:
            path = Path(path)
            made += reversed([p for p in (path, *path.parents) if not p.exists()])    # outermost first
            _make_writable(path, flag)
    except OutputFolderError:
        for folder in reversed(made):
            with contextlib.suppress(OSError):        # only empty folders: nothing of anyone's is removed
                folder.rmdir()
        raise
    return [Path(path) for path, _ in folders]


def _make_writable(path: Path, flag: str) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError as exc:
        reason = f"({exc.strerror or exc})"
        what = (f"cannot write into this folder {reason}" if path.is_dir() else
                "a file, not a folder" if path.exists() else f"cannot make this folder {reason}")
        raise OutputFolderError(f"{flag} {path}: {what}") from None
