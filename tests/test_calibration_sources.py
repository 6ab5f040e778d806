"""Live capture through the driver registry, and per-pixel frame averaging."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.calfile import CalibrationError
from calibration.sources import average_frames, capture_live
from edge.config import load_config


def test_average_keeps_pixels_valid_in_at_least_half_the_frames():
    frames = [np.full((2, 2, 3), value) for value in (1.0, 2.0, 3.0, 6.0)]
    for index in (0, 1, 2):  # pixel (0, 0) valid in one frame of four
        frames[index][0, 0] = np.nan
    frames[3][0, 1] = np.nan  # pixel (0, 1) valid in three
    mean = average_frames(frames)
    assert np.all(np.isnan(mean[0, 0]))
    assert mean[0, 1] == pytest.approx([2.0, 2.0, 2.0])
    assert mean[1, 1] == pytest.approx([3.0, 3.0, 3.0])


def test_live_capture_reads_the_configured_sim_sensors_with_their_serials(tmp_path):
    site = tmp_path / "site.toml"
    # the simulated world in this process: what is pinned is the capture's
    site.write_text("[sim]\nprocess = false\n"
                    "[sensors.left]\nrate_hz = 200.0\n[sensors.right]\nrate_hz = 200.0\n")
    config = load_config(site)
    ticks: list[str] = []
    clouds = capture_live(config, ["left", "right"], 2, ticks.append)
    assert {name: cloud.serial for name, cloud in clouds.items()} == {
        "left": "SIM-LEFT", "right": "SIM-RIGHT"}
    assert all(cloud.origin == "live" and len(cloud.points_m) > 100_000
               for cloud in clouds.values())
    assert ticks == ["left: frame 1/2", "left: frame 2/2", "right: frame 1/2",
                     "right: frame 2/2"]


def test_live_capture_of_a_disconnected_sensor_fails_naming_it(tmp_path):
    site = tmp_path / "site.toml"
    site.write_text("[sim]\nprocess = false\n"
                    "[[sensors.right.faults]]\nkind = \"disconnect\"\nat_s = 0.0\n")
    config = load_config(site)
    with pytest.raises(CalibrationError, match="sensor 'right'"):
        capture_live(config, ["right"], 2)
