"""What the sensors of one service (or one `edge record` or `edge calibrate` run) share.

A backend that needs something shared by all its sensors (the simulated world, in
which two simulated cameras must see the same scene) creates it once with
`SensorContext.shared` and registers its cleanup on the context's exit stack;
closing the context, after the sensors, runs those cleanups in reverse order. The
context knows no backend: the simulator also provides the strike hook its
simulated boom controller breaks rocks with.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

#: where a simulated strike lands: the strike point in the world frame, metres
StrikeHook = Callable[[np.ndarray], None]


@dataclass
class SensorContext:
    """Shared by the sensors of one run; close it after the sensors (or use `with`)."""

    #: the monotonic time the sensors start at, the epoch of the replay driver's
    #: trigger grid; the service sets it again after its warm-up, before the sensors
    start_monotonic_s: float = field(default_factory=time.monotonic)
    #: a backend's strike hook for the simulated boom controller (None: no world to hit)
    strike: StrikeHook | None = None
    exit_stack: ExitStack = field(default_factory=ExitStack)
    _shared: dict[str, Any] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def shared(self, key: str, create: Callable[[], T]) -> T:
        """The one object under `key` in this context, created by `create` on first use
        (which registers its cleanup on `exit_stack`); thread-safe."""
        with self._lock:
            if key not in self._shared:
                self._shared[key] = create()
            return self._shared[key]

    def holds(self, key: str) -> bool:
        """Whether the object under `key` exists (created and not yet closed)."""
        with self._lock:
            return key in self._shared

    def close(self) -> None:
        """Run every registered cleanup, last first; the shared objects are gone."""
        with self._lock:
            self._shared.clear()
        self.exit_stack.close()

    def __enter__(self) -> SensorContext:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
