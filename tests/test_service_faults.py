"""The whole service in-process with simulated sensors, the virtual bus and the simulated
boom controller, scripted with the fault schema; the bus is observed on a second handle."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import cantools

from edge.boomlink import dbc_path
from edge.cli import main
from edge.config import Config, load_config
from edge.model import ServiceState
from edge.service.app import App

SEEING = {ServiceState.OK, ServiceState.DEGRADED}


@dataclass(frozen=True)
class BusEvent:
    t_s: float
    name: str
    signals: dict


class BusObserver:
    """Decodes EDGE_STATUS and EDGE_TARGET with cantools from the link's own DBC."""

    def __init__(self, channel: str) -> None:
        self.db = cantools.database.load_file(str(dbc_path()))
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.events: list[BusEvent] = []
        self.transitions: list[str] = []
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._done.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            try:
                message = self.db.get_message_by_frame_id(msg.arbitration_id)
            except KeyError:
                continue
            if message.name == "BOOM_STATUS":
                continue
            signals = message.decode(msg.data, decode_choices=False)
            with self._lock:
                self.events.append(BusEvent(time.monotonic(), message.name, signals))

    def close(self) -> None:
        self._done.set()
        self._thread.join(2.0)
        self.bus.shutdown()

    def snapshot(self) -> list[BusEvent]:
        with self._lock:
            return list(self.events)

    def states(self) -> list[ServiceState]:
        """The EDGE_STATUS states in order, consecutive repeats collapsed."""
        out: list[ServiceState] = []
        for event in self.snapshot():
            if event.name == "EDGE_STATUS":
                state = ServiceState(event.signals["State"])
                if not out or out[-1] != state:
                    out.append(state)
        return out

    def last_state(self) -> ServiceState | None:
        states = self.states()
        return states[-1] if states else None

    def targets_by_state(self) -> dict[ServiceState, int]:
        """EDGE_TARGET frames counted under the state of the EDGE_STATUS before them."""
        counts: dict[ServiceState, int] = {}
        state = None
        for event in self.snapshot():
            if event.name == "EDGE_STATUS":
                state = ServiceState(event.signals["State"])
            elif event.name == "EDGE_TARGET" and state is not None:
                counts[state] = counts.get(state, 0) + 1
        return counts

    def targets_after(self, state: ServiceState) -> int:
        """EDGE_TARGET frames sent after the first EDGE_STATUS in `state`."""
        seen = False
        count = 0
        for event in self.snapshot():
            if event.name == "EDGE_STATUS" and event.signals["State"] == state:
                seen = True
            elif event.name == "EDGE_TARGET" and seen:
                count += 1
        return count


def service_config(tmp_path: Path, extra: str = "", rate_hz: float = 10.0) -> Config:
    """The default config with test-friendly overrides and a bus channel of its own."""
    path = tmp_path / "site.toml"
    path.write_text(f"""
[sensors.left]
rate_hz = {rate_hz}
[sensors.right]
rate_hz = {rate_hz}
[can]
channel = "svc-{uuid.uuid4().hex[:12]}"
[metrics]
port = 0
[ui]
port = 0
[blackbox]
directory = "{tmp_path / 'blackbox'}"
{extra}
""")
    return load_config(path)


class _Transitions(logging.Handler):
    """The supervisor's "state A -> B (reason)" lines, for assertion messages."""

    def __init__(self, into: list[str]) -> None:
        super().__init__(logging.INFO)
        self.into = into

    def emit(self, record: logging.LogRecord) -> None:
        self.into.append(record.getMessage())


@contextlib.contextmanager
def running(config: Config, environ: dict[str, str] | None = None
            ) -> Iterator[tuple[App, BusObserver]]:
    observer = BusObserver(config.can.channel)
    handler = _Transitions(observer.transitions)
    supervisor_log = logging.getLogger("edge.service.supervisor")
    supervisor_log.addHandler(handler)
    level = supervisor_log.level
    supervisor_log.setLevel(logging.INFO)
    app = App(config, environ=environ or {})
    try:
        app.start()
        yield app, observer
    finally:
        app.stop()
        time.sleep(0.1)
        observer.close()
        supervisor_log.removeHandler(handler)
        supervisor_log.setLevel(level)


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def counter(app: App, name: str, **labels: str) -> float:
    value = app.metrics.registry.get_sample_value(name, labels)
    return 0.0 if value is None else value


def test_unplug_and_replug_degrades_keeps_planning_and_recovers(tmp_path: Path) -> None:
    config = service_config(tmp_path, """
[[sensors.right.faults]]
kind = "disconnect"
at_s = 4.0
for_s = 6.0
""")
    with running(config) as (app, bus):
        wait_for(lambda: counter(app, "rockbreaker_sensor_reconnects_total", sensor="right") == 1
                 and bus.last_state() == ServiceState.OK, 25.0, "reconnect and OK again")
        plans_when_back = app.last_plan
    states = bus.states()
    assert states[:2] == [ServiceState.BOOT, ServiceState.OK], bus.transitions
    degraded = states.index(ServiceState.DEGRADED)
    assert ServiceState.OK in states[degraded:]
    assert states[-1] == ServiceState.STOPPING
    assert counter(app, "rockbreaker_sensor_reconnects_total", sensor="left") == 0
    assert 2.0 < counter(app, "rockbreaker_sensor_frame_rate_hertz", sensor="left") < 15.0
    # frame sets of the left sensor alone went through perception while right was out
    assert plans_when_back is not None
    assert app.metrics.registry.get_sample_value("rockbreaker_frame_sets_processed_total") > 3
    assert bus.targets_by_state().get(ServiceState.DEGRADED, 0) > 0


