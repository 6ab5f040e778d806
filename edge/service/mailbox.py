"""A one-slot mailbox between two threads: a new item replaces the one still waiting.

Every hand-over inside the service's perception pipeline goes through one, so
a stage that is behind always works on the newest data and never on a backlog;
what it skipped is reported to `on_replaced` (counted as `stale`). A producer
whose work is wasted when it is replaced unread can wait for room first.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class Mailbox(Generic[T]):
    """Holds at most one item; `put` never blocks, `take` waits up to a timeout."""

    def __init__(self, on_replaced: Callable[[T], None]) -> None:
        self._slot: T | None = None
        self._on_replaced = on_replaced
        self._ready = threading.Condition()

    def put(self, item: T) -> None:
        with self._ready:
            if self._slot is not None:
                self._on_replaced(self._slot)
            self._slot = item
            self._ready.notify_all()

    def take(self, timeout_s: float) -> T | None:
        """The waiting item (emptying the slot), or None after `timeout_s` without one."""
        with self._ready:
            if self._slot is None and timeout_s > 0:
                self._ready.wait(timeout_s)
            item, self._slot = self._slot, None
            if item is not None:
                self._ready.notify_all()  # a producer may be waiting for room
            return item

    def wait_empty(self, timeout_s: float) -> bool:
        """True once the slot is empty, False after `timeout_s` with an item still waiting."""
        with self._ready:
            return self._ready.wait_for(lambda: self._slot is None, timeout_s)
