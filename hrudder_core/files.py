"""Atomic file replacement, the one way this project overwrites a file.

    write(tmp) ; fsync(tmp) ; rename(tmp -> path) ; fsync(dir)

The temporary file lies beside its target (same file system, so the rename is
atomic) and is named ``.<name>.<random>.tmp``; a crash at any point leaves
either the old file or the new one, never half of one, plus at most a stray
temporary file that :func:`stray_temporaries` finds.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> None:
    """Replace ``path`` by what ``write(tmp_path)`` writes to a fresh temporary file.

    Example:
        >>> import pathlib, tempfile
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
        >>> atomic_write(target, lambda tmp: pathlib.Path(tmp).write_text("new"))
        >>> target.read_text()
        'new'
        >>> list(stray_temporaries(target))
        []
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable; not every file system lets a directory be opened
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def stray_temporaries(path: str | os.PathLike):
    """The temporary files an interrupted :func:`atomic_write` of ``path`` left behind."""
    path = Path(path)
    return path.parent.glob(f".{path.name}.*.tmp")
