"""BoomLink: the service's end of the CAN boom link (docs/boom-link.md), its parts wired.

Two threads own the bus. The transmit thread sends EDGE_STATUS on a
drift-free 10 Hz schedule (TickSchedule) whatever perception does, and the
pages of the current plan (PlanSlot) right after each status that names it,
until BOOM_STATUS acknowledges its id, a newer plan replaces it, or it stops
being admissible (PlanAdmission). The receive thread hands every frame to the
BoomReceiver (E2E checks, controller timeout, acknowledgements, parking).
The bus itself, its back-off, reopening and link fault are the BusKeeper's.

One lock guards the parts; no lock is held while python-can sends. All
times come from the injected Clock; only the threads' sleeps are real waits.
A bug in one step of a thread is logged and counted (`internal`) and the
thread lives on; a thread that dies anyway is logged, stops beating
(`on_beat`, the service's stage heartbeats: FAULT and no watchdog ping) and
puts the link in fault (no plan is accepted).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import can
from cantools.database import EncodeError

from edge.boomlink.admission import REFUSE_REASONS, PlanAdmission
from edge.boomlink.bus import BusKeeper
from edge.boomlink.can_log import CanLog
from edge.boomlink.clock import SYSTEM_CLOCK, Clock
from edge.boomlink.codec import (
    STATUS,
    TARGET,
    EdgeStatus,
    cycle_time_s,
    encode_status,
    encode_target_pages,
    frame_id,
)
from edge.boomlink.plans import CurrentPlan, PlanSlot
from edge.boomlink.receiver import BoomReceiver
from edge.boomlink.records import PlanEncoder
from edge.boomlink.schedule import TickSchedule
from edge.config import CanConfig, Config, ConfigError
from edge.model import Plan, ServiceState

log = logging.getLogger(__name__)

TX_THREAD = "boomlink-tx"
RX_THREAD = "boomlink-rx"
#: the link's threads, each beating through `on_beat` while it runs
LINK_THREADS = (TX_THREAD, RX_THREAD)
#: frames handled back to back before silence is judged anyway
RX_FLOOD_POLLS = 100


class BoomLink:
    """The service's side of the boom link; thread-safe; never raises on CAN errors."""

    def __init__(
        self,
        config: Config,
        sensor_names: list[str],
        *,
        bus_factory: Callable[[], can.BusABC] | None = None,
        clock: Clock = SYSTEM_CLOCK,
        on_beat: Callable[[str], None] = lambda thread: None,
    ) -> None:
        """`on_beat(thread_name)` is called by each of the link's threads (LINK_THREADS) on
        every round of its loop, for the service's stage heartbeats."""
        self._cfg: CanConfig = config.can
        if bus_factory is None and self._cfg.interface not in can.VALID_INTERFACES:
            raise ConfigError(f"config key can.interface: unknown python-can interface "
                              f"{self._cfg.interface!r} (one of {sorted(can.VALID_INTERFACES)})")
        self._clock = clock
        self._on_beat = on_beat
        self._sensor_names = list(sensor_names)
        self._status_id = frame_id(STATUS, self._cfg.source_address)
        self._target_id = frame_id(TARGET, self._cfg.source_address)
        self._period_s = cycle_time_s(STATUS)
        self._log: CanLog | None = None
        self._bus = BusKeeper(self._cfg, bus_factory or self._open_bus, clock)
        self._encoder = PlanEncoder(self._cfg)

        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []

        # guarded by _lock
        self._receiver = BoomReceiver(self._cfg, clock.monotonic())
        self._admission = PlanAdmission(self._cfg, self._receiver)
        self._plans = PlanSlot()
        self._state = ServiceState.BOOT
        self._sensors_up = tuple(False for _ in self._sensor_names)
        self._dust = False
        self._status_counter = 0
        self._state_sent: ServiceState | None = None  # the state of the last EDGE_STATUS sent
        self._target_counter = 0
        self._frames_sent = {STATUS: 0, TARGET: 0}
        self._refused = dict.fromkeys(REFUSE_REASONS, 0)
        self._status_overruns = 0

    # --- public interface ---------------------------------------------------------------

    def start(self) -> None:
        """Open the bus (and the log) and start the status scheduler and the receiver.

        An unwritable `[can] log` is a ConfigError; a bus that cannot be opened is not
        (it is retried with backoff, counted as `open` errors, and becomes link_fault).
        """
        if self._cfg.log:
            self._log = CanLog(self._cfg.log, self._cfg.channel)
        with self._lock:
            self._receiver.restart(self._clock.monotonic())
        self._bus.open()
        for name, loop in ((TX_THREAD, self._tx_loop), (RX_THREAD, self._rx_loop)):
            thread = threading.Thread(target=self._run_thread, args=(name, loop), name=name,
                                      daemon=True)
            thread.start()
            self._threads.append(thread)

    @property
    def threads(self) -> tuple[str, ...]:
        """The names of the link's threads (the stages it beats for)."""
        return LINK_THREADS

    def dead_threads(self) -> list[str]:
        """The link's threads that ended before stop(): the link is then in fault."""
        if self._stopping.is_set():
            return []
        return [thread.name for thread in self._threads if not thread.is_alive()]

    def stop(self) -> None:
        """Send STOPPING once, stop both threads, close the bus and the log."""
        with self._lock:
            self._state = ServiceState.STOPPING
            self._plans.clear()
        self._stopping.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        self._bus.clear_backoff()
        self._send_status()
        self._bus.close()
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
            return self._admission.ready(frame_set_timestamp_s, self._clock.monotonic())

    def offer_plan(self, plan: Plan) -> int | None:
        """Replace the current plan with `plan`; its id, or None when refused (counted).

        A plan whose wire content equals the unacknowledged current plan keeps
        that plan's id (PlanSlot).
        """
        link_fault = self._bus.link_fault() or bool(self.dead_threads())
        with self._lock:
            reason = self._admission.refusal(
                stopping=self._stopping.is_set(), state=self._state,
                timestamp_s=plan.timestamp_s, now=self._clock.monotonic(),
                link_fault=link_fault)
            if reason is None:
                try:
                    records = self._encoder.records(plan, self._plans.next_id())
                except (ValueError, EncodeError) as exc:
                    log.warning("plan of frame set %d refused: %s", plan.frame_set_id, exc)
                    reason = "range"
            if reason is not None:
                self._refused[reason] += 1
                return None
            plan_id = self._plans.offer(records, plan.frame_set_id, plan.timestamp_s)
        self._wake.set()
        return plan_id

    def handle_frame(self, msg: can.Message) -> None:
        """Check one received frame and apply a valid BOOM_STATUS (the receiver's core)."""
        with self._lock:
            status = self._receiver.handle(msg, self._clock.monotonic(), self._clock.time())
            if status is not None:
                self._plans.acknowledge(status.accepted_plan_id)

    def stats(self) -> dict[str, object]:
        """Counters (since start) and the current link and boom state, for metrics and logs."""
        errors = self._bus.errors()
        link_fault = self._bus.link_fault()
        dead = self.dead_threads()
        with self._lock:
            now = self._clock.monotonic()
            receiver = self._receiver
            boom = receiver.boom(now)
            plans = self._plans
            plan = plans.plan
            errors["error_frame"] += receiver.error_frames
            errors["bus_off"] += receiver.bus_off
            return {
                "frames_sent": dict(self._frames_sent),
                "frames_skipped": self._bus.frames_skipped(),
                "frames_received": receiver.frames_received,
                "frames_ignored": receiver.frames_ignored,
                "frames_syncing": receiver.frames_syncing,
                "can_errors": errors,
                "rx_rejects": dict(receiver.rejects),
                "plans_refused": dict(self._refused),
                "controller_timeouts": receiver.timeouts,
                "plans_sent": plans.plans_sent,
                "targets_sent": plans.targets_sent,
                "plans_acked": receiver.plans_acked,
                "plans_withdrawn": plans.plans_withdrawn,
                "status_overruns": self._status_overruns,
                "log_errors": self._log.errors if self._log else 0,
                "controller_alive": boom is not None,
                "controller_trust": receiver.trust,
                "controller_trust_losses": receiver.trust_losses,
                "dead_threads": dead,
                "boom_state": boom.state.name if boom else "UNKNOWN",
                "boom_in_view": bool(boom and boom.in_view),
                "accepted_plan_id": boom.accepted_plan_id if boom else 0,
                "plan_id": plan.plan_id if plan else 0,
                "plan_acked": bool(plan and plan.acked),
                "link_fault": link_fault or bool(dead),
            }

    # --- transmit -----------------------------------------------------------------------

    def _run_thread(self, name: str, loop: Callable[[], None]) -> None:
        """A link thread's body: whatever ends it before stop() is logged; its beats stop
        (`on_beat`), so the supervisor sees it as a hung stage, and stats() says link_fault."""
        try:
            loop()
        except BaseException:  # the thread ends either way; say so, once
            log.critical("boom link thread %s died; link in fault", name, exc_info=True)

    def _tx_loop(self) -> None:
        schedule = TickSchedule(self._period_s, self._clock.monotonic())
        while not self._stopping.is_set():
            self._on_beat(TX_THREAD)
            while not self._stopping.is_set():
                remaining = schedule.deadline_s() - self._clock.monotonic()
                if remaining <= 0:
                    break
                if self._wake.wait(remaining):
                    self._wake.clear()
                    self._guarded(self._send_offered)
            if self._stopping.is_set():
                break
            self._guarded(self._tick)
            skipped = schedule.ticked(self._clock.monotonic())
            if skipped:
                with self._lock:
                    self._status_overruns += skipped

    def _send_offered(self) -> None:
        """A plan just offered goes out at once; if the state changed since the last
        EDGE_STATUS (FAULT -> OK, say), a status saying so goes first, so the controller
        never sees targets after a status whose state forbids them."""
        plan = self._due_plan(on_offer=True)
        if plan is None:
            return
        with self._lock:
            stale_status = self._state_sent != self._state
        if stale_status:
            self._send_status()
        self._transmit(plan)

    def _tick(self) -> None:
        self._bus.maintain()
        plan = self._due_plan(on_offer=False)
        self._send_status()
        self._transmit(plan)

    def _guarded(self, step: Callable[[], None]) -> None:
        """Run one step of a thread; a bug in it is logged and counted, the thread lives on."""
        try:
            step()
        except Exception:
            self._bus.count("internal")
            log.exception("boom link step failed")

    def _send_status(self) -> None:
        with self._lock:
            plan = self._plans.plan
            status = EdgeStatus(
                state=self._state,
                sensors_up=self._sensors_up,
                dust=self._dust,
                plan_id=plan.plan_id if plan else 0,
                target_count=plan.count if plan else 0,
                controller_silent=not self._receiver.heard(self._clock.monotonic()),
            )
            payload = encode_status(status, self._status_counter)
        if self._send(self._status_id, payload):
            with self._lock:
                self._status_counter += 1
                self._frames_sent[STATUS] += 1
                self._state_sent = status.state

    def _due_plan(self, *, on_offer: bool) -> CurrentPlan | None:
        with self._lock:
            now = self._clock.monotonic()
            return self._plans.due(
                now, on_offer=on_offer,
                admissible=lambda plan: self._admission.admissible(self._state,
                                                                   plan.timestamp_s, now))

    def _transmit(self, plan: CurrentPlan | None) -> None:
        """Send every page of `plan`, stopping early if a newer plan replaces it or it stops
        being admissible. Admission is judged again before each page, not once per plan: a
        transmit thread descheduled mid-plan on a loaded machine must not send the rest of
        the pages to a controller the receive thread has meanwhile stopped hearing (the
        next tick withdraws the plan)."""
        if plan is None:
            return
        for record in plan.records:
            with self._lock:
                if not self._still_sendable(plan):
                    return
                pages = encode_target_pages(record, self._target_counter)
            for index, payload in enumerate(pages):
                if index:
                    with self._lock:
                        if not self._still_sendable(plan):
                            return
                if not self._send(self._target_id, payload):
                    return
                with self._lock:
                    self._target_counter += 1
                    self._frames_sent[TARGET] += 1

    def _still_sendable(self, plan: CurrentPlan) -> bool:
        """`plan` is still the current plan and admissible now (the caller holds the lock)."""
        return self._plans.plan is plan and self._admission.admissible(
            self._state, plan.timestamp_s, self._clock.monotonic())

    def _send(self, arbitration_id: int, payload: bytes) -> bool:
        msg = can.Message(arbitration_id=arbitration_id, data=payload, is_extended_id=True,
                          is_rx=False, timestamp=self._clock.time(), channel=self._cfg.channel)
        if not self._bus.send(msg):
            return False
        if self._log is not None:
            self._log.record(msg)
        return True

    def _open_bus(self) -> can.BusABC:
        return can.Bus(interface=self._cfg.interface, channel=self._cfg.channel,
                       bitrate=self._cfg.bitrate)

    # --- receive ------------------------------------------------------------------------

    def _rx_loop(self) -> None:
        busy_polls = 0
        while not self._stopping.is_set():
            self._on_beat(RX_THREAD)
            # Silence is judged at the time a poll started that came back empty: every frame
            # that arrived before it has been handled, so a thread that was itself starved
            # (queued frames, late wake-up) does not mistake its own stall for silence.
            polled_s = self._clock.monotonic()
            poll = self._bus.poll()
            if poll.pause_s:
                self._stopping.wait(poll.pause_s)
            if not poll.listened:
                continue
            if poll.msg is not None:
                self._guarded(lambda msg=poll.msg: self._receive(msg))
                busy_polls += 1
            if poll.msg is None or busy_polls >= RX_FLOOD_POLLS:  # a flood still gets judged
                busy_polls = 0
                with self._lock:
                    self._receiver.check_timeout(polled_s)

    def _receive(self, msg: can.Message) -> None:
        if self._log is not None:
            self._log.record(msg)
        self.handle_frame(msg)
