"""BusKeeper: the link's python-can bus, opened, backed off, reopened, its errors counted.

CAN errors never leave it: each failure is counted by kind (CAN_ERROR_KINDS),
the failing side backs off exponentially (retry_initial_s doubling up to
retry_max_s), the bus is reopened when the interface is lost or sends keep
failing (reopen_after in a row), and `link_fault()` turns True once errors
have persisted for fault_after_s. Thread-safe: the transmit and the receive
thread share one keeper; no lock is held while python-can sends or receives.
"""

from __future__ import annotations

import errno
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import can

from edge.boomlink.clock import Clock
from edge.config import CanConfig

log = logging.getLogger(__name__)

#: kinds of CAN errors counted in stats()["can_errors"]
CAN_ERROR_KINDS = (
    "queue_full", "bus_off", "interface_down", "interface_lost", "send", "receive",
    "error_frame", "open", "internal",
)
#: how long a receive poll waits for a frame
RX_POLL_S = 0.05


def classify_can_error(exc: BaseException) -> str:
    """The CAN_ERROR_KINDS entry of a failed send (errno where python-can gives one)."""
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    text = str(exc).lower()
    if code == errno.ENOBUFS or "buffer full" in text:
        return "queue_full"
    if code == errno.ENETDOWN:
        return "interface_down"
    if code in (errno.ENODEV, errno.ENXIO, errno.EBADF) or "closed bus" in text:
        return "interface_lost"
    return "send"


@dataclass(frozen=True, slots=True)
class Poll:
    """One receive poll: the frame (or None), how long to pause before the next poll, and
    whether the poll really listened (only then may the caller judge controller silence)."""

    msg: can.Message | None
    pause_s: float
    listened: bool


class BusKeeper:
    """The bus of one link; `send` and `poll` never raise on CAN errors."""

    def __init__(self, cfg: CanConfig, factory: Callable[[], can.BusABC], clock: Clock) -> None:
        self._cfg = cfg
        self._factory = factory
        self._clock = clock
        self._lock = threading.Lock()
        self._bus: can.BusABC | None = None
        self._reopen = False
        self._retry_at_s = -math.inf
        self._tx_streak = 0
        self._tx_failing_since: float | None = None
        self._rx_failing_since: float | None = None
        self._rx_backoff_s = cfg.retry_initial_s
        self._errors = dict.fromkeys(CAN_ERROR_KINDS, 0)
        self._skipped = 0

    # --- opening and closing -------------------------------------------------------------

    def open(self) -> None:
        """Open the bus; a failure is counted as `open` and retried by `maintain` after backoff."""
        try:
            bus = self._factory()
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            with self._lock:
                self._errors["open"] += 1
                if self._tx_failing_since is None:
                    log.error("cannot open CAN bus %s:%s: %s", self._cfg.interface,
                              self._cfg.channel, exc)
                self._tx_failure_locked(self._clock.monotonic())
            return
        with self._lock:
            self._bus = bus
            self._reopen = False

    def maintain(self) -> None:
        """Reopen a lost or persistently failing bus once its backoff has passed."""
        with self._lock:
            if (self._bus is not None and not self._reopen) or \
                    self._clock.monotonic() < self._retry_at_s:
                return
        self.close()
        self.open()

    def close(self) -> None:
        with self._lock:
            bus, self._bus = self._bus, None
        if bus is None:
            return
        try:
            bus.shutdown()
        except (can.CanError, OSError) as exc:
            log.warning("closing CAN bus: %s", exc)

    def clear_backoff(self) -> None:
        """Let the next send try at once (the last frame before stopping must not be skipped)."""
        with self._lock:
            self._retry_at_s = -math.inf

    # --- traffic ----------------------------------------------------------------------------

    def send(self, msg: can.Message) -> bool:
        """Send `msg`; False (counted) when skipped in a backoff or when the send failed."""
        now = self._clock.monotonic()
        with self._lock:
            bus = self._bus
            if bus is None or now < self._retry_at_s:
                self._skipped += 1
                return False
        try:
            bus.send(msg, timeout=self._cfg.send_timeout_s)
        except (can.CanError, OSError) as exc:
            self._send_failed(exc, now)
            return False
        with self._lock:
            self._tx_streak = 0
            self._tx_failing_since = None
        return True

    def poll(self) -> Poll:
        """Wait up to RX_POLL_S for a frame; a receive error is counted, backs off and
        marks the bus for reopening."""
        with self._lock:
            bus = self._bus
        if bus is None:
            return Poll(None, RX_POLL_S, True)
        try:
            msg = bus.recv(timeout=RX_POLL_S)
        except (can.CanError, OSError, ValueError) as exc:
            with self._lock:
                if bus is not self._bus:  # closed or reopened meanwhile: not this bus's error
                    return Poll(None, 0.0, False)
                self._errors["receive"] += 1
                if self._rx_failing_since is None:
                    self._rx_failing_since = self._clock.monotonic()
                    log.warning("CAN receive failed: %s", exc)
                self._reopen = True
                pause_s = self._rx_backoff_s
                self._rx_backoff_s = min(pause_s * 2, self._cfg.retry_max_s)
            return Poll(None, pause_s, False)
        with self._lock:
            self._rx_backoff_s = self._cfg.retry_initial_s
            self._rx_failing_since = None
        return Poll(msg, 0.0, True)

    def count(self, kind: str) -> None:
        """Count an error seen outside the bus calls (error frames, a bug in a thread's step)."""
        with self._lock:
            self._errors[kind] += 1

    def link_fault(self) -> bool:
        """True once sending or receiving has kept failing for fault_after_s."""
        now = self._clock.monotonic()
        with self._lock:
            return any(
                since is not None and now - since >= self._cfg.fault_after_s
                for since in (self._tx_failing_since, self._rx_failing_since)
            )

    def errors(self) -> dict[str, int]:
        with self._lock:
            return dict(self._errors)

    def frames_skipped(self) -> int:
        """Frames not sent because the bus was closed or backing off."""
        with self._lock:
            return self._skipped

    # --- failures ---------------------------------------------------------------------------

    def _send_failed(self, exc: BaseException, now: float) -> None:
        kind = classify_can_error(exc)
        with self._lock:
            self._errors[kind] += 1
            if self._tx_failing_since is None:
                log.warning("CAN send failed (%s): %s", kind, exc)
            self._tx_failure_locked(now)
            if kind in ("interface_lost", "interface_down") or \
                    self._tx_streak >= self._cfg.reopen_after:
                self._reopen = True

    def _tx_failure_locked(self, now: float) -> None:
        self._tx_streak += 1
        if self._tx_failing_since is None:
            self._tx_failing_since = now
        self._retry_at_s = now + min(self._cfg.retry_initial_s * 2 ** (self._tx_streak - 1),
                                     self._cfg.retry_max_s)
