"""How this project writes files: atomic replacement (:func:`atomic_write`),
the one way it overwrites a file, and an append-only JSON-lines store
(:class:`JsonLines`) for results that grow run by run.

    write(tmp) ; fsync(tmp) ; rename(tmp -> path) ; fsync(dir)

The temporary file lies beside its target (same file system, so the rename is
atomic) and is named ``.<name>.<random>.tmp``; a crash at any point leaves
either the old file or the new one, never half of one, plus at most a stray
temporary file that :func:`stray_temporaries` finds.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Callable, Iterator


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


def write_json(path: str | os.PathLike, value) -> None:
    """``value`` as indented, key-sorted JSON in ``path``, replaced atomically (:func:`atomic_write`).

    Example:
        >>> import pathlib, tempfile
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "summary.json"
        >>> write_json(target, {"b": 1, "a": [2]})
        >>> json.loads(target.read_text())
        {'a': [2], 'b': 1}
    """
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(value, indent=1, sort_keys=True)))


def stray_temporaries(path: str | os.PathLike):
    """The temporary files an interrupted :func:`atomic_write` of ``path`` left behind."""
    path = Path(path)
    return path.parent.glob(f".{path.name}.*.tmp")


def prepare_target(path: str | os.PathLike) -> list[Path]:
    """Make sure :func:`atomic_write` can replace ``path``: its folder exists and takes a new
    file (tried, not guessed from mode bits); the temporaries an interrupted write left are
    removed and returned.  Raises ``OSError`` when the folder cannot be written.

    Example:
        >>> import pathlib, tempfile
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "state.safetensors"
        >>> _ = (target.parent / f".{target.name}.x1y2.tmp").write_bytes(b"half")
        >>> [p.name for p in prepare_target(target)], list(stray_temporaries(target))
        (['.state.safetensors.x1y2.tmp'], [])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stray = list(stray_temporaries(path))
    for tmp in stray:
        tmp.unlink(missing_ok=True)
    fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.unlink(probe)
    return stray


def claim_target(path: str | os.PathLike):
    """An exclusive claim on writing ``path``, held while the returned file stays open (the
    operating system drops it when the process ends, also by SIGKILL): a lock on
    ``.<name>.lock`` beside it.  Claimed first, :func:`prepare_target` can never remove the
    temporary of another live writer.  Raises ``OSError`` (``BlockingIOError``) when another
    open file holds the claim.

    Example:
        >>> import pathlib, tempfile
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "state.safetensors"
        >>> mine = claim_target(target)
        >>> try:
        ...     claim_target(target)
        ... except BlockingIOError:
        ...     print("in use")
        in use
        >>> mine.close()
        >>> claim_target(target).close()
    """
    import fcntl

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = open(path.parent / f".{path.name}.lock", "a")
    try:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        raise
    return lock


class JsonLines:
    """An append-only store of JSON rows in one file, one row per line, keyed.

    ``put(key, row)`` appends ``{"key": key, **row}`` (flushed and fsynced) and
    never rewrites what is there, so the file is compact, diff-friendly and
    safe to commit; a row for a key already stored replaces it on reading
    (the last line wins), and a line cut off by a crash is skipped.  One
    process writes at a time (the sweep's driver, the calibration).

    Example:
        >>> import pathlib, tempfile
        >>> store = JsonLines(pathlib.Path(tempfile.mkdtemp()) / "runs.jsonl")
        >>> store.put({"size": 8, "fold": 0}, {"score": 71.5})
        >>> {"fold": 0, "size": 8} in store, len(JsonLines(store.path))
        (True, 1)
        >>> next(iter(JsonLines(store.path).rows()))
        {'key': {'fold': 0, 'size': 8}, 'score': 71.5}
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._rows: dict[str, dict] = {}
        if self.path.is_dir():  # e.g. the folder of an older run store
            raise ValueError(f"result store {self.path} is a directory; it must be a JSON-lines file")
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:  # the last line of an interrupted write
                    continue
                self._rows[self.canonical(row["key"])] = row

    @staticmethod
    def canonical(key) -> str:
        return json.dumps(key, sort_keys=True)

    def __contains__(self, key) -> bool:
        return self.canonical(key) in self._rows

    def __len__(self) -> int:
        return len(self._rows)

    def get(self, key) -> dict:
        return self._rows[self.canonical(key)]

    def put(self, key, row: dict) -> None:
        record = {"key": key, **row}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self._rows[self.canonical(key)] = record

    def rows(self) -> Iterator[dict]:
        return iter(list(self._rows.values()))
