"""The calibration file: round trip, atomic replacement, dated history, owner and mode,
serial check at start."""

from __future__ import annotations

import grp
import os
import stat

import numpy as np
import pytest

from calibration import calfile
from calibration.calfile import (
    Calibration,
    CalibrationError,
    SensorCalibration,
    StereoCalibration,
    provenance,
    read_calibration,
    write_calibration,
)
from edge import __version__
from edge.config import ConfigError, load_config
from edge.geometry import look_at_transform
from edge.poses import sensor_transforms


def _calibration(x_m: float = 1.2) -> Calibration:
    sensors = {
        "left": SensorCalibration("SIM-LEFT", look_at_transform(np.array([-x_m, 0, 3]),
                                                                np.zeros(3)), 1.0, 0.0),
        "right": SensorCalibration("SIM-RIGHT", look_at_transform(np.array([x_m, 0, 3]),
                                                                  np.zeros(3)), 0.61, 0.0042,
                                   registered_to="left"),
    }
    meta = {**provenance(), "reference": "left", "zero_adjust": {"plane_rmse_m": 0.003}}
    return Calibration(sensors, meta)


def _stereo() -> StereoCalibration:
    pose = np.eye(4)
    pose[0, 3] = 0.12
    matrix = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    return StereoCalibration((640, 480), matrix, np.zeros(5), matrix, np.full(5, 0.01), pose,
                             0.21, 12, "stereo")


def test_file_round_trips_transforms_quality_provenance_and_stereo(tmp_path):
    path = tmp_path / "cal.toml"
    original = _calibration()
    write_calibration(path, Calibration(original.sensors, original.meta, _stereo()))
    back = read_calibration(path)
    assert back.meta["software_version"] == __version__ and "date" in back.meta
    assert back.meta["zero_adjust"] == {"plane_rmse_m": 0.003}
    for name, sensor in original.sensors.items():
        assert np.allclose(back.sensors[name].transform, sensor.transform)
        assert back.sensors[name].serial == sensor.serial
        assert back.sensors[name].fitness == pytest.approx(sensor.fitness)
        assert back.sensors[name].registered_to == sensor.registered_to
    assert back.stereo is not None
    assert back.stereo.baseline_m == pytest.approx(0.12)
    assert np.allclose(back.stereo.right_distortion, 0.01)
    assert back.stereo.rms_px == pytest.approx(0.21) and back.stereo.sensor == "stereo"


def test_interrupted_write_leaves_the_old_file_intact_and_no_temp_file(tmp_path, monkeypatch):
    path = tmp_path / "cal.toml"
    write_calibration(path, _calibration(1.2))
    before = path.read_text()

    def crash(*_args: object) -> None:
        raise OSError("power cut")

    monkeypatch.setattr(calfile.os, "replace", crash)
    with pytest.raises(OSError, match="power cut"):
        write_calibration(path, _calibration(2.0))
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.toml"]


def test_rewrites_keep_the_last_five_calibrations_as_dated_files(tmp_path):
    path = tmp_path / "cal.toml"
    texts = []
    for step in range(8):
        write_calibration(path, _calibration(1.0 + step / 10))
        os.utime(path, (1_700_000_000 + step * 3600,) * 2)  # calibrated an hour apart
        texts.append(path.read_text())
    history = calfile.history_files(path)
    assert [p.name for p in history] == [
        f"cal.20231115T{hour:02d}1320Z.toml" for hour in range(5)]
    assert [p.read_text() for p in history] == texts[2:7]  # the five before the current
    assert read_calibration(path).sensors["right"].transform[0, 3] == pytest.approx(1.7)
    assert len(list(tmp_path.iterdir())) == 6


def test_two_calibrations_in_one_second_are_both_kept(tmp_path):
    path = tmp_path / "cal.toml"
    for step in range(3):
        write_calibration(path, _calibration(1.0 + step))
        os.utime(path, (1_700_000_000,) * 2)
    assert [p.name for p in calfile.history_files(path)] == [
        "cal.20231114T221320Z.toml", "cal.20231114T221320Z-1.toml"]


def test_a_new_file_is_readable_by_the_service_group_only(tmp_path, monkeypatch):
    group = grp.getgrgid(os.getgid()).gr_name
    monkeypatch.setattr(calfile, "SERVICE_GROUP", group)
    path = tmp_path / "cal.toml"
    write_calibration(path, _calibration())
    info = os.stat(path)
    assert stat.S_IMODE(info.st_mode) == 0o640 and info.st_gid == os.getgid()


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a file away needs root")
def test_a_rewrite_as_root_keeps_the_owner_group_and_mode(tmp_path):
    path = tmp_path / "cal.toml"
    write_calibration(path, _calibration(1.2))
    os.chown(path, 65534, 65534)  # e.g. the service user, set up by hand
    os.chmod(path, 0o604)
    write_calibration(path, _calibration(2.0))
    info = os.stat(path)
    assert (info.st_uid, info.st_gid, stat.S_IMODE(info.st_mode)) == (65534, 65534, 0o604)
    kept = os.stat(calfile.history_files(path)[0])
    assert (kept.st_uid, kept.st_gid, stat.S_IMODE(kept.st_mode)) == (65534, 65534, 0o604)


def test_a_rewrite_keeps_the_mode_for_any_user(tmp_path):
    path = tmp_path / "cal.toml"
    write_calibration(path, _calibration(1.2))
    os.chmod(path, 0o600)
    write_calibration(path, _calibration(2.0))
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600


def test_service_start_refuses_a_connected_serial_that_differs_from_the_file(tmp_path):
    path = tmp_path / "cal.toml"
    write_calibration(path, _calibration())
    site = tmp_path / "site.toml"
    site.write_text(f'[calibration]\nfile = "{path}"\n')
    config = load_config(site)
    good = sensor_transforms(config, {"left": "SIM-LEFT", "right": "SIM-RIGHT"})
    assert np.allclose(good["right"], _calibration().sensors["right"].transform)
    with pytest.raises(ConfigError, match="'right' was calibrated as serial 'SIM-RIGHT' but "
                                          "serial 'SN-9' is connected"):
        sensor_transforms(config, {"left": "SIM-LEFT", "right": "SN-9"})


@pytest.mark.parametrize(("text", "message"), [
    ("[sensors.left]\nserial = 'x'\n", "sensors.left: missing transform"),
    ("[sensors.left]\ntransform = [[1, 0], [0, 1]]\n", "finite 4 x 4"),
    ("[sensors.left]\ntransform = [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n",
     "not orthonormal"),
    ("[stereo]\nrms_px = 0.2\n", "stereo: missing image_size"),
    ("title = 'nothing'\n", "no \\[sensors.NAME\\] tables"),
    ("[sensors\n", "cannot read calibration"),
])
def test_malformed_file_is_rejected_naming_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message) as caught:
        read_calibration(path)
    assert str(path) in str(caught.value)
