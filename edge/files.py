"""Output files written whole or not at all, and output directories checked before use.

A command stopped half-way (a full disk, a crash, a power cut) must not leave a torn
file that the next reader takes for a good one: each file is written under a temporary
name beside its place, fsynced, and renamed over it, and the directory fsynced, so a
reader finds the old file or the whole new one.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from edge.errors import OutputError, UsageError, os_error_line

#: marks the temporary files of `written_whole` (left only by a process killed mid-write)
PARTIAL = ".partial"


def partial_path(path: Path) -> Path:
    """Where `written_whole` writes `path` first: hidden, same suffix (writers such as
    Open3D choose the format by it)."""
    return path.with_name(f".{path.stem}{PARTIAL}{path.suffix}")


@contextlib.contextmanager
def written_whole(path: Path) -> Iterator[Path]:
    """Yields the temporary path to write `path` through; when the block returns it is
    fsynced and renamed over `path`. If the block raises, the temporary file is removed;
    an OSError becomes an OutputError naming `path`."""
    path = Path(path)
    temp = partial_path(path)
    try:
        yield temp
        with temp.open("rb") as handle:
            os.fsync(handle.fileno())
        os.replace(temp, path)
        _fsync_directory(path.parent)
    except OSError as exc:
        temp.unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    except BaseException:
        temp.unlink(missing_ok=True)
        raise


def _fsync_directory(directory: Path) -> None:
    descriptor = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def output_directory(path: Path, option: str | None = "--out") -> Path:
    """`path` as a directory to write into, created if missing: UsageError when it is
    something else, OutputError when it cannot be created or written. `option` names
    where the path came from in the messages."""
    path = Path(path)
    prefix = f"{option} " if option else ""
    if path.exists() and not path.is_dir():
        raise UsageError(f"{prefix}{path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{prefix}{os_error_line(exc, path)}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{prefix}{path}: not writable")
    return path
