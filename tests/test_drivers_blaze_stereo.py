"""blaze and stereo drivers on viky.cti through the registry, as the service builds them."""

from __future__ import annotations

from pathlib import Path

import genicam
import numpy as np
import pytest

from drivers import create_sensor
from drivers.base import FrameTimeout, SensorDisconnected
from drivers.context import SensorContext
from edge.cli import main
from edge.config import Config, ConfigError


@pytest.fixture(scope="module")
def viky() -> Path:
    path = Path(genicam.__file__).with_name("viky.cti")
    assert path.is_file(), f"viky.cti is missing from the installed genicam package ({path})"
    return path


@pytest.fixture
def sensors():
    opened = []

    def make(config: Config, name: str):
        sensor = create_sensor(name, config, SensorContext())
        sensor.open()
        opened.append(sensor)
        return sensor

    yield make
    for sensor in opened:
        sensor.close()


def blaze_config(viky: Path, **extra) -> Config:
    return Config.model_validate(
        {
            "sensors": {
                "left": {"driver": "blaze", "serial": "0", "cti": str(viky), "rate_hz": 100.0}
                | extra,
                "right": {"driver": "blaze", "serial": "1", "cti": str(viky), "rate_hz": 100.0},
            }
        }
    )


def test_multipart_range_and_intensity_become_a_metre_scaled_organized_cloud(viky, sensors):
    frame = sensors(blaze_config(viky), "left").read(2.0)
    assert frame.sensor == "left" and frame.serial == "0"
    assert frame.xyz_m.shape == (400, 400, 3) and frame.xyz_m.dtype == np.float32
    # viky's planar range: A = column, B = row, C = a bouncing ball, all in millimetres
    u = np.arange(400, dtype=np.float32) * np.float32(1e-3)
    np.testing.assert_array_equal(frame.xyz_m[..., 0], np.broadcast_to(u, (400, 400)))
    np.testing.assert_array_equal(frame.xyz_m[..., 1], np.broadcast_to(u[:, None], (400, 400)))
    assert np.nanmin(frame.xyz_m[..., 2]) >= 0.0 and np.nanmax(frame.xyz_m[..., 2]) < 0.5
    assert frame.intensity.shape == (400, 400) and frame.intensity.dtype == np.uint16
    assert frame.confidence is None  # viky has no confidence component
    assert frame.temperature_state is None  # nor a TemperatureState


def test_two_blaze_sensors_stream_together_with_their_own_sequences(viky, sensors):
    config = blaze_config(viky)
    left, right = sensors(config, "left"), sensors(config, "right")
    frames = [(left.read(2.0), right.read(2.0)) for _ in range(5)]
    for sensor_frames in zip(*frames, strict=True):
        seqs = [f.seq for f in sensor_frames]
        assert seqs == sorted(set(seqs))
    assert left.stats()["frames"] == right.stats()["frames"] == 5


def test_blaze_settings_the_device_lacks_are_logged_once_each(viky, sensors, caplog):
    config = blaze_config(
        viky, operating_mode="LongRange", exposure_time_s=0.001, multi_camera_channel=2,
        sync_offset_s=0.001,
    )
    with caplog.at_level("INFO"):
        sensors(config, "left")
    for missing in ("OperatingMode", "ExposureTime", "MultiCameraChannel", "PtpEnable",
                    "SyncFreeRunTimerStartTimeLow", "SyncFreeRunTimerUpdate"):
        assert caplog.text.count(f"left: device has no {missing}") == 1
    assert "left: device has no Confidence component" in caplog.text


def test_a_range_format_the_device_lacks_falls_back_with_a_log_line(viky, sensors, caplog):
    with caplog.at_level("INFO"):
        frame = sensors(blaze_config(viky, range_format="Coord3D_C16"), "left").read(2.0)
    assert "left: Range has no Coord3D_C16, using Coord3D_ABC32f_Planar" in caplog.text
    assert frame.xyz_m.shape == (400, 400, 3)


def test_blaze_with_a_serial_not_on_the_producer_cannot_open(viky):
    config = Config.model_validate(
        {"sensors": {"left": {"driver": "blaze", "serial": "99", "cti": str(viky)}}}
    )
    sensor = create_sensor("left", config, SensorContext())
    with pytest.raises(SensorDisconnected, match="serial '99'"):
        sensor.open()
    sensor.close()


