"""SimSensor: the Sensor contract, pacing and every scripted fault kind."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers import create_sensor
from drivers.base import FrameTimeout, SensorDisconnected
from drivers.context import SensorContext
from drivers.sim import Optics, SimSensor, SimWorld
from drivers.sim.shared import shared_world
from drivers.sim_config import FaultConfig
from edge.config import ConfigError, load_config
from edge.geometry import look_at_transform

SMALL = Optics(width=80, height=60)


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld(load_config(), seed=21, optics=SMALL)


def _sensor(world, *faults, rate_hz=500.0, started_s_ago=0.0) -> SimSensor:
    pose = look_at_transform(np.array([-1.2, -0.4, 3.0]), np.zeros(3))
    return SimSensor("left", world, pose, serial="SIM-LEFT", rate_hz=rate_hz,
                     faults=[FaultConfig(**fault) for fault in faults],
                     start_monotonic_s=time.monotonic() - started_s_ago)


def test_from_config_builds_both_default_sensors_on_one_world():
    config = load_config()
    with SensorContext() as context:  # closed: its station's children end
        left = create_sensor("left", config, context)
        right = create_sensor("right", config, context)
        assert isinstance(left, SimSensor)
        assert left.world is right.world is shared_world(config, context)
        assert (left.serial, right.serial) == ("SIM-LEFT", "SIM-RIGHT")
        np.testing.assert_allclose(left.sensor_to_world[:3, 3],
                                   config.sensors["left"].position_m)


def test_frames_come_in_sequence_with_monotonic_timestamps(world):
    sensor = _sensor(world)
    with sensor:
        frames = [sensor.read(1.0) for _ in range(5)]
    assert [frame.seq for frame in frames] == [0, 1, 2, 3, 4]
    stamps = [frame.timestamp_s for frame in frames]
    assert stamps == sorted(stamps) and stamps[-1] <= time.monotonic()
    assert frames[0].xyz_m.shape == (60, 80, 3) and frames[0].sensor == "left"
    assert sensor.stats()["frames"] == 5


def test_read_paces_to_the_configured_rate(world):
    sensor = _sensor(world, rate_hz=40.0)
    opened = time.monotonic()
    with sensor:
        frames = [sensor.read(1.0) for _ in range(4)]
    # frame k is never taken before k periods after open
    for k, frame in enumerate(frames):
        assert frame.timestamp_s >= opened + k / 40.0


def test_read_before_open_raises_disconnected(world):
    with pytest.raises(SensorDisconnected):
        _sensor(world).read(0.1)


def test_disconnect_fails_open_and_read_until_it_ends_then_reopens(world):
    sensor = _sensor(world, {"kind": "disconnect", "at_s": 0.0, "for_s": 0.3})
    with pytest.raises(SensorDisconnected, match="left"):
        sensor.open()
    time.sleep(0.35)
    sensor.open()
    assert sensor.read(1.0).seq == 0


def test_disconnect_during_streaming_closes_the_device(world):
    sensor = _sensor(world, {"kind": "disconnect", "at_s": 0.5})
    sensor.open()
    sensor.read(1.0)
    time.sleep(0.55)
    with pytest.raises(SensorDisconnected):
        sensor.read(1.0)
    assert sensor.stats()["disconnects"] == 1
    with pytest.raises(SensorDisconnected):
        sensor.open()  # still unplugged: the fault has no end


def test_stall_raises_frame_timeout_after_the_timeout(world):
    sensor = _sensor(world, {"kind": "stall", "at_s": 0.0, "for_s": 30.0})
    sensor.open()
    started = time.monotonic()
    with pytest.raises(FrameTimeout):
        sensor.read(0.2)
    assert time.monotonic() - started >= 0.2
    assert sensor.stats()["timeouts"] == 1


def test_stall_that_ends_within_the_timeout_delivers(world):
    sensor = _sensor(world, {"kind": "stall", "at_s": 0.0, "for_s": 0.1})
    sensor.open()
    frame = sensor.read(1.0)
    assert frame.seq == 0


def test_drop_skips_that_fraction_of_sequence_numbers(world):
    sensor = _sensor(world, {"kind": "drop", "at_s": 0.0, "level": 0.5}, rate_hz=2000.0)
    with sensor:
        seqs = [sensor.read(1.0).seq for _ in range(60)]
    skipped = seqs[-1] + 1 - len(seqs)
    assert np.all(np.diff(seqs) >= 1) and skipped > 0
    assert 0.3 < skipped / (seqs[-1] + 1) < 0.7
    assert sensor.stats()["dropped"] == skipped


def test_dust_fault_sets_that_sensors_dust_level(world):
    clear, dusty = _sensor(world), _sensor(world, {"kind": "dust", "at_s": 0.0, "level": 0.8})
    with clear, dusty:
        clear_valid = np.isfinite(clear.read(1.0).xyz_m[..., 2]).mean()
        dusty_valid = np.isfinite(dusty.read(1.0).xyz_m[..., 2]).mean()
    assert dusty_valid < clear_valid - 0.1


def test_slow_delivers_each_frame_late_but_stamped_when_taken(world):
    sensor = _sensor(world, {"kind": "slow", "at_s": 0.0, "level": 0.15})
    with sensor:
        frame = sensor.read(1.0)
        assert time.monotonic() - frame.timestamp_s >= 0.15


def test_slow_beyond_the_timeout_is_a_frame_timeout(world):
    sensor = _sensor(world, {"kind": "slow", "at_s": 0.0, "level": 0.5})
    with sensor, pytest.raises(FrameTimeout):
        sensor.read(0.1)


def test_fault_window_is_timed_from_the_service_start(world):
    fault = {"kind": "stall", "at_s": 10.0, "for_s": 5.0}
    before, during = _sensor(world, fault), _sensor(world, fault, started_s_ago=12.0)
    assert "stall" not in before.active_faults(time.monotonic())
    assert "stall" in during.active_faults(time.monotonic())
    assert "stall" not in during.active_faults(time.monotonic() + 4.0)


def test_faults_are_read_from_the_config_file(tmp_path):
    # the world in this process: the faults are the sensor's, not the station's
    site = tmp_path / "site.toml"
    site.write_text('[sim]\nprocess = false\n'
                    '[[sensors.right.faults]]\nkind = "drop"\nat_s = 0.0\nlevel = 1.5\n')
    config = load_config(site)
    with SensorContext() as context, pytest.raises(
            ConfigError, match=r"sensors\.right\.faults\.0\.level"):
        create_sensor("right", config, context)
    site.write_text('[sim]\nprocess = false\n'
                    '[[sensors.right.faults]]\nkind = "disconnect"\nat_s = 0.0\n')
    with SensorContext() as context:
        sensor = create_sensor("right", load_config(site), context)
        with pytest.raises(SensorDisconnected, match="unplugged"):
            sensor.open()


def test_synchronised_free_run_triggers_on_the_shared_clock_grid(world):
    period_s = 1 / 40.0
    pose = look_at_transform(np.array([1.2, 0.4, 3.0]), np.zeros(3))
    sensors = [SimSensor(name, world, pose, serial=name, rate_hz=40.0, faults=[],
                         start_monotonic_s=world.start_s, sync_offset_s=offset)
               for name, offset in (("left", 0.0), ("right", 0.004))]
    for earliest_s in world.start_s + np.array([0.0, 0.0031, 0.0251, 7.77]):
        left, right = (sensor._next_trigger_s(earliest_s) for sensor in sensors)
        for trigger_s, offset in ((left, 0.0), (right, 0.004)):
            assert earliest_s - 1e-9 <= trigger_s < earliest_s + period_s
            assert (trigger_s - world.start_s - offset) / period_s == pytest.approx(
                round((trigger_s - world.start_s - offset) / period_s), abs=1e-6)
    # free run: the sensor's own clock, from whenever it is asked
    assert _sensor(world)._next_trigger_s(12.345) == 12.345

