"""Acquisition building blocks: the bounded latest-frame queue and the reconnect backoff,
and one acquisition thread on a simulated sensor that is unplugged and replugged."""

from __future__ import annotations

import ctypes
import math
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from drivers.base import FrameTimeout, Sensor
from drivers.context import SensorContext
from edge.config import Config, load_config
from edge.metrics import Metrics
from edge.model import Frame, ServiceState
from edge.poses import sensor_transforms
from edge.service.acquisition import Acquisition, LatestFrames, backoff_s
from edge.service.app import SensorHealth
from edge.service.heartbeat import Heartbeats
from edge.service.notify import Notifier
from edge.service.supervisor import Facts, Supervisor

#: generous: the suite must pass on a loaded 2-core machine (waits end early)
PATIENT_S = 60.0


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
    # the simulated world in this process: the unplug is the sensor's fault, not the
    # station's, and what is pinned is the acquisition thread's handling of it
    site.write_text("""
[sim]
process = false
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
        context.close()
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


# --- frames that must not be used, steps that fail, threads that die -------------------

def _image(height: int, width: int, range_m: float = 3.0) -> np.ndarray:
    """A range image of a flat wall `range_m` ahead (sensor frame)."""
    v, u = np.mgrid[0:height, 0:width]
    xyz = np.stack([(u - width / 2) / width, (v - height / 2) / height,
                    np.ones((height, width))], axis=-1) * range_m
    return xyz.astype(np.float32)


def _tof(seq: int, height: int = 48, width: int = 64, *, timestamp_s: float | None = None,
         confidence_shape: tuple[int, int] | None = None) -> Frame:
    return Frame(sensor="left", serial="S", seq=seq,
                 timestamp_s=time.monotonic() if timestamp_s is None else timestamp_s,
                 xyz_m=_image(height, width),
                 confidence=np.full(confidence_shape or (height, width), 5000, np.uint16))


class ScriptedSensor(Sensor):
    """Delivers what `script` makes, one per read (a callable of the read count), and
    times out once it returns None; counts its opens."""

    def __init__(self, script: Callable[[int], Frame | None]) -> None:
        super().__init__("left")
        self._script = script
        self.reads = 0
        self.opens = 0
        self.exhausted = threading.Event()

    @classmethod
    def from_config(cls, name, config, context):
        raise NotImplementedError

    def open(self) -> None:
        self.opens += 1

    def read(self, timeout_s: float) -> Frame:
        time.sleep(0.002)
        frame = self._script(self.reads)
        self.reads += 1
        if frame is None:
            self.exhausted.set()
            time.sleep(0.01)
            raise FrameTimeout("script done")
        return frame

    def close(self) -> None:
        pass


class Run:
    """One acquisition thread on a sensor, its frames kept as they are queued."""

    def __init__(self, sensor: Sensor, *, site: str = "", hang_s: float = 30.0,
                 on_frame: Callable[[Frame], None] | None = None,
                 after_queued: Callable[[Frame], None] | None = None) -> None:
        self.config = _config(site)
        self.metrics = Metrics(["left"])
        self.heartbeats = Heartbeats(hang_s)
        self.queued: list[Frame] = []
        self.frames = LatestFrames(["left"], 100, lambda name: None)
        self.stop = threading.Event()
        self.thread = Acquisition(sensor, self.config, self.frames, self.metrics,
                                  self.heartbeats, self.stop, on_frame or (lambda frame: None),
                                  opened=True, after_queued=after_queued)

    def __enter__(self) -> Run:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(PATIENT_S)

    def delivered(self) -> list[Frame]:
        self.queued += self.frames.take_all(0.0)
        return self.queued

    def dropped(self, reason: str) -> float:
        return self.metrics.registry.get_sample_value(
            "rockbreaker_frames_dropped_total", {"sensor": "left", "reason": reason})


def _config(site: str) -> Config:
    if not site:
        return load_config()
    path = Path(tempfile.mkdtemp()) / "site.toml"
    path.write_text(site)
    return load_config(path)


def _until(predicate: Callable[[], bool], what: str) -> None:
    deadline_s = time.monotonic() + PATIENT_S
    while not predicate():
        assert time.monotonic() < deadline_s, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_a_new_resolution_is_taken_and_the_dust_history_starts_over() -> None:
    """A replayed frame of another resolution raised in dust scoring outside any handler
    and ended the thread for good."""
    config = load_config()
    metrics = Metrics(["left"])
    health = SensorHealth("left", config, sensor_transforms(config)["left"], metrics)
    shapes = [(48, 64)] * 3 + [(24, 32)] * 3
    sensor = ScriptedSensor(lambda n: _tof(n, *shapes[n]) if n < len(shapes) else None)
    with Run(sensor, on_frame=health.on_frame, after_queued=health.score_dust) as run:
        assert sensor.exhausted.wait(PATIENT_S)
        assert [frame.xyz_m.shape[:2] for frame in run.delivered()] == shapes
        assert run.thread.is_alive()
    assert run.dropped("malformed") == 0
    assert health.dust.index is not None and math.isfinite(health.dust.index)


def test_a_confidence_image_of_another_shape_is_refused_as_malformed() -> None:
    script = [_tof(0), _tof(1, confidence_shape=(24, 32)), _tof(2)]
    sensor = ScriptedSensor(lambda n: script[n] if n < len(script) else None)
    with Run(sensor) as run:
        assert sensor.exhausted.wait(PATIENT_S)
        assert [frame.seq for frame in run.delivered()] == [0, 2]
    assert run.dropped("malformed") == 1


def test_a_frozen_camera_repeating_one_frame_is_refused_and_reopened() -> None:
    frozen = _tof(7)
    sensor = ScriptedSensor(lambda n: frozen)
    with Run(sensor, site="[service]\nstall_reconnect_s = 0.3\n") as run:
        _until(lambda: sensor.opens >= 1, "the frozen camera reopened")
        assert [frame.seq for frame in run.delivered()] == [7]  # the first time only
        assert run.dropped("repeated") >= 10
        assert run.thread.is_alive()


def test_frames_stamped_in_the_future_are_refused() -> None:
    script = [_tof(0), _tof(1, timestamp_s=time.monotonic() + 3600.0), _tof(2)]
    sensor = ScriptedSensor(lambda n: script[n] if n < len(script) else None)
    with Run(sensor) as run:
        assert sensor.exhausted.wait(PATIENT_S)
        assert [frame.seq for frame in run.delivered()] == [0, 2]
    assert run.dropped("future") == 1


def test_a_failing_per_frame_step_costs_that_frame_or_score_not_the_thread(caplog) -> None:
    def liveness(frame: Frame) -> None:
        if frame.seq == 1:
            raise ValueError("bookkeeping bug")

    def dust(frame: Frame) -> None:
        raise IndexError("scoring bug")

    sensor = ScriptedSensor(lambda n: _tof(n) if n < 5 else None)
    with Run(sensor, on_frame=liveness, after_queued=dust) as run:
        assert sensor.exhausted.wait(PATIENT_S)
        assert [frame.seq for frame in run.delivered()] == [0, 2, 3, 4]
        assert run.thread.is_alive()
    assert run.dropped("malformed") == 1
    assert sum("dust of frame" in record.getMessage() for record in caplog.records) == 1


def _kill(thread: threading.Thread) -> None:
    """End a thread as an unforeseen exception would."""
    assert ctypes.pythonapi.PyThreadState_SetAsyncExc(
        ctypes.c_ulong(thread.ident), ctypes.py_object(SystemExit)) == 1


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_thread_goes_silent_and_its_successor_reopens_the_sensor() -> None:
    sensor = ScriptedSensor(lambda n: _tof(n))
    with Run(sensor, hang_s=0.5) as run:
        _until(lambda: len(run.delivered()) >= 3, "frames")
        _kill(run.thread)
        run.thread.join(PATIENT_S)
        assert not run.thread.is_alive()
        assert run.thread.stage in run.heartbeats.stages  # not away: silent
        _until(lambda: run.heartbeats.hung(time.monotonic()), "the silent stage hung")
        successor = run.thread.successor()
        successor.start()
        try:
            _until(lambda: run.metrics.reconnects.labels("left")._value.get() == 1,
                   "the reopened sensor delivering")
            assert sensor.opens == 1  # the successor opened it (the first was given open)
            assert not run.heartbeats.hung(time.monotonic() + 0.1)
        finally:
            run.stop.set()
            successor.join(PATIENT_S)


class HangingSensor(ScriptedSensor):
    """A driver whose read() never returns (released at the end of the test)."""

    def __init__(self) -> None:
        super().__init__(lambda n: None)
        self.release = threading.Event()
        self.entered = threading.Event()

    def read(self, timeout_s: float) -> Frame:
        self.entered.set()
        self.release.wait()
        raise FrameTimeout("released")


def test_a_read_that_never_returns_is_a_hung_stage_the_supervisor_faults_on() -> None:
    sensor = HangingSensor()
    run = Run(sensor, hang_s=0.5)
    published: list[ServiceState] = []
    supervisor = Supervisor(interval_s=0.1, heartbeats=run.heartbeats, metrics=run.metrics,
                            notifier=Notifier({}),
                            sample=lambda: Facts({"left": True}, {}),
                            publish=lambda state, facts: published.append(state))
    with run:
        try:
            assert sensor.entered.wait(PATIENT_S)
            time.sleep(0.6)
            assert supervisor.step(time.monotonic()) == ServiceState.FAULT
            assert supervisor.reason == "stage hung: acquire:left"
            assert run.metrics.registry.get_sample_value(
                "rockbreaker_stage_stalls_total", {"stage": "acquire:left"}) == 1
        finally:
            sensor.release.set()
