"""BoomLink: the service's end of the CAN boom link (docs/boom-link.md).

Two threads own the bus. The transmit thread sends EDGE_STATUS on a
drift-free 10 Hz schedule (tick k at start + k * period) whatever perception
does, and the pages of the current plan right after each status that names
it (and at once when a plan is offered and no plan went out in the current
period), until BOOM_STATUS acknowledges its id, a newer plan replaces it, or
it stops being admissible (service cannot see, boom not parked and clear,
controller silent, plan older than plan_hold_s): at most one burst of pages
per period, which bounds the bus load. The receive thread E2E-checks BOOM_STATUS,
times the controller out, and records acknowledgements and parking.

CAN errors never leave the threads: they are counted by kind, the failing
side backs off exponentially (capped), the bus is reopened when errors
persist or the interface is lost, and `stats()["link_fault"]` turns True
once errors have persisted for fault_after_s so the service can report FAULT.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np
from cantools.database import EncodeError

from edge.boomlink.can_log import CanLog
from edge.boomlink.codec import (
    BOOM,
    MAX_PLAN_ID,
    REJECT_REASONS,
    STATUS,
    TARGET,
    AliveCounterCheck,
    BoomState,
    BoomStatus,
    EdgeStatus,
    RejectedFrame,
    TargetRecord,
    cycle_time_s,
    decode_boom_status,
    encode_status,
    encode_target_pages,
    frame_id,
    message,
)
from edge.config import CanConfig, Config, ConfigError
from edge.model import Plan, ServiceState

log = logging.getLogger(__name__)

#: kinds of CAN errors counted in stats()["can_errors"]
CAN_ERROR_KINDS = (
    "queue_full", "bus_off", "interface_down", "interface_lost", "send", "receive",
    "error_frame", "open", "internal",
)
#: reasons offer_plan() refuses a plan, counted in stats()["plans_refused"]
REFUSE_REASONS = ("stopped", "state", "not_ready", "link_fault", "range")
#: service states in which targets may go out
SEEING_STATES = (ServiceState.OK, ServiceState.DEGRADED)
#: socketcan error frame class bit for bus-off (linux/can/error.h CAN_ERR_BUSOFF)
CAN_ERR_BUSOFF = 0x40
RX_POLL_S = 0.05
#: frames handled back to back before silence is judged anyway
RX_FLOOD_POLLS = 100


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


@dataclass(slots=True)
class _Plan:
    plan_id: int
    frame_set_id: int
    timestamp_s: float
    records: tuple[TargetRecord, ...]
    acked: bool = False

    @property
    def count(self) -> int:
        return self.records[0].count


class BoomLink:
    """The service's side of the boom link; thread-safe; never raises on CAN errors."""

    def __init__(
        self,
        config: Config,
        sensor_names: list[str],
        *,
        bus_factory: Callable[[], can.BusABC] | None = None,
    ) -> None:
        self._cfg: CanConfig = config.can
        if bus_factory is None and self._cfg.interface not in can.VALID_INTERFACES:
            raise ConfigError(f"config key can.interface: unknown python-can interface "
                              f"{self._cfg.interface!r} (one of {sorted(can.VALID_INTERFACES)})")
        self._sensor_names = list(sensor_names)
        self._bus_factory = bus_factory or self._open_bus
        self._status_id = frame_id(STATUS, self._cfg.source_address)
        self._target_id = frame_id(TARGET, self._cfg.source_address)
        self._boom_id = frame_id(BOOM, self._cfg.controller_address)
        self._period_s = cycle_time_s(STATUS)
        self._boom_frame = self._cfg.target_frame == "boom"
        self._world_to_boom = np.asarray(self._cfg.boom_transform, dtype=float)
        self._max_difficulty = float(message(TARGET).get_signal_by_name("Difficulty").maximum)
        self._log: CanLog | None = None

        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._bus: can.BusABC | None = None
        self._reopen = False
        self._started_s = time.monotonic()

        # transmit side (guarded by _lock)
        self._state = ServiceState.BOOT
        self._sensors_up = tuple(False for _ in self._sensor_names)
        self._dust = False
        self._plan: _Plan | None = None
        self._last_plan_id = 0
        self._status_counter = 0
        self._target_counter = 0
        self._tick_s = -math.inf
        self._plan_tx_s = -math.inf
        self._retry_at_s = -math.inf
        self._tx_streak = 0
        self._tx_failing_since: float | None = None
        self._rx_failing_since: float | None = None

        # receive side (guarded by _lock)
        self._boom: BoomStatus | None = None
        self._alive = False
        self._last_rx_s = self._started_s
        self._startup_timeout_counted = False
        self._park_s = math.inf
        self._counter_check = AliveCounterCheck()

        self._frames_sent = {STATUS: 0, TARGET: 0}
        self._frames_skipped = 0
        self._frames_received = 0
        self._frames_ignored = 0
        self._errors = dict.fromkeys(CAN_ERROR_KINDS, 0)
        self._rejects = dict.fromkeys(REJECT_REASONS, 0)
        self._refused = dict.fromkeys(REFUSE_REASONS, 0)
        self._timeouts = 0
        self._plans_sent = 0
        self._targets_sent = 0
        self._plans_acked = 0
        self._plans_withdrawn = 0
        self._status_overruns = 0

    # --- public interface ---------------------------------------------------------------

    def start(self) -> None:
        """Open the bus (and the log) and start the status scheduler and the receiver.

        An unwritable `[can] log` is a ConfigError; a bus that cannot be opened is not
        (it is retried with backoff, counted as `open` errors, and becomes link_fault).
        """
        if self._cfg.log:
            self._log = CanLog(self._cfg.log, self._cfg.channel)
        self._started_s = time.monotonic()
        with self._lock:
            self._last_rx_s = self._started_s
        self._try_open()
        for name, target in (("boomlink-tx", self._tx_loop), ("boomlink-rx", self._rx_loop)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        """Send STOPPING once, stop both threads, close the bus and the log."""
        with self._lock:
            self._state = ServiceState.STOPPING
            self._plan = None
        self._stopping.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        self._retry_at_s = -math.inf
        self._send_status()
        self._close_bus()
        if self._log is not None:
            self._log.close()

    def set_status(self, state: ServiceState, sensors_up: dict[str, bool], dust: bool) -> None:
        """What the next EDGE_STATUS says; a state that cannot see withdraws an unacked plan."""
        with self._lock:
            if self._stopping.is_set():
                return
            self._state = ServiceState(state)
            self._sensors_up = tuple(bool(sensors_up.get(name, False))
                                     for name in self._sensor_names)
            self._dust = bool(dust)

    def ready_for_plan(self, frame_set_timestamp_s: float) -> bool:
        """True when a plan from a frame set taken at that time may go to the boom."""
        with self._lock:
            return self._ready_locked(frame_set_timestamp_s, time.monotonic())

    def offer_plan(self, plan: Plan) -> int | None:
        """Replace the current plan with `plan`; its id, or None when refused (counted).

        A plan whose wire content equals the unacknowledged current plan keeps
        that plan's id (only its age is refreshed), so jitter-free repeats do
        not churn ids while the controller assembles the pages.
        """
        now = time.monotonic()
        with self._lock:
            reason = self._refusal_locked(plan, now)
            if reason is None:
                plan_id = self._last_plan_id % MAX_PLAN_ID + 1
                try:
                    records = self._records(plan, plan_id)
                except (ValueError, EncodeError) as exc:
                    log.warning("plan of frame set %d refused: %s", plan.frame_set_id, exc)
                    reason = "range"
            if reason is not None:
                self._refused[reason] += 1
                return None
            current = self._plan
            if current is not None and not current.acked and _same_content(current, records):
                current.timestamp_s = max(current.timestamp_s, plan.timestamp_s)
                current.frame_set_id = plan.frame_set_id
                return current.plan_id
            self._last_plan_id = plan_id
            self._plan = _Plan(plan_id, plan.frame_set_id, plan.timestamp_s, records)
            self._plans_sent += 1
            self._targets_sent += records[0].count
        self._wake.set()
        return plan_id

    def stats(self) -> dict[str, object]:
        """Counters (since start) and the current link and boom state, for metrics and logs."""
        now = time.monotonic()
        with self._lock:
            heard = self._heard_locked(now)
            boom = self._boom if heard else None
            plan = self._plan
            return {
                "frames_sent": dict(self._frames_sent),
                "frames_skipped": self._frames_skipped,
                "frames_received": self._frames_received,
                "frames_ignored": self._frames_ignored,
                "can_errors": dict(self._errors),
                "rx_rejects": dict(self._rejects),
                "plans_refused": dict(self._refused),
                "controller_timeouts": self._timeouts,
                "plans_sent": self._plans_sent,
                "targets_sent": self._targets_sent,
                "plans_acked": self._plans_acked,
                "plans_withdrawn": self._plans_withdrawn,
                "status_overruns": self._status_overruns,
                "log_errors": self._log.errors if self._log else 0,
                "controller_alive": heard,
                "boom_state": boom.state.name if boom else "UNKNOWN",
                "boom_in_view": bool(boom and boom.in_view),
                "accepted_plan_id": boom.accepted_plan_id if boom else 0,
                "plan_id": plan.plan_id if plan else 0,
                "plan_acked": bool(plan and plan.acked),
                "link_fault": self._link_fault_locked(now),
            }

    # --- plan admission -----------------------------------------------------------------

    def _ready_locked(self, timestamp_s: float, now: float) -> bool:
        boom = self._boom
        return (
            self._heard_locked(now)
            and boom is not None
            and boom.state == BoomState.PARKED
            and not boom.in_view
            and timestamp_s > self._park_s
            and now - timestamp_s <= self._cfg.plan_hold_s
        )

    def _heard_locked(self, now: float) -> bool:
        """Controller alive, judged from here too: a starved receiver must not vouch for it."""
        return self._alive and now - self._last_rx_s <= self._cfg.controller_timeout_s

    def _refusal_locked(self, plan: Plan, now: float) -> str | None:
        if self._stopping.is_set():
            return "stopped"
        if self._state not in SEEING_STATES:
            return "state"
        if not self._ready_locked(plan.timestamp_s, now):
            return "not_ready"
        if self._link_fault_locked(now):
            return "link_fault"
        return None

    def _records(self, plan: Plan, plan_id: int) -> tuple[TargetRecord, ...]:
        """The plan's targets in the wire frame, checked against the DBC by encoding them."""
        targets = sorted(plan.targets, key=lambda target: target.order)[: self._cfg.max_targets]
        if not targets:
            empty = TargetRecord(plan_id, 0, 0, self._boom_frame, 0.0, (0.0, 0.0, 0.0),
                                 (0.0, 0.0, 0.0))
            records: tuple[TargetRecord, ...] = (empty,)
        else:
            records = tuple(
                self._record(target.break_point_m, target.normal, target.difficulty,
                             plan_id, index, len(targets))
                for index, target in enumerate(targets)
            )
        for record in records:
            encode_target_pages(record, 0)  # raises EncodeError for values off the wire's range
        return records

    def _record(self, point_m: np.ndarray, normal: np.ndarray, difficulty: float,
                plan_id: int, index: int, count: int) -> TargetRecord:
        point = np.asarray(point_m, dtype=float).reshape(3)
        direction = np.asarray(normal, dtype=float).reshape(3)
        if self._boom_frame:
            point = self._world_to_boom[:3, :3] @ point + self._world_to_boom[:3, 3]
            direction = self._world_to_boom[:3, :3] @ direction
        length = float(np.linalg.norm(direction))
        if not (np.all(np.isfinite(point)) and math.isfinite(length) and length > 0):
            raise ValueError(f"target {index}: break point or normal is not finite")
        if not math.isfinite(difficulty):
            raise ValueError(f"target {index}: difficulty is not finite")
        direction = direction / length
        return TargetRecord(
            plan_id=plan_id,
            index=index,
            count=count,
            boom_frame=self._boom_frame,
            difficulty=round(min(max(float(difficulty), 0.0), self._max_difficulty), 2),
            point_m=tuple(round(float(v), 3) for v in point),  # type: ignore[arg-type]
            normal=tuple(round(float(v), 4) for v in direction),  # type: ignore[arg-type]
        )

    # --- transmit -----------------------------------------------------------------------

    def _tx_loop(self) -> None:
        start = time.monotonic()
        tick = 0
        while not self._stopping.is_set():
            deadline = start + tick * self._period_s
            while not self._stopping.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                if self._wake.wait(remaining):
                    self._wake.clear()
                    self._guarded(lambda: self._transmit(self._due_plan(on_offer=True)))
            if self._stopping.is_set():
                break
            self._guarded(self._tick)
            tick += 1
            behind = time.monotonic() - (start + tick * self._period_s)
            if behind > self._period_s:
                skipped = int(behind // self._period_s)
                tick += skipped
                with self._lock:
                    self._status_overruns += skipped

    def _tick(self) -> None:
        self._maintain_bus()
        plan = self._due_plan(on_offer=False)
        self._send_status()
        self._transmit(plan)

    def _guarded(self, step: Callable[[], None]) -> None:
        """Run one step of a thread; a bug in it is logged and counted, the thread lives on."""
        try:
            step()
        except Exception:
            with self._lock:
                self._errors["internal"] += 1
            log.exception("boom link step failed")

    def _send_status(self) -> None:
        with self._lock:
            plan = self._plan
            status = EdgeStatus(
                state=self._state,
                sensors_up=self._sensors_up,
                dust=self._dust,
                plan_id=plan.plan_id if plan else 0,
                target_count=plan.count if plan else 0,
                controller_silent=not self._heard_locked(time.monotonic()),
            )
            payload = encode_status(status, self._status_counter)
        if self._send(self._status_id, payload):
            with self._lock:
                self._status_counter += 1
                self._frames_sent[STATUS] += 1

    def _due_plan(self, *, on_offer: bool) -> _Plan | None:
        """The plan whose pages go out now, withdrawing it first if it is no longer admissible.

        A tick always repeats an unacknowledged plan (right after the status
        that names it); an offer between ticks is sent at once only if no plan
        went out in this period yet, so pages use at most one burst per period.
        """
        now = time.monotonic()
        with self._lock:
            if not on_offer:
                self._tick_s = now
            plan = self._plan
            if plan is None or plan.acked:
                return None
            if self._state not in SEEING_STATES or not self._ready_locked(plan.timestamp_s, now):
                self._plan = None
                self._plans_withdrawn += 1
                return None
            if on_offer and self._plan_tx_s >= self._tick_s:
                return None
            self._plan_tx_s = now
            return plan

    def _transmit(self, plan: _Plan | None) -> None:
        """Send every page of `plan`, stopping early if a newer plan replaces it."""
        if plan is None:
            return
        for record in plan.records:
            with self._lock:
                if self._plan is not plan:
                    return
                pages = encode_target_pages(record, self._target_counter)
            for payload in pages:
                if not self._send(self._target_id, payload):
                    return
                with self._lock:
                    self._target_counter += 1
                    self._frames_sent[TARGET] += 1

    def _send(self, arbitration_id: int, payload: bytes) -> bool:
        now = time.monotonic()
        bus = self._bus
        if bus is None or now < self._retry_at_s:
            with self._lock:
                self._frames_skipped += 1
            return False
        msg = can.Message(arbitration_id=arbitration_id, data=payload, is_extended_id=True,
                          is_rx=False, timestamp=time.time(), channel=self._cfg.channel)
        try:
            bus.send(msg, timeout=self._cfg.send_timeout_s)
        except (can.CanError, OSError) as exc:
            self._tx_failed(exc, now)
            return False
        with self._lock:
            self._tx_streak = 0
            self._tx_failing_since = None
        if self._log is not None:
            self._log.record(msg)
        return True

    def _tx_failed(self, exc: BaseException, now: float) -> None:
        kind = classify_can_error(exc)
        with self._lock:
            self._errors[kind] += 1
            self._tx_streak += 1
            if self._tx_failing_since is None:
                self._tx_failing_since = now
                log.warning("CAN send failed (%s): %s", kind, exc)
            backoff = min(self._cfg.retry_initial_s * 2 ** (self._tx_streak - 1),
                          self._cfg.retry_max_s)
            self._retry_at_s = now + backoff
            if kind in ("interface_lost", "interface_down") or \
                    self._tx_streak >= self._cfg.reopen_after:
                self._reopen = True

    def _link_fault_locked(self, now: float) -> bool:
        return any(
            since is not None and now - since >= self._cfg.fault_after_s
            for since in (self._tx_failing_since, self._rx_failing_since)
        )

    # --- bus ----------------------------------------------------------------------------

    def _open_bus(self) -> can.BusABC:
        return can.Bus(interface=self._cfg.interface, channel=self._cfg.channel,
                       bitrate=self._cfg.bitrate)

    def _try_open(self) -> None:
        try:
            bus = self._bus_factory()
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            now = time.monotonic()
            with self._lock:
                self._errors["open"] += 1
                self._tx_streak += 1
                if self._tx_failing_since is None:
                    self._tx_failing_since = now
                    log.error("cannot open CAN bus %s:%s: %s", self._cfg.interface,
                              self._cfg.channel, exc)
                self._retry_at_s = now + min(
                    self._cfg.retry_initial_s * 2 ** (self._tx_streak - 1), self._cfg.retry_max_s)
            return
        self._bus = bus
        self._reopen = False

    def _maintain_bus(self) -> None:
        """Reopen a lost or persistently failing bus once its backoff has passed."""
        if (self._bus is not None and not self._reopen) or time.monotonic() < self._retry_at_s:
            return
        self._close_bus()
        self._try_open()

    def _close_bus(self) -> None:
        bus, self._bus = self._bus, None
        if bus is None:
            return
        try:
            bus.shutdown()
        except (can.CanError, OSError) as exc:
            log.warning("closing CAN bus: %s", exc)

    # --- receive ------------------------------------------------------------------------

    def _rx_loop(self) -> None:
        backoff = self._cfg.retry_initial_s
        busy_polls = 0
        while not self._stopping.is_set():
            bus = self._bus
            msg = None
            # Silence is judged at the time a poll started that came back empty: every frame
            # that arrived before it has been handled, so a thread that was itself starved
            # (queued frames, late wake-up) does not mistake its own stall for silence.
            polled_s = time.monotonic()
            if bus is None:
                self._stopping.wait(RX_POLL_S)
            else:
                try:
                    msg = bus.recv(timeout=RX_POLL_S)
                except (can.CanError, OSError, ValueError) as exc:
                    if bus is self._bus and not self._stopping.is_set():
                        self._rx_failed(exc)
                        self._stopping.wait(backoff)
                        backoff = min(backoff * 2, self._cfg.retry_max_s)
                    continue
                backoff = self._cfg.retry_initial_s
                with self._lock:
                    self._rx_failing_since = None
            if msg is not None:
                self._guarded(lambda msg=msg: self._receive(msg))
                busy_polls += 1
            if msg is None or busy_polls >= RX_FLOOD_POLLS:  # a flood still gets judged
                busy_polls = 0
                self._check_timeout(polled_s)

    def _receive(self, msg: can.Message) -> None:
        if self._log is not None:
            self._log.record(msg)
        self.handle_frame(msg)

    def _rx_failed(self, exc: BaseException) -> None:
        with self._lock:
            self._errors["receive"] += 1
            if self._rx_failing_since is None:
                self._rx_failing_since = time.monotonic()
                log.warning("CAN receive failed: %s", exc)
            self._reopen = True

    def handle_frame(self, msg: can.Message) -> None:
        """Check one received frame and apply a valid BOOM_STATUS (the receiver's core)."""
        now = time.monotonic()
        if msg.is_error_frame:
            with self._lock:
                self._errors["error_frame"] += 1
                if msg.arbitration_id & CAN_ERR_BUSOFF:
                    self._errors["bus_off"] += 1
            return
        same_pgn = (msg.arbitration_id >> 8) & 0x3FFFF == (self._boom_id >> 8) & 0x3FFFF
        if not msg.is_extended_id or msg.is_remote_frame or not same_pgn:
            with self._lock:
                self._frames_ignored += 1
            return
        try:
            if msg.arbitration_id & 0xFF != self._cfg.controller_address:
                raise RejectedFrame("source", f"BOOM_STATUS from {msg.arbitration_id & 0xFF:#04x}")
            counter, status = decode_boom_status(msg.arbitration_id, bytes(msg.data))
        except RejectedFrame as exc:
            with self._lock:
                self._rejects[exc.reason] += 1
            log.debug("BOOM_STATUS rejected: %s", exc)
            return
        age_s = time.time() - msg.timestamp if msg.timestamp else 0.0
        with self._lock:
            reason = self._counter_check.check(counter)
            if reason is None and age_s > self._cfg.controller_timeout_s:
                reason = "late"  # in sequence, but too old to say where the boom is now
            if reason is not None:
                self._rejects[reason] += 1
                return
            self._accept_locked(status, now)

    def _accept_locked(self, status: BoomStatus, now: float) -> None:
        previous = self._boom if self._alive else None
        previous_accepted = self._boom.accepted_plan_id if self._boom else 0
        was_clear = previous is not None and _parked_clear(previous)
        self._boom = status
        self._alive = True
        self._last_rx_s = now
        self._frames_received += 1
        if _parked_clear(status) and not was_clear:
            self._park_s = now
        if status.accepted_plan_id not in (0, previous_accepted):
            self._plans_acked += 1
        plan = self._plan
        if plan is not None and status.accepted_plan_id == plan.plan_id:
            plan.acked = True

    def _check_timeout(self, now: float) -> None:
        with self._lock:
            if now - self._last_rx_s <= self._cfg.controller_timeout_s:
                return
            if self._alive:
                self._alive = False
                self._timeouts += 1
                self._counter_check.reset()
                log.warning("boom controller silent for %.2f s", now - self._last_rx_s)
            elif not self._startup_timeout_counted and self._boom is None:
                self._startup_timeout_counted = True
                self._timeouts += 1
                log.warning("no BOOM_STATUS within %.2f s of start", self._cfg.controller_timeout_s)


def _parked_clear(status: BoomStatus) -> bool:
    return status.state == BoomState.PARKED and not status.in_view


def _same_content(plan: _Plan, records: tuple[TargetRecord, ...]) -> bool:
    return len(plan.records) == len(records) and all(
        dataclasses.replace(old, plan_id=0) == dataclasses.replace(new, plan_id=0)
        for old, new in zip(plan.records, records, strict=True)
    )
