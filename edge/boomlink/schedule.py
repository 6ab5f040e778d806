"""TickSchedule: the drift-free 10 Hz EDGE_STATUS schedule of the transmit thread.

Tick k is due at start + k * period, whatever the time the previous tick
took; when the thread was starved for more than a period, the ticks it missed
are skipped and counted (status_overruns), never sent in a bunch. Pure logic:
the caller passes the time.
"""

from __future__ import annotations


class TickSchedule:
    """Deadlines of a periodic tick that never drifts."""

    def __init__(self, period_s: float, start_s: float) -> None:
        self.period_s = period_s
        self._start_s = start_s
        self._tick = 0

    def deadline_s(self) -> float:
        """When the next tick is due (monotonic)."""
        return self._start_s + self._tick * self.period_s

    def ticked(self, now: float) -> int:
        """Record that the due tick ran (and finished at `now`); the ticks skipped."""
        self._tick += 1
        behind = now - self.deadline_s()
        if behind <= self.period_s:
            return 0
        skipped = int(behind // self.period_s)
        self._tick += skipped
        return skipped
