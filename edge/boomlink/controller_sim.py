"""SimBoomController: a boom controller on the same (virtual) CAN channel, from the docs alone.

It does what a vendor's controller does with our protocol: E2E-checks every
EDGE_STATUS and EDGE_TARGET frame, assembles a plan's pages, accepts a
complete plan only while parked and while EDGE_STATUS (not silent, OK or
DEGRADED) names that plan id, acknowledges it in BOOM_STATUS, then moves into
the sensors' view, strikes the first target after strike_delay_s (the last
strike_s of it STRIKING), calls `on_strike` with the world point (converting
back from the boom frame when TargetFrame says BOOM, with its own true boom
pose), and parks. BOOM_STATUS goes out at 10 Hz with its own alive counter
and CRC. In tool calibration mode (`tool_calibration=True`, the mode an
operator switches on for `edge calibrate boom`) BOOM_TOOL goes out at 10 Hz
too: `touch(world_point)` is the operator touching a point and recording it,
reported from the true pose with `[boom_sim] tool_noise_m` of noise per axis.

`[boom_sim] fault` makes it a hostile controller from `fault_at_s` after
start on, for the link's fault tests: `frozen` repeats its last BOOM_STATUS
frame byte for byte (same alive counter) forever, `stepping` steps the alive
counter by 2, `future` stamps every frame FUTURE_S ahead of the wall clock
(python-can's virtual bus keeps a sender's timestamp; on a real bus the
receiving host stamps frames, and a clock stepped back looks the same),
`silent` sends nothing. `turn(fault)` switches it to another mode (or back to
"none") mid-run, as a controller that fails and is mended: the whole-service
test takes one service through every mode.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
import typing
from collections.abc import Callable

import can
import numpy as np

from edge.boomlink.codec import (
    BOOM,
    REJECT_REASONS,
    STATUS,
    TARGET,
    TARGET_PAGES,
    TOOL,
    AliveCounterCheck,
    BoomState,
    BoomStatus,
    EdgeStatus,
    RejectedFrame,
    ToolSample,
    cycle_time_s,
    decode_status,
    decode_target_page,
    encode_boom_status,
    encode_boom_tool,
    frame_id,
)
from edge.config import BoomSimConfig, Config, ConfigError
from edge.model import ServiceState

log = logging.getLogger(__name__)

SEEING_STATES = (ServiceState.OK, ServiceState.DEGRADED)
#: where the simulated tool tip is before the first touch (boom base frame, metres)
PARKED_TIP_M = (1.0, 0.0, 1.0)
#: strikes kept in `SimBoomController.strikes`
STRIKES_KEPT = 100
#: how far ahead of the wall clock `fault = "future"` stamps its frames
FUTURE_S = 3600.0
#: the modes of `[boom_sim] fault`, "none" (a healthy controller) first
FAULTS: tuple[str, ...] = typing.get_args(BoomSimConfig.model_fields["fault"].annotation)


def simulated_bus(interface: str, channel: str) -> bool:
    """Whether a bus can only be simulated: python-can's virtual interface or a Linux
    vcan device (the only buses the simulated controller may join)."""
    return interface == "virtual" or (interface == "socketcan" and channel.startswith("vcan"))


def true_boom_pose(config: Config) -> np.ndarray:
    """The simulated boom's true world -> boom base pose: `[boom_sim] boom_transform`, else
    the service's (a perfectly calibrated boom), else the world frame itself."""
    pose = config.boom_sim.boom_transform or config.can.boom_transform
    return np.eye(4) if pose is None else np.asarray(pose, dtype=float)


