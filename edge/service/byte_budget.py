"""Buffers bounded by bytes: as many of the newest items as fit a budget.

The service's buffers of several items hold data whose size is not fixed: a frame's
crop grows with the pile (0.1-0.2 MB on a light one, 1.1-1.5 MB on a heavy one, 4.9 MB
at worst), a frame set with its sensors (two simulated ToF frames 12.3 MB, a stereo
pair's pictures more). Held by count, such a buffer's memory grows with its items: the
first pile heavier than any before needs more room than the heap has, and the service's
resident set steps up after its warm-up (a high-water mark under the fixed malloc
thresholds, `allocator.py`; benchmarks/results/service-20261221-heavy-pile-memory-trace.md).
Held by bytes, a heavier item evicts more old ones instead, so what a buffer holds stays
within its budget whatever the pile. The newest item is always kept, even alone over
the budget: a buffer exists for its newest data.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

import numpy as np

T = TypeVar("T")


def array_bytes(value: object) -> int:
    """Bytes of the numpy arrays `value` holds: itself, or in the fields of a dataclass,
    the values of a dict or the items of a tuple or list, at any depth (a frame set's
    frames, a frame's images, a crop's arrays). Other values count nothing: what a
    budget bounds is the data, not the objects' small change."""
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return sum(array_bytes(getattr(value, item.name)) for item in dataclasses.fields(value))
    if isinstance(value, dict):
        return sum(array_bytes(item) for item in value.values())
    if isinstance(value, tuple | list):
        return sum(array_bytes(item) for item in value)
    return 0


class NewestWithin(Generic[T]):
    """The newest items, oldest first, as many as fit `budget_bytes` (the sizes
    `size_of` gives, measured once when an item is added) and at most `max_items` (None:
    no count bound). Not thread-safe: its owner holds its own lock."""

    def __init__(self, budget_bytes: float, max_items: int | None = None,
                 size_of: Callable[[T], int] = array_bytes) -> None:
        if budget_bytes <= 0:
            raise ValueError(f"budget_bytes must be positive, not {budget_bytes}")
        self.budget_bytes = budget_bytes
        self._max_items = max_items
        self._size_of = size_of
        self._items: collections.deque[tuple[T, int]] = collections.deque()
        self._bytes = 0

    def add(self, item: T) -> int:
        """Keep `item` as the newest; forget the oldest beyond the count bound, then those
        beyond the budget. How many the budget forgot (not the count bound): a buffer
        whose budget, not its count, sets how far back it reaches."""
        size = self._size_of(item)
        self._items.append((item, size))
        self._bytes += size
        if self._max_items is not None:
            while len(self._items) > self._max_items:
                self.drop_oldest()
        by_budget = 0
        while self._bytes > self.budget_bytes and len(self._items) > 1:
            self.drop_oldest()
            by_budget += 1
        return by_budget

    def drop_oldest(self, count: int = 1) -> None:
        """Forget the `count` oldest items (fewer when fewer are held)."""
        for _ in range(min(count, len(self._items))):
            _, size = self._items.popleft()
            self._bytes -= size

    def oldest(self) -> T | None:
        return self._items[0][0] if self._items else None

    @property
    def held_bytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self) -> Iterator[T]:
        """The items, oldest first."""
        return (item for item, _ in self._items)
