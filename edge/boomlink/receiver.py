"""BoomReceiver: what the edge knows about the boom controller, from its BOOM_STATUS frames.

Pure logic (the caller passes the time): `handle` E2E-checks one received
frame (source address, length, CRC, data id, DBC decode and range, alive
counter, age) and applies a valid BOOM_STATUS; `check_timeout` declares the
controller silent after controller_timeout_s without a valid frame. Not
thread-safe: the link calls it under its lock.
"""

from __future__ import annotations

import logging
import math

import can

from edge.boomlink.codec import (
    BOOM,
    REJECT_REASONS,
    AliveCounterCheck,
    BoomState,
    BoomStatus,
    RejectedFrame,
    decode_boom_status,
    frame_id,
)
from edge.config import CanConfig

log = logging.getLogger(__name__)

#: socketcan error frame class bit for bus-off (linux/can/error.h CAN_ERR_BUSOFF)
CAN_ERR_BUSOFF = 0x40


def parked_clear(status: BoomStatus) -> bool:
    """The boom is parked and out of the sensors' view: the only state plans are made in."""
    return status.state == BoomState.PARKED and not status.in_view


class BoomReceiver:
    """The controller's state as last heard, and the counters of what was received."""

    def __init__(self, cfg: CanConfig, started_s: float) -> None:
        self._cfg = cfg
        self._boom_id = frame_id(BOOM, cfg.controller_address)
        self._counter_check = AliveCounterCheck()
        self._boom: BoomStatus | None = None
        self._alive = False
        self._last_rx_s = started_s
        self._startup_timeout_counted = False
        #: when the boom last became parked and clear (monotonic); plans need later frame sets
        self.park_s = math.inf
        self.frames_received = 0
        self.frames_ignored = 0
        self.error_frames = 0
        self.bus_off = 0
        self.rejects = dict.fromkeys(REJECT_REASONS, 0)
        self.timeouts = 0
        self.plans_acked = 0

    def restart(self, now: float) -> None:
        """Start the silence timer afresh (the link started listening at `now`)."""
        self._last_rx_s = now

    def heard(self, now: float) -> bool:
        """Controller alive, judged from here too: a starved receiver must not vouch for it."""
        return self._alive and now - self._last_rx_s <= self._cfg.controller_timeout_s

    def boom(self, now: float) -> BoomStatus | None:
        """The controller's last valid status while it is heard, else None."""
        return self._boom if self.heard(now) else None

    def handle(self, msg: can.Message, now: float, wall_now: float) -> BoomStatus | None:
        """Check one received frame; the BOOM_STATUS it carried when it was valid and applied.

        `now` is monotonic; `wall_now` the epoch time the frame's timestamp is judged by.
        """
        if msg.is_error_frame:
            self.error_frames += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self.bus_off += 1
            return None
        same_pgn = (msg.arbitration_id >> 8) & 0x3FFFF == (self._boom_id >> 8) & 0x3FFFF
        if not msg.is_extended_id or msg.is_remote_frame or not same_pgn:
            self.frames_ignored += 1
            return None
        try:
            if msg.arbitration_id & 0xFF != self._cfg.controller_address:
                raise RejectedFrame("source", f"BOOM_STATUS from {msg.arbitration_id & 0xFF:#04x}")
            counter, status = decode_boom_status(msg.arbitration_id, bytes(msg.data))
        except RejectedFrame as exc:
            self.rejects[exc.reason] += 1
            log.debug("BOOM_STATUS rejected: %s", exc)
            return None
        age_s = wall_now - msg.timestamp if msg.timestamp else 0.0
        reason = self._counter_check.check(counter)
        if reason is None and age_s > self._cfg.controller_timeout_s:
            reason = "late"  # in sequence, but too old to say where the boom is now
        if reason is not None:
            self.rejects[reason] += 1
            return None
        self._accept(status, now)
        return status

    def check_timeout(self, now: float) -> None:
        """Declare the controller silent when no valid frame came for controller_timeout_s."""
        if now - self._last_rx_s <= self._cfg.controller_timeout_s:
            return
        if self._alive:
            self._alive = False
            self.timeouts += 1
            self._counter_check.reset()
            log.warning("boom controller silent for %.2f s", now - self._last_rx_s)
        elif not self._startup_timeout_counted and self._boom is None:
            self._startup_timeout_counted = True
            self.timeouts += 1
            log.warning("no BOOM_STATUS within %.2f s of start", self._cfg.controller_timeout_s)

    def _accept(self, status: BoomStatus, now: float) -> None:
        previous = self._boom if self._alive else None
        previous_accepted = self._boom.accepted_plan_id if self._boom else 0
        was_clear = previous is not None and parked_clear(previous)
        self._boom = status
        self._alive = True
        self._last_rx_s = now
        self.frames_received += 1
        if parked_clear(status) and not was_clear:
            self.park_s = now
        if status.accepted_plan_id not in (0, previous_accepted):
            self.plans_acked += 1
