"""A writer-preferring read-write lock: the GenTL devices of one Harvester fetch under
its shared side, re-enumeration and acquirer creation take the exclusive side.

A module of its own, without the harvesters import, so that it can be tested and
reused without a GenTL SDK.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator


class ReadWriteLock:
    """Many fetching devices at once, or one device updating/creating alone.

    Writers are preferred so a recovery is never starved by fetch loops; a
    fetch holds the shared side for at most its timeout, which bounds the wait.
    Not re-entrant: never take the shared side while holding the exclusive one.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._readers = 0
        self._writer = False
        self._writers_waiting = 0

    @contextlib.contextmanager
    def shared(self) -> Iterator[None]:
        with self._cond:
            while self._writer or self._writers_waiting:
                self._cond.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._cond:
                self._readers -= 1
                if not self._readers:
                    self._cond.notify_all()

    @contextlib.contextmanager
    def exclusive(self) -> Iterator[None]:
        with self._cond:
            self._writers_waiting += 1
            while self._writer or self._readers:
                self._cond.wait()
            self._writers_waiting -= 1
            self._writer = True
        try:
            yield
        finally:
            with self._cond:
                self._writer = False
                self._cond.notify_all()