class SimBoomController:
    """Mock hardware: the hydraulic boom controller's side of the link."""

    def __init__(
        self,
        config: Config,
        on_strike: Callable[[np.ndarray], None],
        *,
        bus_factory: Callable[[], can.BusABC] | None = None,
        tool_calibration: bool = False,
    ) -> None:
        self._can = config.can
        self._sim = config.boom_sim
        self._on_strike = on_strike
        self._own_bus = bus_factory is None
        if not simulated_bus(self._can.interface, self._can.channel):
            raise ConfigError(
                f"config key boom_sim.enabled: a simulated boom controller on "
                f"{self._can.interface} {self._can.channel!r} would speak for the boom on "
                f"a real bus: set [boom_sim] enabled = false (a virtual or vcan bus only)")
        self._check_fault(self._sim.fault)
        self._turned: str | None = None
        virtual = {"preserve_timestamps": True} if self._can.interface == "virtual" else {}
        self._bus_factory = bus_factory or (
            lambda: can.Bus(interface=self._can.interface, channel=self._can.channel,
                            bitrate=self._can.bitrate, **virtual)
        )
        self._own_id = frame_id(BOOM, self._can.controller_address)
        self._status_id = frame_id(STATUS, self._can.source_address)
        self._target_id = frame_id(TARGET, self._can.source_address)
        self._period_s = cycle_time_s(BOOM)
        self._world_to_boom = true_boom_pose(config)
        self._boom_to_world = np.linalg.inv(self._world_to_boom)
        self._tool_id = frame_id(TOOL, self._can.controller_address) if tool_calibration else None
        self._tool = ToolSample(0, PARKED_TIP_M)
        self._tool_counter = 0
        self._rng = np.random.default_rng(config.sim.seed)
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None

        self._state = BoomState.PARKED
        self._in_view = False
        self._accepted_plan_id = 0
        self._accepted_index: int | None = None
        self._counter = 0
        self._started_s = time.monotonic()
        self._last_payload: bytes | None = None
        self._edge: EdgeStatus | None = None
        self._edge_rx_s = -np.inf
        self._checks = {STATUS: AliveCounterCheck(), TARGET: AliveCounterCheck()}
        self._pages: dict[tuple[int, int], dict[str, float]] = {}
        self._pages_plan_id = 0
        self._move: tuple[np.ndarray, float, float] | None = None  # world point, striking, done
        self._striker: threading.Thread | None = None

        self.rejects = dict.fromkeys(REJECT_REASONS, 0)
        self.plans_accepted = 0
        #: the latest strikes' world points, oldest first (bounded: `edge run` on the
        #: simulated station may run for days)
        self.strikes: collections.deque[np.ndarray] = collections.deque(maxlen=STRIKES_KEPT)

    def start(self) -> None:
        self._started_s = time.monotonic()
        self._bus = self._bus_factory()
        self._thread = threading.Thread(target=self._loop, name="boom-sim", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._striker is not None:
            self._striker.join(timeout=2.0)
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def status(self) -> BoomStatus:
        with self._lock:
            return BoomStatus(self._state, self._in_view, self._accepted_plan_id,
                              self._accepted_index)

    # --- loop ---------------------------------------------------------------------------

    def _loop(self) -> None:
        start = time.monotonic()
        tick = 0
        while not self._stopping.is_set():
            deadline = start + tick * self._period_s
            while (remaining := deadline - time.monotonic()) > 0 and not self._stopping.is_set():
                try:
                    msg = self._bus.recv(timeout=remaining) if self._bus else None
                except can.CanError as exc:
                    log.warning("sim boom controller: receive failed: %s", exc)
                    self._stopping.wait(remaining)
                    continue
                if msg is not None:
                    self._guarded(self.handle_frame, msg)
            self._guarded(self._advance, time.monotonic())
            self._guarded(self._send_status)
            if self._tool_id is not None:
                self._guarded(self._send_tool)
            tick += 1
            behind = time.monotonic() - (start + tick * self._period_s)
            if behind > self._period_s:
                tick += int(behind // self._period_s)

    @staticmethod
    def _guarded(step: Callable[..., None], *args: object) -> None:
        """One step of the controller loop; a bug is logged, the simulated boom lives on."""
        try:
            step(*args)
        except Exception:
            log.exception("sim boom controller: step failed")

    def turn(self, fault: str) -> None:
        """Be the controller of `[boom_sim] fault = fault` from now on, whatever the config
        said (ValueError for an unknown mode, ConfigError for one this bus cannot do)."""
        if fault not in FAULTS:
            raise ValueError(f"no such fault mode {fault!r}; one of {', '.join(FAULTS)}")
        self._check_fault(fault)
        self._turned = fault

    def _check_fault(self, fault: str) -> None:
        if fault == "future" and self._own_bus and self._can.interface != "virtual":
            raise ConfigError("config key boom_sim.fault: \"future\" needs can.interface = "
                              "\"virtual\" (only it keeps the sender's timestamps)")

    def _fault(self) -> str:
        """The hostile mode in force now ("none" before fault_at_s, the last `turn`'s once
        there was one)."""
        if self._turned is not None:
            return self._turned
        if time.monotonic() - self._started_s < self._sim.fault_at_s:
            return "none"
        return self._sim.fault

    def _send_status(self) -> None:
        fault = self._fault()
        if fault == "silent":
            return
        if fault == "frozen" and self._last_payload is not None:
            payload = self._last_payload
        else:
            payload = encode_boom_status(self.status(), self._counter)
        stamp = time.time() + (FUTURE_S if fault == "future" else 0.0)
        msg = can.Message(arbitration_id=self._own_id, data=payload, is_extended_id=True,
                          timestamp=stamp)
        try:
            if self._bus is not None:
                self._bus.send(msg, timeout=self._can.send_timeout_s)
                self._counter += 2 if fault == "stepping" else 1
                self._last_payload = payload
        except can.CanError as exc:
            log.warning("sim boom controller: send failed: %s", exc)

    def touch(self, world_point_m: np.ndarray) -> ToolSample:
        """The operator touches `world_point_m` with the tool tip and records the sample."""
        point = np.asarray(world_point_m, dtype=float).reshape(3)
        tip = self._world_to_boom[:3, :3] @ point + self._world_to_boom[:3, 3]
        tip = tip + self._rng.normal(0.0, self._sim.tool_noise_m, 3)
        with self._lock:
            self._tool = ToolSample((self._tool.sample_id + 1) % 16,
                                    tuple(float(v) for v in tip))  # type: ignore[arg-type]
            return self._tool

    def _send_tool(self) -> None:
        with self._lock:
            payload = encode_boom_tool(self._tool, self._tool_counter)
        msg = can.Message(arbitration_id=self._tool_id, data=payload, is_extended_id=True)
        try:
            if self._bus is not None:
                self._bus.send(msg, timeout=self._can.send_timeout_s)
                self._tool_counter += 1
        except can.CanError as exc:
            log.warning("sim boom controller: send failed: %s", exc)

    # --- receive ------------------------------------------------------------------------

    def handle_frame(self, msg: can.Message) -> None:
        """Check and apply one frame from the edge service."""
        if msg.is_error_frame or not msg.is_extended_id:
            return
        now = time.monotonic()
        try:
            if msg.arbitration_id == self._status_id:
                counter, status = decode_status(msg.arbitration_id, bytes(msg.data))
                if self._counter_rejected(STATUS, counter):
                    return
                with self._lock:
                    self._edge = status
                    self._edge_rx_s = now
                    self._try_accept(now)
            elif msg.arbitration_id == self._target_id:
                counter, page, values = decode_target_page(msg.arbitration_id, bytes(msg.data))
                if self._counter_rejected(TARGET, counter):
                    return
                with self._lock:
                    self._store_page(page, values)
                    self._try_accept(now)
        except RejectedFrame as exc:
            with self._lock:
                self.rejects[exc.reason] += 1

    def _counter_rejected(self, name: str, counter: int) -> bool:
        with self._lock:
            reason = self._checks[name].check(counter)
            if reason is not None:
                self.rejects[reason] += 1
            return reason is not None

    def _store_page(self, page: int, values: dict[str, float]) -> None:
        plan_id = int(values["PlanId"])
        if plan_id != self._pages_plan_id:  # a newer plan replaces the old as a whole
            self._pages = {}
            self._pages_plan_id = plan_id
        self._pages[(int(values["Index"]), page)] = values

    def _complete_plan(self) -> list[dict[str, float]] | None:
        """The targets of the buffered plan (merged page values) once every page arrived."""
        header = self._pages.get((0, 0))
        if header is None:
            return None
        count = int(header["Count"])
        targets = []
        for index in range(count):
            pages = [self._pages.get((index, page)) for page in TARGET_PAGES]
            if any(values is None for values in pages):
                return None
            merged: dict[str, float] = {}
            for values in pages:
                merged.update(values or {})
            if int(merged["Count"]) != count:
                return None
            targets.append(merged)
        return targets

    def _try_accept(self, now: float) -> None:
        edge = self._edge
        if (
            self._state != BoomState.PARKED
            or self._pages_plan_id in (0, self._accepted_plan_id)
            or edge is None
            or now - self._edge_rx_s > self._can.controller_timeout_s
            or edge.state not in SEEING_STATES
            or edge.plan_id != self._pages_plan_id
        ):
            return
        targets = self._complete_plan()
        if targets is None:
            return
        self._accepted_plan_id = self._pages_plan_id
        self.plans_accepted += 1
        self._pages = {}
        if not targets:
            return
        first = targets[0]
        point = np.array([first["X"], first["Y"], first["Z"]], dtype=float)
        if int(first["TargetFrame"]) == 1:
            point = self._boom_to_world[:3, :3] @ point + self._boom_to_world[:3, 3]
        striking_at = now + self._sim.strike_delay_s - self._sim.strike_s
        self._move = (point, striking_at, now + self._sim.strike_delay_s)
        self._state = BoomState.MOVING
        self._in_view = True
        self._accepted_index = 0

    # --- motion -------------------------------------------------------------------------

    def _advance(self, now: float) -> None:
        """Move -> strike -> park. The scene's reaction (`on_strike`) runs in a worker so
        BOOM_STATUS keeps its 10 Hz meanwhile; the boom parks only once it returned, so
        no frame set taken after the park shows the rock unbroken."""
        with self._lock:
            if self._move is None:
                return
            point, striking_at, done_at = self._move
            if now < striking_at:
                return
            self._state = BoomState.STRIKING
            if now < done_at:
                return
            if self._striker is None:
                self._striker = threading.Thread(target=self._strike, args=(point.copy(),),
                                                 name="boom-sim-strike", daemon=True)
                self._striker.start()
                return
            if self._striker.is_alive():
                return
            self._striker = None
            self.strikes.append(point)
            self._move = None
            self._state = BoomState.PARKED
            self._in_view = False
            self._accepted_index = None

    def _strike(self, point_m: np.ndarray) -> None:
        try:
            self._on_strike(point_m)
        except Exception:  # a failing scene must not stop the simulated controller
            log.exception("sim boom controller: on_strike failed")
