"""A hung perception stage: the supervisor notices it, the state goes FAULT and the
systemd watchdog pings stop (a real unix datagram socket stands in for systemd)."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

from service_support import PATIENT_S, counter, running, service_config, wait_for

from edge.model import ServiceState


class FakeSystemd:
    """Receives notify datagrams on a real socket and keeps them with arrival times."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._done.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, line: str) -> list[float]:
        return [t for t, text in list(self.messages) if line in text.splitlines()]

    def close(self) -> None:
        self._done.set()
        self._thread.join(1.0)
        self.sock.close()


class HangingSegmenter:
    """Wraps the real segmenter; blocks inside segment() until released (a stuck stage)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.entered = threading.Event()
        self.release = threading.Event()

    def segment(self, cloud):
        self.entered.set()
        self.release.wait()
        return self.inner.segment(cloud)


class FailingSegmenter:
    def segment(self, cloud):
        raise ValueError("degenerate cloud")


def test_hung_perception_stops_watchdog_pings_until_it_moves_again(tmp_path: Path) -> None:
    systemd = FakeSystemd(tmp_path / "notify.sock")
    environ = {"NOTIFY_SOCKET": systemd.path, "WATCHDOG_USEC": "1000000"}
    config = service_config(tmp_path, "[health]\nstage_hang_s = 2.0\n")
    hanging = None
    try:
        with running(config, environ) as (app, bus):
            wait_for(lambda: systemd.times("READY=1"), 10.0, "READY=1")
            wait_for(lambda: len(systemd.times("WATCHDOG=1")) >= 2, 5.0, "watchdog pings")
            # A cold numba cache can keep the first frames (the simulator's compiled
            # loops) longer than this test's 2 s hang limit: that FAULT must be over
            # before the one this test makes, or it would be taken for it.
            wait_for(lambda: bus.last_state() == ServiceState.OK, 10.0, "OK before the hang")
            hanging = HangingSegmenter(app.worker.segmenter)
            app.worker.segmenter = hanging
            assert hanging.entered.wait(10.0)
            entered_s = time.monotonic()
            wait_for(lambda: bus.last_state() == ServiceState.FAULT, 6.0, "FAULT on the bus")
            fault_s = time.monotonic()
            time.sleep(2.0)
            pings_while_hung = [t for t in systemd.times("WATCHDOG=1") if t > fault_s]
            statuses = [text for _, text in systemd.messages
                        if "stage hung: perception" in text]
            hanging.release.set()
            wait_for(lambda: bus.last_state() == ServiceState.OK, 10.0, "OK after the hang")
            resumed_s = time.monotonic()
            wait_for(lambda: any(t > resumed_s for t in systemd.times("WATCHDOG=1")), 3.0,
                     "pings to resume")
            stalls = counter(app, "rockbreaker_stage_stalls_total",
                             stage="perception")
            # a stage that fails (instead of hanging) costs frame sets, not the loop
            app.worker.segmenter = FailingSegmenter()
            wait_for(lambda: counter(app, "rockbreaker_perception_errors_total") >= 3, 10.0,
                     "perception errors counted")
            failing_s = time.monotonic()
            time.sleep(1.2)
            pings_while_failing = [t for t in systemd.times("WATCHDOG=1") if t > failing_s]
            state_while_failing = bus.last_state()
    finally:
        if hanging is not None:
            hanging.release.set()
        systemd.close()
    assert pings_while_hung == []
    assert fault_s - entered_s >= 1.5  # noticed by the hang limit, not by anything else
    assert statuses
    assert stalls == 1
    assert systemd.times("STOPPING=1")
    assert pings_while_failing
    assert state_while_failing == ServiceState.OK


ABSENT_FOR_S = 6.0


def test_a_boot_without_cameras_is_ready_says_fault_in_every_status_and_recovers(
        tmp_path: Path) -> None:
    systemd = FakeSystemd(tmp_path / "notify.sock")
    environ = {"NOTIFY_SOCKET": systemd.path, "WATCHDOG_USEC": "1000000"}
    unplugged = "".join(f"""
[[sensors.{name}.faults]]
kind = "disconnect"
at_s = 0.0
for_s = {ABSENT_FOR_S}
""" for name in ("left", "right"))
    config = service_config(tmp_path, unplugged)
    try:
        with running(config, environ) as (app, bus):
            wait_for(lambda: systemd.times("READY=1"), PATIENT_S, "READY=1 without cameras")
            ready_s = systemd.times("READY=1")[0]
            ready_text = next(text for _, text in systemd.messages if "READY=1" in text)
            wait_for(lambda: len([t for t in systemd.times("WATCHDOG=1") if t > ready_s]) >= 2,
                     5.0, "watchdog pings while FAULT")
            wait_for(lambda: bus.last_state() == ServiceState.OK, PATIENT_S,
                     "OK once the cameras come")
            wait_for(lambda: app.link.stats()["targets_sent"] > 0, PATIENT_S, "targets after it")
            # the scripted absence, on the sensors' fault clock: `running` returns only
            # after the first frame set, which comes once the cameras are back (BOOT then,
            # until that set, is not the absence's)
            back_s = app.context.start_monotonic_s + ABSENT_FOR_S
            absent = [event for event in bus.snapshot() if ready_s < event.t_s < back_s]
    finally:
        systemd.close()
    assert ready_text.startswith("READY=1\nSTATUS=FAULT: no sensor delivers frames: ")
    assert "left absent" in ready_text and "right absent" in ready_text
    statuses = [event for event in absent if event.name == "EDGE_STATUS"]
    assert statuses
    assert {ServiceState(e.signals["State"]) for e in statuses} == {ServiceState.FAULT}
    assert not [event for event in absent if event.name == "EDGE_TARGET"]
    assert len(systemd.times("READY=1")) == 1
