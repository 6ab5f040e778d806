"""ToolReceiver: the boom controller's tool tip as `edge calibrate boom` may trust it.

Pure logic (the caller passes the time), like BoomReceiver: `handle` checks
one received frame (source address, length, CRC, data id, DBC decode and
range, alive counter through the same SequenceTrust as BOOM_STATUS, age:
late or stamped in the future) and `check_timeout` declares BOOM_TOOL silent
after controller_timeout_s without a valid frame. A sample is trusted only
once `[can] trust_after_frames` consecutive valid, in-sequence frames carried
it: at the start, after any rejected frame and after a timeout trust starts
over, so a point is never taken from a first frame, a frame that jumped, or
a stale one.
"""

from __future__ import annotations

import logging

import can

from edge.boomlink.codec import (
    REJECT_REASONS,
    TOOL,
    RejectedFrame,
    ToolSample,
    decode_boom_tool,
    frame_id,
)
from edge.boomlink.trust import SYNCING, SequenceTrust
from edge.config import CanConfig

log = logging.getLogger(__name__)


class ToolReceiver:
    """The latest trusted BOOM_TOOL sample, and counters of what was received."""

    def __init__(self, cfg: CanConfig, started_s: float) -> None:
        self._cfg = cfg
        self._tool_id = frame_id(TOOL, cfg.controller_address)
        self._trust = SequenceTrust(cfg.trust_after_frames)
        self._needed = cfg.trust_after_frames
        self._candidate: ToolSample | None = None
        self._streak = 0
        self._trusted: ToolSample | None = None
        self._last_rx_s = started_s
        self.frames_received = 0
        self.rejects = dict.fromkeys(REJECT_REASONS, 0)
        self.timeouts = 0

    def sample(self, now: float) -> ToolSample | None:
        """The latest trusted sample while BOOM_TOOL is heard, else None."""
        if now - self._last_rx_s > self._cfg.controller_timeout_s:
            return None
        return self._trusted

    def handle(self, msg: can.Message, now: float, wall_now: float) -> ToolSample | None:
        """Check one received frame; the trusted sample after it, None when there is none.

        Frames of other messages are ignored without touching the trust.
        """
        same_pgn = (msg.arbitration_id >> 8) & 0x3FFFF == (self._tool_id >> 8) & 0x3FFFF
        if msg.is_error_frame or not msg.is_extended_id or msg.is_remote_frame or not same_pgn:
            return self.sample(now)
        try:
            if msg.arbitration_id & 0xFF != self._cfg.controller_address:
                raise RejectedFrame("source", f"BOOM_TOOL from {msg.arbitration_id & 0xFF:#04x}")
            counter, sample = decode_boom_tool(msg.arbitration_id, bytes(msg.data))
            reason = self._trust.step(counter)
            age_s = wall_now - msg.timestamp if msg.timestamp else 0.0
            if reason in (None, SYNCING):
                if age_s < -self._cfg.future_tolerance_s:
                    self._trust.break_run()
                    reason = "future"
                elif age_s > self._cfg.controller_timeout_s:
                    reason = "late"
            if reason not in (None, SYNCING):
                raise RejectedFrame(str(reason), f"BOOM_TOOL alive counter {counter}")
        except RejectedFrame as exc:
            self.rejects[exc.reason] += 1
            self._streak = 0
            log.debug("BOOM_TOOL rejected: %s", exc)
            return self.sample(now)
        self.frames_received += 1
        self._last_rx_s = now
        self._streak = self._streak + 1 if sample == self._candidate else 1
        self._candidate = sample
        if self._streak >= self._needed and self._trust.trusted:
            self._trusted = sample
        return self.sample(now)

    def check_timeout(self, now: float) -> None:
        """After controller_timeout_s without a valid frame, trust starts over."""
        if now - self._last_rx_s <= self._cfg.controller_timeout_s or self._candidate is None:
            return
        self.timeouts += 1
        self._streak = 0
        self._candidate = None
        self._trusted = None
        self._trust.reset()
        log.warning("BOOM_TOOL silent for %.2f s", now - self._last_rx_s)