def stereo_config(viky: Path, tolerance_s: float) -> Config:
    return Config.model_validate(
        {
            "sensors": {
                "pair": {
                    "driver": "stereo",
                    "left_serial": "0",
                    "right_serial": "1",
                    "cti": str(viky),
                    "rate_hz": 100.0,
                    "pair_tolerance_s": tolerance_s,
                }
            }
        }
    )


def test_stereo_pairs_two_devices_into_one_frame_of_two_pictures(viky, sensors):
    pair = sensors(stereo_config(viky, 0.01), "pair")
    frames = [pair.read(2.0) for _ in range(5)]
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    for frame in frames:
        assert frame.xyz_m is None and set(frame.images) == {"left", "right"}
        assert frame.images["left"].shape == (400, 400)
        assert frame.images["left"].dtype == np.uint8
    assert pair.serial == "0/1"
    assert pair.stats()["pairs"] == 5


def test_stereo_pictures_that_never_match_are_counted_as_sync_misses(viky, sensors):
    pair = sensors(stereo_config(viky, 1e-7), "pair")  # two fetches never lie 0.1 us apart
    with pytest.raises(FrameTimeout):
        pair.read(0.3)
    stats = pair.stats()
    assert stats["sync_miss"] > 0 and stats["pairs"] == 0


def test_a_cti_that_does_not_exist_is_a_config_error_naming_the_key(tmp_path):
    config = Config.model_validate(
        {"sensors": {"left": {"driver": "blaze", "serial": "0", "cti": str(tmp_path / "x.cti")}}}
    )
    with pytest.raises(ConfigError, match=r"config key sensors.left.cti: .*x.cti"):
        create_sensor("left", config, SensorContext())


def test_no_producer_on_the_gentl_path_stops_edge_record_with_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("GENICAM_GENTL64_PATH", str(tmp_path))  # a directory without .cti
    site = tmp_path / "site.toml"
    site.write_text(
        '[sensors.left]\ndriver = "blaze"\nserial = "0"\n'
        '[sensors.right]\ndriver = "blaze"\nserial = "1"\n'
    )
    out = tmp_path / "rec"
    assert main(["record", "--config", str(site), "--frames", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert (
        "config key sensors.left.cti: no GenTL producer (.cti) found in GENICAM_GENTL64_PATH" in err
    )


class _Node:
    def __init__(self, log: list, name: str) -> None:
        self._log, self._name, self._value = log, name, None

    @property
    def value(self):
        return self._value

    @value.setter
    def value(self, value) -> None:
        self._value = value
        self._log.append((self._name, value))

    def execute(self) -> None:
        self._log.append((self._name, "execute"))


class _NodeMap:
    """The blaze's synchronised-free-run features, recording what is written in order."""

    def __init__(self) -> None:
        self.log: list = []
        self._nodes = {name: _Node(self.log, name) for name in (
            "PtpEnable", "SyncFreeRunTimerEnable", "SyncFreeRunTimerTriggerRateAbs",
            "SyncFreeRunTimerStartTimeLow", "SyncFreeRunTimerStartTimeHigh",
            "SyncFreeRunTimerUpdate")}

    def has_node(self, name: str) -> bool:
        return name in self._nodes

    def get_node(self, name: str) -> _Node:
        return self._nodes[name]


def test_synchronised_free_run_programs_the_ptp_timer_with_rate_and_offset():
    from drivers.blaze import _synchronised_free_run

    node_map = _NodeMap()
    _synchronised_free_run(node_map, "left", 30.0, 4.5)  # 4.5e9 ns needs the high word
    assert node_map.log == [
        ("PtpEnable", True), ("SyncFreeRunTimerEnable", False),
        ("SyncFreeRunTimerTriggerRateAbs", 30.0),
        ("SyncFreeRunTimerStartTimeLow", 4_500_000_000 & 0xFFFFFFFF),
        ("SyncFreeRunTimerStartTimeHigh", 1),
        ("SyncFreeRunTimerUpdate", "execute"), ("SyncFreeRunTimerEnable", True)]