def test_both_sensors_lost_is_fault_with_no_targets(tmp_path: Path) -> None:
    config = service_config(tmp_path, """
[[sensors.left.faults]]
kind = "disconnect"
at_s = 3.0
for_s = 4.0
[[sensors.right.faults]]
kind = "disconnect"
at_s = 3.0
for_s = 4.0
""")
    with running(config) as (app, bus):
        wait_for(lambda: ServiceState.FAULT in bus.states(), 15.0, "FAULT")
        fault_targets = bus.targets_by_state().get(ServiceState.FAULT, 0)
        wait_for(lambda: bus.last_state() in SEEING, 20.0, "recovery after both replugged")
    assert fault_targets == 0
    assert bus.targets_by_state().get(ServiceState.FAULT, 0) == 0
    for sensor in ("left", "right"):
        assert counter(app, "rockbreaker_sensor_reconnects_total", sensor=sensor) == 1
    # the black box wrote the seconds before the FAULT, and edge detect reads them
    assert counter(app, "rockbreaker_blackbox_snapshots_total", reason="fault") >= 1
    snapshot = sorted((tmp_path / "blackbox").glob("*_fault"))[-1]
    assert main(["detect", str(snapshot), "--out", str(tmp_path / "detected")]) == 0
    assert list((tmp_path / "detected").glob("*.json"))


def test_dust_ramp_goes_blind_without_targets_and_recovers_through_degraded(
        tmp_path: Path) -> None:
    ramp = ""
    # sim dust 0.25 scores ~0.35 (DEGRADED band), 0.5 ~0.9 and 0.8 ~1.0 (BLIND)
    steps = ((3.0, 1.5, 0.25), (4.5, 1.0, 0.5), (5.5, 3.0, 0.8), (8.5, 1.0, 0.5),
             (9.5, 2.0, 0.25))
    for sensor in ("left", "right"):
        for at_s, for_s, level in steps:
            ramp += f"""
[[sensors.{sensor}.faults]]
kind = "dust"
at_s = {at_s}
for_s = {for_s}
level = {level}
"""
    config = service_config(tmp_path, ramp)
    with running(config) as (app, bus):
        wait_for(lambda: ServiceState.BLIND in bus.states(), 15.0, "BLIND")
        wait_for(lambda: bus.last_state() == ServiceState.OK
                 and ServiceState.BLIND in bus.states(), 20.0, "OK again after the dust")
    states = bus.states()
    blind = states.index(ServiceState.BLIND)
    # up through DEGRADED into BLIND, and down again through DEGRADED to OK
    assert states[:blind + 1] == [ServiceState.BOOT, ServiceState.OK, ServiceState.DEGRADED,
                                  ServiceState.BLIND], bus.transitions
    assert states[blind + 1:] == [ServiceState.DEGRADED, ServiceState.OK,
                                  ServiceState.STOPPING], bus.transitions
    assert bus.targets_by_state().get(ServiceState.BLIND, 0) == 0
    assert app.metrics.registry.get_sample_value("rockbreaker_dust_index",
                                                 {"sensor": "left"}) < 0.25


def test_dropped_and_stalled_frames_are_counted_by_reason(tmp_path: Path) -> None:
    config = service_config(tmp_path, """
[[sensors.left.faults]]
kind = "drop"
at_s = 2.0
for_s = 3.0
level = 0.5
[[sensors.right.faults]]
kind = "stall"
at_s = 2.0
for_s = 4.0
""")
    with running(config) as (app, bus):
        # a stall longer than service.stall_reconnect_s (3 s) gets the sensor reopened
        wait_for(lambda: counter(app, "rockbreaker_sensor_reconnects_total", sensor="right")
                 == 1, 15.0, "the stalled sensor to deliver again")
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="right",
                   reason="timeout") >= 3
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="left",
                   reason="sequence_gap") >= 3
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="left",
                   reason="sync_miss") >= 1
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="left",
                   reason="timeout") == 0
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="right",
                   reason="sequence_gap") == 0
    assert counter(app, "rockbreaker_sensor_reconnects_total", sensor="left") == 0
    assert ServiceState.DEGRADED in bus.states()


def test_frame_sets_all_past_the_deadline_are_still_processed_and_counted_late(
        tmp_path: Path) -> None:
    # every frame set is older than 1 ms when segmentation starts (fusing it alone takes
    # longer), as on a starved CPU: the service must go on planning, not drop them all
    config = service_config(tmp_path, "[service]\ndeadline_s = 0.001\n")
    with running(config) as (app, bus):
        wait_for(lambda: counter(app, "rockbreaker_frame_sets_processed_total") >= 10, 20.0,
                 "frame sets processed")
        wait_for(lambda: bus.last_state() == ServiceState.OK, 10.0, "OK")
        processed = counter(app, "rockbreaker_frame_sets_processed_total")
        late = counter(app, "rockbreaker_frame_sets_late_total")
    assert app.first_set_done.is_set()
    assert late >= processed  # counted while processing: the later ones while we read
