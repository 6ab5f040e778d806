"""Stereo frames through the product: recorded and replayed, `edge detect` writing the
depth, `edge run` with a simulated stereo pair sending targets over the virtual bus."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from service_support import STARTUP_S, running, service_config, wait_for

from drivers.recording import RecordingWriter, read_frame, read_meta
from drivers.replay import ReplaySensor
from drivers.sim.world import SimWorld, sim_pose, stereo_rig
from drivers.sim_config import SimSensorConfig
from edge.cli import main
from edge.config import Config, SimConfig, load_config
from edge.model import ServiceState
from edge.stereo.sensor import is_stereo, stereo_calibration

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "stereo.toml"


@pytest.fixture(scope="module")
def pair():
    sensor = SimSensorConfig(camera="stereo", position_m=(-0.2, -1.6, 3.4),
                          look_at_m=(0.0, 0.0, 0.0), rate_hz=15.0)
    config = Config(sensors={"cam": sensor}, sim=SimConfig(seed=5, process=False))
    world = SimWorld(config)
    return config, [world.render("cam", sim_pose(config, "cam"), seq=seq,
                                 timestamp_s=seq / 15.0) for seq in range(2)]


def test_a_stereo_recording_round_trips_pictures_truth_and_calibration(tmp_path, pair):
    config, frames = pair
    calibration = stereo_rig(config, "cam").calibration("cam")
    writer = RecordingWriter(tmp_path, {"cam": "SIM-CAM"}, {"cam": calibration})
    for frame in frames:
        writer.write(frame)
    meta = read_meta(tmp_path)
    np.testing.assert_array_equal(meta.stereo["cam"].left_matrix, calibration.left_matrix)
    np.testing.assert_array_equal(meta.stereo["cam"].right_to_left, calibration.right_to_left)
    back = read_frame(tmp_path / "000001_cam.npz")
    assert back.xyz_m is None and back.seq == 1
    for side in ("left", "right"):
        np.testing.assert_array_equal(back.images[side], frames[1].images[side])
    np.testing.assert_array_equal(back.truth_ids, frames[1].truth_ids)
    np.testing.assert_array_equal(back.truth_depth_m, frames[1].truth_depth_m)
    # the replay of it is a stereo sensor calibrated by its recording
    replay = load_config_text(tmp_path, f'[sensors.cam]\ndriver = "replay"\n'
                                        f'path = "{tmp_path}"\nreplay_pace = "rate_hz"\n')
    assert is_stereo(replay, "cam")
    np.testing.assert_array_equal(stereo_calibration(replay, "cam").right_matrix,
                                  calibration.right_matrix)
    sensor = ReplaySensor("cam", replay.sensors["cam"])
    sensor.open()
    played = sensor.read(2.0)
    np.testing.assert_array_equal(played.images["left"], frames[0].images["left"])


def test_a_recording_frame_with_half_a_pair_is_refused_naming_the_file(tmp_path, pair):
    _, frames = pair
    path = tmp_path / "000000_cam.npz"
    np.savez(path, left=frames[0].images["left"], right=frames[0].images["right"][:100],
             timestamp_ns=np.int64(0), seq=np.int64(0))
    from drivers.recording import RecordingError

    with pytest.raises(RecordingError, match="000000_cam.npz"):
        read_frame(path)


def load_config_text(tmp_path: Path, text: str) -> Config:
    path = tmp_path / "site.toml"
    path.write_text(text)
    return load_config(path)


def test_edge_record_then_detect_writes_the_plan_and_the_depth_map(tmp_path):
    site = tmp_path / "site.toml"
    # the commands in this process, the simulated world too: what is pinned is the
    # recording and the detection, not the station's processes
    site.write_text(EXAMPLE.read_text() + "\n[sim]\nseed = 3\nprocess = false\n")
    recording = tmp_path / "rec"
    assert main(["record", "--config", str(site), "--frames", "1",
                 "--out", str(recording)]) == 0
    assert "right" in read_meta(recording).stereo
    out = tmp_path / "out"
    assert main(["detect", str(recording), "--config", str(site), "--out", str(out)]) == 0
    stem = f"rec_{0:06d}"
    plan = json.loads((out / f"{stem}.json").read_text())
    depth = np.load(out / f"{stem}.depth.npy")
    labels = np.load(out / f"{stem}.labels.npy")
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    truth = read_frame(recording / "000000_right.npz").truth_depth_m
    both = np.isfinite(depth) & np.isfinite(truth)
    assert both.mean() > 0.5
    assert np.median(np.abs(depth[both] - truth[both]) / truth[both]) < 0.01
    assert plan["rocks"] and labels.shape == (2 * 480 * 640,)  # ToF pixels, then the pair's
    assert (labels[480 * 640:] >= 0).sum() > 1000  # the stereo sensor's pixels found rocks


def test_edge_run_with_a_simulated_stereo_pair_sends_targets_over_the_bus(tmp_path):
    # A pair's depth costs a loaded machine seconds a frame set: at 5 Hz, with the
    # freshness limits at their widest, its plans are still fresh enough to go out (at the
    # defaults, 15 Hz, 0.5 s and 2 s, every plan was refused at load 12-45).
    config = service_config(tmp_path, "[planning]\nmax_age_s = 2.0\n", rate_hz=5.0)
    example = load_config(EXAMPLE)
    # the stereo pair alone: every target comes from its depth
    config = config.model_copy(update={
        "sensors": {"right": example.sensors["right"].model_copy(update={"rate_hz": 5.0})},
        "stereo": example.stereo,
        "can": config.can.model_copy(update={"plan_hold_s": 10.0})})
    with running(config) as (app, bus):
        wait_for(lambda: any(e.name == "EDGE_TARGET" for e in bus.snapshot()), STARTUP_S,
                 "a target on the bus")
        assert app.last_plan is not None and app.last_plan.rocks
    # every target went out while the service saw (whatever the load made of the states)
    assert set(bus.targets_by_state()) <= {ServiceState.OK, ServiceState.DEGRADED}


def test_edge_simulate_writes_a_stereo_pairs_scene_that_replays_as_stereo(tmp_path):
    out = tmp_path / "scenes"
    assert main(["simulate", "--out", str(out), "--scenes", "1", "--config", str(EXAMPLE)]) == 0
    truth = json.loads((out / "scene_0000.json").read_text())
    assert truth["sensors"]["right"]["valid_pixels"] > 0.5 * 640 * 480  # the pair's depth
    meta = read_meta(out / "scene_0000")
    assert meta.stereo["right"] is not None and "left" not in meta.stereo
    assert "left" in read_frame(out / "scene_0000" / "000000_right.npz").images


def test_detect_reports_a_pair_it_cannot_match_on_one_line_and_goes_on(tmp_path, pair, capsys):
    config, frames = pair
    calibration = stereo_rig(config, "cam").calibration("cam")
    small = tmp_path / "small"
    writer = RecordingWriter(small, {"cam": "SIM-CAM"}, {"cam": calibration})
    half = {side: image[::2, ::2].copy() for side, image in frames[0].images.items()}
    writer.write(replace(frames[0], images=half, truth_ids=None, truth_depth_m=None))
    uncalibrated = tmp_path / "uncalibrated"
    RecordingWriter(uncalibrated, {"cam": "SIM-CAM"}, {"cam": None}).write(frames[0])
    site = tmp_path / "site.toml"
    site.write_text('[sensors.cam]\ndriver = "sim"\nposition_m = [-0.2, -1.6, 3.4]\n'
                    'look_at_m = [0.0, 0.0, 0.0]\n')
    status = main(["detect", str(small), str(uncalibrated), "--config", str(site),
                   "--out", str(tmp_path / "out")])
    errors = capsys.readouterr().err.strip().splitlines()
    assert status == 1 and len(errors) == 2
    assert "small" in errors[0] and "320 x 240" in errors[0]
    assert "uncalibrated" in errors[1] and "edge calibrate stereo" in errors[1]
