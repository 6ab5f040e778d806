"""BoomReceiver: what the edge knows about the boom controller, from its BOOM_STATUS frames.

Pure logic (the caller passes the time): `handle` E2E-checks one received
frame (source address, length, CRC, data id, DBC decode and range), runs its
alive counter through SequenceTrust, judges its reception timestamp (older
than controller_timeout_s: `late`; ahead of the wall clock by more than
future_tolerance_s: `future`, which also breaks trust) and applies a
BOOM_STATUS only while the controller is trusted; `check_timeout` declares
the controller silent after controller_timeout_s without an applied frame and
forgets the counter sequence after as long without an E2E-valid one. Until
trust is back the controller counts as not heard: no plan goes out and
EDGE_STATUS says ControllerSilent. Not thread-safe: the link calls it under
its lock.
"""

from __future__ import annotations

import logging
import math

import can

from edge.boomlink.codec import (
    BOOM,
    REJECT_REASONS,
    BoomState,
    BoomStatus,
    RejectedFrame,
    decode_boom_status,
    frame_id,
)
from edge.boomlink.trust import SYNCING, SequenceTrust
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
        self._trust = SequenceTrust(cfg.trust_after_frames)
        self._boom: BoomStatus | None = None
        self._alive = False
        self._last_rx_s = started_s
        self._last_valid_s = started_s
        self._startup_timeout_counted = False
        #: when the boom last became parked and clear (monotonic); plans need later frame sets
        self.park_s = math.inf
        self.frames_received = 0
        self.frames_ignored = 0
        #: E2E-valid, in-sequence frames not applied because trust was not yet back
        self.frames_syncing = 0
        self.error_frames = 0
        self.bus_off = 0
        self.rejects = dict.fromkeys(REJECT_REASONS, 0)
        self.timeouts = 0
        self.plans_acked = 0

    def restart(self, now: float) -> None:
        """Start the silence timer afresh (the link started listening at `now`)."""
        self._last_rx_s = now
        self._last_valid_s = now

    @property
    def trust(self) -> str:
        """The controller's trust state (NO_DATA, SYNCING, TRUSTED)."""
        return self._trust.state.name

    @property
    def trust_losses(self) -> int:
        """Times trust was lost to a repeated or skipped counter or a future timestamp."""
        return self._trust.losses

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
        self._last_valid_s = now
        reason = self._trust.step(counter)
        if reason in (None, SYNCING):
            if age_s < -self._cfg.future_tolerance_s:
                self._trust.break_run()  # stamped ahead of our clock: its age is unknown
                reason = "future"
            elif age_s > self._cfg.controller_timeout_s:
                reason = "late"  # in sequence, but too old to say where the boom is now
        if self._alive and not self._trust.trusted:
            self._alive = False
            log.warning("boom controller no longer trusted (%s)", reason)
        if reason == SYNCING:
            self.frames_syncing += 1
            return None
        if reason is not None:
            self.rejects[reason] += 1
            return None
        self._accept(status, now)
        return status

    def check_timeout(self, now: float) -> None:
        """Declare the controller silent when no frame was applied for controller_timeout_s;
        forget the counter sequence when no E2E-valid frame came for as long."""
        if now - self._last_valid_s > self._cfg.controller_timeout_s:
            self._trust.reset()
        if now - self._last_rx_s <= self._cfg.controller_timeout_s:
            return
        if self._alive:
            self._alive = False
            self.timeouts += 1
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
