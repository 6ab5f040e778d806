"""Acquisition building blocks: the bounded latest-frame queue and the reconnect backoff,
and one acquisition thread on a simulated sensor that is unplugged and replugged."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from unittest import mock

from drivers.base import Sensor
from drivers.context import SensorContext
from edge.config import load_config
from edge.metrics import Metrics
from edge.model import Frame
from edge.service.acquisition import Acquisition, LatestFrames, backoff_s
from edge.service.heartbeat import Heartbeats


def _frame(sensor: str, seq: int, t: float) -> Frame:
    return Frame(sensor=sensor, serial="S", seq=seq, timestamp_s=t, xyz_m=None)


def test_full_queue_drops_the_oldest_frame_and_reports_the_overflow() -> None:
    overflows: list[str] = []
    frames = LatestFrames(["left", "right"], 2, overflows.append)
    for seq in range(3):
        frames.put(_frame("left", seq, 10.0 + seq))
    frames.put(_frame("right", 0, 10.5))
    taken = frames.take_all(0.0)
    assert overflows == ["left"]
    assert [(f.sensor, f.seq) for f in taken] == [("right", 0), ("left", 1), ("left", 2)]
    assert frames.take_all(0.0) == []


def test_take_all_waits_for_a_frame_from_another_thread() -> None:
    frames = LatestFrames(["left"], 1, lambda sensor: None)
    threading.Timer(0.05, frames.put, args=(_frame("left", 7, 1.0),)).start()
    assert [f.seq for f in frames.take_all(5.0)] == [7]


def test_backoff_doubles_from_the_minimum_and_is_capped() -> None:
    assert [backoff_s(n, 0.2, 5.0) for n in range(7)] == [0.2, 0.4, 0.8, 1.6, 3.2, 5.0, 5.0]
    assert backoff_s(10_000, 0.2, 5.0) == 5.0


def test_unplugged_sim_sensor_is_reopened_and_counted_once(tmp_path: Path) -> None:
    site = tmp_path / "site.toml"
    site.write_text("""
[sensors.left]
rate_hz = 10.0
[[sensors.left.faults]]
kind = "disconnect"
at_s = 3.0
for_s = 1.0
[service]
reconnect_min_s = 0.1
reconnect_max_s = 0.4
""")
    config = load_config(site)
    from drivers import create_sensor

    context = SensorContext()
    sensor = create_sensor("left", config, context)
    sensor.open()
    sensor.read(30.0)  # the first read starts the fault clock
    metrics = Metrics(["left"])
    frames = LatestFrames(["left"], 2, lambda name: metrics.drop(name, "queue_overflow"))
    stop = threading.Event()
    delivered: list[int] = []
    thread = Acquisition(sensor, config, frames, metrics, Heartbeats(5.0), stop,
                         lambda frame: delivered.append(frame.seq), opened=True)
    thread.start()
    try:
        deadline = time.monotonic() + 15.0
        while metrics.reconnects.labels("left")._value.get() < 1:
            assert time.monotonic() < deadline, "no reconnect"
            time.sleep(0.05)
        count_after = len(delivered)
        time.sleep(0.5)
    finally:
        stop.set()
        thread.join(5.0)
        context.close()  # the simulated station's child processes
    assert not thread.is_alive()
    assert metrics.reconnects.labels("left")._value.get() == 1
    assert len(delivered) > count_after  # frames flow again after the replug
    assert delivered == sorted(delivered)
    # the driver's own count of the unplug reaches the metrics (handed in from this thread)
    assert metrics.registry.get_sample_value("rockbreaker_sensor_device_losses_total",
                                             {"sensor": "left"}) == 1


class BrokenStatsSensor(Sensor):
    """Delivers frames, but its stats() fails: a driver bug that must cost only the stats."""

    def __init__(self) -> None:
        super().__init__("left")
        self.seq = 0

    @classmethod
    def from_config(cls, name, config, context):
        raise NotImplementedError

    def open(self) -> None:
        pass

    def read(self, timeout_s: float) -> Frame:
        time.sleep(0.01)
        self.seq += 1
        return _frame("left", self.seq, time.monotonic())

    def close(self) -> None:
        pass

    def stats(self) -> dict:
        raise RuntimeError("counter node unreadable")


def test_failing_driver_stats_are_logged_once_and_acquisition_goes_on(caplog) -> None:
    metrics = Metrics(["left"])
    frames = LatestFrames(["left"], 2, lambda name: None)
    stop = threading.Event()
    delivered: list[int] = []
    thread = Acquisition(BrokenStatsSensor(), load_config(), frames, metrics, Heartbeats(5.0),
                         stop, lambda frame: delivered.append(frame.seq), opened=True)
    with mock.patch("edge.service.acquisition.STATS_INTERVAL_S", 0.0):
        thread.start()
        deadline = time.monotonic() + 10.0
        while len(delivered) < 20:
            assert time.monotonic() < deadline, "acquisition stopped"
            time.sleep(0.01)
        stop.set()
        thread.join(5.0)
    warnings = [r.getMessage() for r in caplog.records if "driver stats" in r.getMessage()]
    assert warnings == ["left: driver stats unavailable: counter node unreadable"]
    assert math.isnan(metrics.registry.get_sample_value("rockbreaker_sensor_device_frame_id",
                                                        {"sensor": "left"}))
