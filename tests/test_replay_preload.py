"""The replay driver's preload, memory budget, trigger grid and delivery jitter."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from drivers import create_sensor
from drivers.context import SensorContext
from drivers.recording import RecordingWriter
from drivers.replay import frame_nbytes, preloaded
from edge.cli import main
from edge.config import Config, ConfigError
from edge.model import Frame


def write_recording(directory: Path, sensors: tuple[str, ...] = ("left",), frames: int = 3,
                    shape: tuple[int, int] = (6, 8)) -> dict[str, list[Frame]]:
    rng = np.random.default_rng(2)
    written: dict[str, list[Frame]] = {name: [] for name in sensors}
    writer = RecordingWriter(directory, {name: f"SN-{name}" for name in sensors})
    for seq in range(frames):
        for name in sensors:
            frame = Frame(sensor=name, serial=f"SN-{name}", seq=seq,
                          timestamp_s=10.0 + seq / 30,
                          xyz_m=rng.normal(size=(*shape, 3)).astype(np.float32),
                          intensity=rng.integers(0, 65535, shape, dtype=np.uint16),
                          truth_ids=rng.integers(-1, 9, shape, dtype=np.int32))
            writer.write(frame)
            written[name].append(frame)
    return written


def config_of(path: Path, sensors: tuple[str, ...] = ("left",), **extra) -> Config:
    settings = {"driver": "replay", "path": str(path), "replay_pace": "rate_hz",
                "rate_hz": 200.0, "loop": True} | extra
    return Config.model_validate({"sensors": {name: settings for name in sensors}})


def test_a_preloaded_replay_plays_the_decoded_frames_without_reading_the_files_again(
        tmp_path):
    written = write_recording(tmp_path)["left"]
    replay = create_sensor("left", config_of(tmp_path, preload=True), SensorContext())
    for path in tmp_path.glob("*.npz"):
        path.unlink()  # every frame is in memory: the files are no longer needed
    replay.open()
    played = [replay.read(1.0) for _ in range(5)]
    assert [frame.seq for frame in played] == [0, 1, 2, 3, 4]
    for frame, original in zip(played, written + written[:2], strict=True):
        assert frame.xyz_m.tobytes() == original.xyz_m.tobytes()
        assert frame.intensity.tobytes() == original.intensity.tobytes()
        assert frame.truth_ids.tobytes() == original.truth_ids.tobytes()
    assert replay.preloaded_mib == pytest.approx(3 * frame_nbytes(written[0]) / 2**20)


def test_preloaded_frames_are_read_only_so_no_consumer_can_alter_the_next_loop(tmp_path):
    write_recording(tmp_path, frames=1)
    replay = create_sensor("left", config_of(tmp_path, preload=True), SensorContext())
    replay.open()
    frame = replay.read(1.0)
    with pytest.raises(ValueError, match="read-only"):
        frame.xyz_m[0, 0, 0] = 0.0


def test_a_preload_over_its_budget_is_refused_naming_the_key_and_the_size(tmp_path):
    write_recording(tmp_path, frames=4, shape=(64, 64))  # 4 x 80 KiB
    with pytest.raises(ConfigError, match=r"sensors\.left\.preload_budget_mib: .*needs about "
                                          r"0\.3 MiB decoded \(4 frames\), over the budget "
                                          r"of 0\.2 MiB"):
        create_sensor("left", config_of(tmp_path, preload=True, preload_budget_mib=0.2),
                      SensorContext())
    create_sensor("left", config_of(tmp_path, preload=True, preload_budget_mib=0.4),
                  SensorContext())


def test_a_corrupt_frame_fails_the_preload_naming_the_file(tmp_path):
    write_recording(tmp_path)
    (tmp_path / "000001_left.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match=r"sensors\.left\.path: .*000001_left\.npz"):
        create_sensor("left", config_of(tmp_path, preload=True), SensorContext())


def test_replayed_sensors_with_a_sync_offset_trigger_on_one_shared_grid(tmp_path):
    write_recording(tmp_path, sensors=("left", "right"))
    epoch_s = time.monotonic()
    context = SensorContext(start_monotonic_s=epoch_s)
    left = create_sensor("left", config_of(tmp_path, sensors=("left", "right"),
                                           sync_offset_s=0.0), context)
    right = create_sensor("right", config_of(tmp_path, sensors=("left", "right"),
                                             sync_offset_s=0.001), context)
    left.open()
    time.sleep(0.0123)  # opened out of phase; the grid puts them back in step
    right.open()
    period_s = 1 / 200
    for _ in range(4):
        a, b = left.read(1.0), right.read(1.0)
        assert (a.timestamp_s - epoch_s) / period_s == pytest.approx(
            round((a.timestamp_s - epoch_s) / period_s), abs=1e-6)
        assert (b.timestamp_s - epoch_s - 0.001) / period_s == pytest.approx(
            round((b.timestamp_s - epoch_s - 0.001) / period_s), abs=1e-6)


def test_a_frame_is_stamped_at_its_trigger_and_delivered_its_latency_and_jitter_later(
        tmp_path):
    write_recording(tmp_path)
    replay = create_sensor("left", config_of(tmp_path, rate_hz=50.0, replay_latency_s=0.004,
                                             replay_jitter_s=0.003), SensorContext())
    replay.open()
    delays = []
    for _ in range(12):
        frame = replay.read(1.0)
        delays.append(time.monotonic() - frame.timestamp_s)
    assert min(delays) >= 0.004
    assert np.std(delays) > 0  # the jitter varies from frame to frame


def test_a_reader_that_falls_behind_gets_the_next_frame_now_not_a_backlog(tmp_path):
    write_recording(tmp_path)
    replay = create_sensor("left", config_of(tmp_path, rate_hz=100.0), SensorContext())
    replay.open()
    replay.read(1.0)
    time.sleep(0.1)  # ten periods late
    late = replay.read(1.0)
    assert time.monotonic() - late.timestamp_s < 0.05
    after = replay.read(1.0)
    # the pace resumes from the late frame: the next comes a period after it, not sooner
    # (later only by as much as this reader itself was held up on a loaded machine)
    assert 0.01 - 1e-6 <= after.timestamp_s - late.timestamp_s < 0.05


def test_preloaded_sets_preload_on_replay_sensors_only(tmp_path):
    write_recording(tmp_path)
    config = Config.model_validate({"sensors": {
        "left": {"driver": "replay", "path": str(tmp_path)},
        "right": {"driver": "sim", "position_m": [1, 0, 3], "look_at_m": [0, 0, 0]}}})
    changed = preloaded(config)
    assert changed.sensors["left"].preload and not config.sensors["left"].preload
    assert changed.sensors["right"] == config.sensors["right"]


def test_edge_record_with_preload_refuses_a_recording_over_its_budget_in_one_line(
        tmp_path, capsys):
    recording = tmp_path / "in"
    write_recording(recording, sensors=("left", "right"), frames=4, shape=(64, 64))
    site = tmp_path / "site.toml"
    site.write_text(f'[sensors.left]\ndriver = "replay"\npath = "{recording}"\n'
                    'preload_budget_mib = 0.2\n'
                    f'[sensors.right]\ndriver = "replay"\npath = "{recording}"\n')
    status = main(["record", "--config", str(site), "--preload", "--frames", "2",
                   "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("edge record: sensors.left.preload_budget_mib: ")
    assert len(err.strip().splitlines()) == 1
    assert main(["record", "--config", str(site), "--frames", "2",
                 "--out", str(tmp_path / "out")]) == 0  # from disk: no budget to exceed
