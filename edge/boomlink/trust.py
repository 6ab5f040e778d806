"""SequenceTrust: whether the controller's BOOM_STATUS may be believed (AUTOSAR E2E's state
machine idea, over profile 2's alive counter).

A frame opens a run; each next frame whose counter is exactly one step on
(mod 16) lengthens it. The controller is TRUSTED once the run reaches
`frames_needed` frames (`[can] trust_after_frames`, at least 2, so never on
the first frame). A repeated counter (a frozen controller) or a skipped one
(lost frames, a counter stepping by 2) breaks the run: that frame opens the
next run, so trust returns only after `frames_needed` consecutive in-sequence
frames, and a controller that repeats one frame or steps by 2 forever never
regains it. `reset()` (after a timeout) forgets the sequence altogether.
Pure logic; not thread-safe.
"""

from __future__ import annotations

import enum

from edge.boomlink.codec import COUNTER_MODULO


class Trust(enum.Enum):
    NO_DATA = "no_data"      # nothing heard since start or since the last timeout
    SYNCING = "syncing"      # a run is under way, shorter than frames_needed
    TRUSTED = "trusted"


#: what `step` says about a frame: usable, or why not
SYNCING = "syncing"
REPEAT = "repeat"
JUMP = "jump"


class SequenceTrust:
    """The run of in-sequence alive counters of one received message."""

    def __init__(self, frames_needed: int) -> None:
        if frames_needed < 2:
            raise ValueError("trust needs at least 2 in-sequence frames")
        self._needed = frames_needed
        self._last: int | None = None
        self._run = 0
        #: times trust was lost to a repeated or skipped counter or a broken run (not timeouts)
        self.losses = 0

    @property
    def state(self) -> Trust:
        if self._last is None:
            return Trust.NO_DATA
        return Trust.TRUSTED if self._run >= self._needed else Trust.SYNCING

    @property
    def trusted(self) -> bool:
        return self._run >= self._needed

    def step(self, counter: int) -> str | None:
        """Take one E2E-valid frame's counter: None when the frame may be used, else
        `repeat`, `jump` (the counter broke the run) or `syncing` (in sequence, but trust
        is not yet back)."""
        last, self._last = self._last, counter % COUNTER_MODULO
        if last is None:
            self._run = 1
            return None if self.trusted else SYNCING
        delta = (counter - last) % COUNTER_MODULO
        if delta != 1:
            self.break_run()
            self._run = 1
            return REPEAT if delta == 0 else JUMP
        self._run += 1
        return None if self.trusted else SYNCING

    def break_run(self) -> None:
        """The current frame cannot be believed (e.g. its timestamp): trust is lost and the
        next in-sequence frame starts a new run."""
        if self.trusted:
            self.losses += 1
        self._run = 0

    def reset(self) -> None:
        """Forget the sequence (after a timeout, which is counted as such, not as a loss:
        the next frame opens a new run)."""
        self._last = None
        self._run = 0
