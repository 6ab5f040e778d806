"""Recording (edge record, RecordingWriter) and replay: a round trip is bit-exact."""

from __future__ import annotations

import json
from pathlib import Path

import genicam
import numpy as np
import pytest

from drivers import create_sensor
from drivers.base import FrameTimeout, SensorDisconnected
from drivers.context import SensorContext
from drivers.recording import RecordingWriter, frame_files, read_frame, read_meta
from edge.cli import main
from edge.config import Config, ConfigError
from edge.model import Frame


@pytest.fixture(scope="module")
def viky() -> Path:
    path = Path(genicam.__file__).with_name("viky.cti")
    assert path.is_file(), f"viky.cti is missing from the installed genicam package ({path})"
    return path


def replay_config(path: Path, **extra) -> Config:
    settings = {"driver": "replay", "path": str(path)} | extra
    return Config.model_validate({"sensors": {"left": settings}})


def test_a_live_recording_replays_bit_exact(viky, tmp_path):
    live_config = Config.model_validate(
        {"sensors": {"left": {"driver": "blaze", "serial": "0", "cti": str(viky)}}}
    )
    live = create_sensor("left", live_config, SensorContext())
    live.open()
    try:
        recorded = [live.read(2.0) for _ in range(4)]
    finally:
        live.close()
    writer = RecordingWriter(tmp_path, {"left": live.serial})
    for frame in recorded:
        writer.write(frame)

    replay = create_sensor(
        "left", replay_config(tmp_path, replay_pace="rate_hz", rate_hz=1000.0), SensorContext()
    )
    replay.open()
    played = [replay.read(1.0) for _ in range(4)]
    assert replay.serial == "0"
    for original, copy in zip(recorded, played, strict=True):
        assert copy.seq == original.seq
        assert copy.xyz_m.dtype == np.float32 and copy.xyz_m.tobytes() == original.xyz_m.tobytes()
        assert copy.intensity.tobytes() == original.intensity.tobytes()
    with pytest.raises(SensorDisconnected, match="ended"):
        replay.read(1.0)


def synthetic_recording(directory: Path, gap_s: float) -> list[Frame]:
    rng = np.random.default_rng(1)
    frames = []
    for seq in range(3):
        xyz = rng.normal(size=(6, 8, 3)).astype(np.float32)
        xyz[0, seq] = np.nan
        frames.append(
            Frame(
                sensor="left",
                serial="SN1",
                seq=seq,
                timestamp_s=100.0 + seq * gap_s,
                xyz_m=xyz,
                intensity=rng.integers(0, 65535, (6, 8), dtype=np.uint16),
                confidence=rng.integers(0, 65535, (6, 8), dtype=np.uint16),
            )
        )
    writer = RecordingWriter(directory, {"left": "SN1"})
    for frame in frames:
        writer.write(frame)
    return frames


def test_recorded_pace_holds_a_frame_back_until_its_recorded_gap(tmp_path):
    synthetic_recording(tmp_path, gap_s=30.0)
    replay = create_sensor("left", replay_config(tmp_path), SensorContext())
    replay.open()
    replay.read(0.1)
    with pytest.raises(FrameTimeout, match="away"):
        replay.read(0.05)


def test_rate_hz_pace_plays_as_fast_as_asked_whatever_was_recorded(tmp_path):
    synthetic_recording(tmp_path, gap_s=30.0)
    replay = create_sensor(
        "left", replay_config(tmp_path, replay_pace="rate_hz", rate_hz=500.0), SensorContext()
    )
    replay.open()
    assert [replay.read(1.0).seq for _ in range(3)] == [0, 1, 2]


def test_a_looped_replay_starts_over_with_increasing_seq_and_the_same_data(tmp_path):
    frames = synthetic_recording(tmp_path, gap_s=0.001)
    replay = create_sensor("left", replay_config(tmp_path, loop=True), SensorContext())
    replay.open()
    played = [replay.read(1.0) for _ in range(7)]
    assert [f.seq for f in played] == [0, 1, 2, 3, 4, 5, 6]
    assert played[4].xyz_m.tobytes() == frames[1].xyz_m.tobytes()
    assert played[5].confidence.tobytes() == frames[2].confidence.tobytes()
    assert replay.stats()["loops"] == 2


def test_a_replay_of_a_sensor_the_recording_lacks_is_a_config_error(tmp_path):
    synthetic_recording(tmp_path, gap_s=0.1)
    config = Config.model_validate(
        {"sensors": {"right": {"driver": "replay", "path": str(tmp_path)}}}
    )
    with pytest.raises(ConfigError, match=r"sensors.right.path: .*no sensor 'right'"):
        create_sensor("right", config, SensorContext())


def test_a_replay_of_a_missing_directory_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="sensors.left.path: .*not a recording"):
        create_sensor("left", replay_config(tmp_path / "nothing"), SensorContext())


def site_file(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "site.toml"
    path.write_text(body)
    return path


def test_edge_record_writes_every_configured_sensor_in_the_recording_format(viky, tmp_path):
    site = site_file(
        tmp_path,
        f"""
[sensors.left]
driver = "blaze"
serial = "0"
cti = "{viky}"
rate_hz = 100.0

[sensors.right]
driver = "blaze"
serial = "2"
cti = "{viky}"
rate_hz = 100.0
""",
    )
    out = tmp_path / "rec"
    assert main(["record", "--config", str(site), "--frames", "3", "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["sensors"] == {"left": "0", "right": "2"} and meta["units"] == "m"
    entries = list(frame_files(out))
    assert sorted(sensor for _, sensor, _ in entries) == ["left"] * 3 + ["right"] * 3
    with np.load(entries[0][2]) as data:
        assert data["xyz"].shape == (400, 400, 3) and data["xyz"].dtype == np.float32


def test_edge_record_records_a_genicam_stereo_pair_raw_before_it_is_calibrated(viky, tmp_path):
    site = site_file(
        tmp_path,
        f"""
[sensors.left]
driver = "stereo"
left_serial = "0"
right_serial = "1"
cti = "{viky}"
rate_hz = 100.0

[sensors.right]
driver = "blaze"
serial = "2"
cti = "{viky}"
rate_hz = 100.0
""",
    )
    out = tmp_path / "r"
    assert main(["record", "--config", str(site), "--frames", "1", "--out", str(out)]) == 0
    assert read_meta(out).stereo == {"left": None}  # no [stereo] table yet: pictures only
    frame = read_frame(out / "000000_left.npz")
    assert frame.xyz_m is None
    assert frame.images["left"].shape == frame.images["right"].shape
    assert frame.images["left"].dtype == np.uint8


def test_edge_record_of_an_absent_device_exits_1_naming_it(viky, tmp_path, capsys):
    # both of service.toml's sensors are replaced, so nothing simulated is opened
    site = site_file(
        tmp_path,
        f"""
[sensors.left]
driver = "blaze"
serial = "77"
cti = "{viky}"

[sensors.right]
driver = "blaze"
serial = "1"
cti = "{viky}"
""",
    )
    out = tmp_path / "r"
    assert main(["record", "--config", str(site), "--frames", "1", "--out", str(out)]) == 1
    assert "serial '77'" in capsys.readouterr().err
