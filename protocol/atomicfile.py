"""Files replaced in one step: a reader (a plot script, a resuming sweep, a second process
generating the same cache file) sees the old file or the new one, never a part.

The new content goes to a temporary file beside the target (same directory, so the same file
system: os.replace is then atomic), is synced to disk, and renamed over the target. A failed write
removes the temporary file and leaves the target as it was. The temporary file is created with
mode 0o666 less the umask, as open() would create the target itself."""
from __future__ import annotations

import itertools
import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

__all__ = ["atomic_path", "write_atomic", "write_json"]

_serial = itertools.count()  # temporary names: pid and a counter (no randomness), created O_EXCL


def _create_beside(path: Path, suffix: str) -> Path:
    while True:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{next(_serial)}{suffix}")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:  # left by a crashed process that had our pid
            continue


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str = ".tmp", fsync: bool = True) -> Iterator[Path]:
    """A new, empty temporary file beside `path` for the block to write by name (e.g. a tool that
    takes an output path); when the block ends without an exception it replaces `path`, else it
    is removed. suffix: how the temporary name ends (for a tool that insists on an extension).
    fsync: sync the content before the rename (so a crash cannot leave an empty file
    where the old one was)."""
    path = Path(path)
    tmp = _create_beside(path, suffix)
    try:
        yield tmp
        if fsync:
            _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise


def write_atomic(path: str | os.PathLike, data: str | bytes, *, fsync: bool = True) -> None:
    """Replace `path` with `data` (text is written as UTF-8) in one step."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path, fsync=False) as tmp:
        with open(tmp, "wb") as f:
            f.write(raw)
            if fsync:
                f.flush()
                os.fsync(f.fileno())


def json_plain(value: Any) -> Any:
    """numpy scalars and arrays (anything with tolist()) as Python numbers and lists."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_json(path: str | os.PathLike, data: Any, *, indent: int | None = 2,
               default: Callable[[Any], Any] = json_plain, fsync: bool = True) -> None:
    """`data` as JSON (one trailing newline) replacing `path` in one step; numpy values as numbers."""
    write_atomic(path, json.dumps(data, indent=indent, default=default) + "\n", fsync=fsync)
