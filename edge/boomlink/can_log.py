"""`[can] log = FILE`: every boom link frame, both directions, in a file CAN tools read.

python-can's `can.Logger` picks the writer by suffix (`.log` candump, `.asc`,
`.blf`, `.csv`, ...). A bus does not hand back the frames it sent unless
`receive_own_messages` is on, so the link records its transmitted frames
explicitly. A failing log (full disk) is counted and then closed; it never
stops the link.
"""

from __future__ import annotations

import copy
import logging
import threading
from pathlib import Path

import can

from edge.config import ConfigError

log = logging.getLogger(__name__)

NUMBERED_CHANNEL_SUFFIXES = (".asc", ".blf")


class CanLog:
    """A thread-safe CAN frame recorder; `record()` from the tx and the rx threads."""

    def __init__(self, path: str | Path, channel: str) -> None:
        self.path = Path(path)
        self._channel = channel
        self._lock = threading.Lock()
        self.errors = 0
        self.frames = 0
        self._numbered_channels = self.path.suffix.lower() in NUMBERED_CHANNEL_SUFFIXES
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer: can.Listener | None = can.Logger(str(self.path))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"[can] log = {str(self.path)!r}: cannot write it: {exc}") from None

    def record(self, msg: can.Message) -> None:
        """Append one frame (`msg.is_rx` says its direction)."""
        entry = copy.copy(msg)
        # .asc/.blf number their channels (python-can takes trailing digits of a name, which
        # can overflow BLF's 16 bits): the link has one bus, channel 1 there.
        entry.channel = 1 if self._numbered_channels else self._channel
        with self._lock:
            if self._writer is None:
                return
            try:
                self._writer.on_message_received(entry)
                self.frames += 1
            except Exception as exc:  # a third-party writer must never take the link down
                self.errors += 1
                log.error("CAN log %s failed, logging stops: %s", self.path, exc)
                self._close_locked()

    def close(self) -> None:
        with self._lock:
            self._close_locked()

    def _close_locked(self) -> None:
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        try:
            writer.stop()
        except Exception as exc:  # same: closing a broken writer must not raise
            self.errors += 1
            log.error("CAN log %s: closing failed: %s", self.path, exc)
