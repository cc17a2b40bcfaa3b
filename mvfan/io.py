"""Crash-safe file writing: a reader never sees a half-written file (frames, detections, results, caches)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

from mvfan.errors import MvfanError
from mvfan.reliability import kill_point, write_fault

__all__ = ["write_atomic", "write_output"]


def write_atomic(path: Path, data: Union[str, bytes]) -> None:
    """Write to ``path.tmp`` and rename it over ``path`` (os.replace is atomic on POSIX and
    Windows), so an interrupted run leaves either the old file or the new one.

    A write that fails (a full or read-only disk, an interruption) removes its temporary file and
    raises; the old file is untouched. Only a kill leaves a stray ``.tmp``.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(data, str):
        data = data.encode("utf-8")
    # A stray temp file (or a symlink planted in its place) is removed, and the new one is created
    # exclusively and never through a link, so the write cannot land outside the folder.
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
    write_fault(path)  # a test hook: a full or read-only disk
    fd = os.open(tmp, flags, 0o644)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        kill_point("write")  # a test hook: the file written under its temporary name
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_output(path: Path, data: Union[str, bytes], what: str) -> None:
    """:func:`write_atomic`, with a failure (full or read-only disk, no permission) as one MvfanError
    naming the file and the cause: ``cannot write WHAT PATH: No space left on device``."""
    try:
        write_atomic(Path(path), data)
    except OSError as err:
        raise MvfanError(f"cannot write {what} {path}: {err.strerror or err}") from None
