"""The time source the boom link's parts read: monotonic for every deadline, wall for frames.

The link's logic takes its clock as a parameter (ROS-diagnostics style: time
passed into pure logic) so each part can be driven on fake time in tests; the
service uses `SYSTEM_CLOCK`. Only the threads' own sleeps are real waits.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """Seconds from two sources: `monotonic()` for intervals, `time()` (epoch) for frames."""

    def monotonic(self) -> float: ...

    def time(self) -> float: ...


class SystemClock:
    """The host's clocks (`time.monotonic`, `time.time`)."""

    def monotonic(self) -> float:
        return time.monotonic()

    def time(self) -> float:
        return time.time()


SYSTEM_CLOCK: Clock = SystemClock()
