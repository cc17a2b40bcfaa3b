"""Crash-safe file writing: a reader never sees a half-written frame file."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union


def write_atomic(path: Path, data: Union[str, bytes]) -> None:
    """Write to ``path.tmp`` and rename it over ``path`` (os.replace is atomic on POSIX and
    Windows), so an interrupted run leaves either the old file, the new one or a stray .tmp."""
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
    with os.fdopen(os.open(tmp, flags, 0o644), "wb") as handle:
        handle.write(data)
    os.replace(tmp, path)


def write_split_lists(folder: Path, splits: dict) -> None:
    """``ImageSets/<name>.txt``: one frame id a line."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, ids in splits.items():
        write_atomic(folder / f"{name}.txt", "".join(f"{i}\n" for i in ids))
