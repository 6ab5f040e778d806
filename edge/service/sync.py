"""Frame sets: the frames of all live sensors taken within the sync tolerance.

Each sensor has at most one frame waiting for partners. A frame is given up
(`sync_miss`) when a newer frame of its own sensor replaces it, or when a live
partner has already delivered a frame newer than it by more than the
tolerance (that partner's later frames are newer still, so no match can
come). Which sensors are live is the supervisor's call: with one sensor lost
the other forms frame sets alone, so a plan from one sensor is still a plan.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable

from edge.model import Frame, FrameSet


class FrameSynchronizer:
    """Pure pairing logic (no threads, no clock): frames in, frame sets and misses out."""

    def __init__(self, tolerance_s: float, on_miss: Callable[[str], None]) -> None:
        self.tolerance_s = tolerance_s
        self._on_miss = on_miss
        self._pending: dict[str, Frame] = {}
        self._ids = itertools.count()

    def offer(self, frame: Frame, live: Iterable[str]) -> FrameSet | None:
        """Add `frame`; the frame set it completes among the `live` sensors, if any."""
        old = self._pending.get(frame.sensor)
        if old is not None:
            self._on_miss(old.sensor)
        self._pending[frame.sensor] = frame
        return self._match(set(live))

    def _match(self, live: set[str]) -> FrameSet | None:
        for sensor in [name for name in self._pending if name not in live]:
            self._on_miss(self._pending.pop(sensor).sensor)
        while self._pending:
            newest_s = max(frame.timestamp_s for frame in self._pending.values())
            hopeless = [name for name, frame in self._pending.items()
                        if frame.timestamp_s < newest_s - self.tolerance_s]
            if not hopeless:
                break
            for sensor in hopeless:
                self._on_miss(self._pending.pop(sensor).sensor)
        if not live or not live.issubset(self._pending):
            return None
        frames = {name: self._pending.pop(name) for name in sorted(live)}
        return FrameSet(id=next(self._ids), frames=frames)

    def refresh(self, live: Iterable[str]) -> FrameSet | None:
        """Re-match after the live set changed (a sensor lost: its partner may go alone)."""
        return self._match(set(live))
