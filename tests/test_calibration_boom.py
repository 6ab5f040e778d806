"""`edge calibrate boom`: the rigid fit from point pairs and its refusals, the CSV file,
the live procedure over the virtual bus with the simulated controller, and the service
refusing boom-frame targets without a measured boom transform."""

from __future__ import annotations

import tomllib
import uuid
from pathlib import Path

import cv2
import numpy as np
import pytest
from service_support import refused_run

from calibration import calfile
from calibration.boom import BoomCalibrationError, PointPairs, fit_boom, read_pairs
from calibration.calfile import (
    BoomCalibration,
    Calibration,
    SensorCalibration,
    read_calibration,
    write_calibration,
)
from edge.cli import main
from edge.config import ConfigError, load_config
from edge.geometry import look_at_transform
from edge.poses import with_boom_frame

ROOT = Path(__file__).resolve().parents[1]
GRATE = np.array([[-1.5, -1.5, 0.0], [1.5, -1.5, 0.0], [1.5, 1.5, 0.0], [-1.5, 1.5, 0.0],
                  [0.0, 0.0, 0.0], [0.7, -0.4, 0.0]])
LIMITS = {"max_residual_m": 0.010, "min_span_m": 1.5}


def _pose(rotation_deg: tuple[float, float, float] = (1.0, -2.0, 100.0),
          translation_m: tuple[float, float, float] = (3.0, -4.0, 1.5)) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.radians(np.array(rotation_deg)))[0]
    pose[:3, 3] = translation_m
    return pose


TRUE_POSE = _pose()


def _pairs(world: np.ndarray, pose: np.ndarray = TRUE_POSE, noise_m: float = 0.0,
           seed: int = 0) -> PointPairs:
    boom = world @ pose[:3, :3].T + pose[:3, 3]
    boom = boom + np.random.default_rng(seed).normal(0.0, noise_m, boom.shape)
    return PointPairs(world, boom, tuple(f"p{i + 1}" for i in range(len(world))))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cosine = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))))


def test_exact_pairs_give_the_true_transform_with_zero_residuals():
    fit = fit_boom(_pairs(GRATE), **LIMITS)
    assert np.allclose(fit.transform, TRUE_POSE, atol=1e-9)
    assert fit.rmse_m < 1e-9 and fit.scale == pytest.approx(1.0)
    assert fit.spans_m == pytest.approx((np.hypot(3, 3), np.hypot(3, 3)), rel=0.2)


def test_pairs_with_5_mm_noise_on_the_boom_side_fit_within_5_mm_and_0_2_deg():
    for seed in range(5):
        # 5 mm RMS per touched point: 2.9 mm per axis
        fit = fit_boom(_pairs(GRATE, noise_m=0.005 / np.sqrt(3), seed=seed), **LIMITS)
        assert np.linalg.norm(fit.transform[:3, 3] - TRUE_POSE[:3, 3]) < 0.005
        assert _angle_deg(fit.transform, TRUE_POSE) < 0.2
        assert len(fit.residuals_m) == len(GRATE) and fit.residuals_m.max() < 0.010


@pytest.mark.parametrize(("world", "message"), [
    (np.c_[np.linspace(-1.5, 1.5, 5), np.zeros(5), np.zeros(5)], "collinear"),
    (GRATE * 0.2, "bunched"),
    (GRATE[:3], "need at least 4"),
])
def test_pairs_that_do_not_span_the_grate_are_refused(world, message):
    with pytest.raises(BoomCalibrationError, match=message):
        fit_boom(_pairs(world), **LIMITS)


def test_a_scaled_boom_side_is_refused_as_non_rigid():
    pairs = _pairs(GRATE)
    scaled = PointPairs(pairs.world_m, pairs.boom_m * 1.05, pairs.names)
    with pytest.raises(BoomCalibrationError, match="non-rigid.*1.0500 times"):
        fit_boom(scaled, **LIMITS)


def test_pairs_out_of_order_are_refused_as_non_rigid_naming_the_points():
    pairs = _pairs(GRATE)
    swapped = PointPairs(pairs.world_m, pairs.boom_m[[1, 0, 2, 3, 4, 5]], pairs.names)
    with pytest.raises(BoomCalibrationError, match=r"non-rigid point set: p\d and p\d are"):
        fit_boom(swapped, **LIMITS)


def test_a_mirrored_controller_frame_is_refused():
    world = np.vstack([GRATE, [[0.0, 0.0, 1.0]]])  # one point off the grate plane
    pairs = _pairs(world)
    mirrored = PointPairs(pairs.world_m, pairs.boom_m * [1.0, -1.0, 1.0], pairs.names)
    with pytest.raises(BoomCalibrationError, match="mirror image"):
        fit_boom(mirrored, **LIMITS)


def test_a_z_down_controller_frame_is_refused():
    with pytest.raises(BoomCalibrationError, match="tilts the world's up 180 deg"):
        fit_boom(_pairs(GRATE, _pose((180.0, 0.0, 0.0))), **LIMITS)


def test_one_point_touched_3_cm_off_is_refused_naming_it():
    pairs = _pairs(GRATE)
    boom = pairs.boom_m.copy()
    boom[2] += [0.0, 0.03, 0.0]
    with pytest.raises(BoomCalibrationError, match=r"residual above 10.0 mm at p3 \d+\.\d mm"):
        fit_boom(PointPairs(pairs.world_m, boom, pairs.names), **LIMITS)


def _write_pairs(path: Path, pairs: PointPairs) -> Path:
    rows = ["# touched on site", "name,world_x,world_y,world_z,boom_x,boom_y,boom_z"]
    rows += [",".join([name, *(f"{v:.6f}" for v in (*w, *b))])
             for name, w, b in zip(pairs.names, pairs.world_m, pairs.boom_m, strict=True)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_the_csv_file_reads_back_its_pairs_and_names(tmp_path):
    pairs = read_pairs(_write_pairs(tmp_path / "pairs.csv", _pairs(GRATE)))
    assert pairs.names[0] == "p1" and np.allclose(pairs.world_m, GRATE)
    assert np.allclose(pairs.boom_m, _pairs(GRATE).boom_m, atol=1e-6)


@pytest.mark.parametrize(("text", "message"), [
    ("world_x,world_y,world_z,boom_x,boom_y\n", ":1: header must name"),
    ("world_x,world_y,world_z,boom_x,boom_y,boom_z,colour\n", "unknown \\['colour'\\]"),
    ("world_x,world_y,world_z,boom_x,boom_y,boom_z\n1,2,3,4,5,six\n", ":2: not a number"),
    ("world_x,world_y,world_z,boom_x,boom_y,boom_z\n1,2,3,4,5,nan\n", ":2: values must be finite"),
    ("world_x,world_y,world_z,boom_x,boom_y,boom_z\n1,2,3\n", ":2: 3 values"),
])
def test_a_bad_csv_file_is_refused_naming_file_and_line(tmp_path, text, message):
    path = tmp_path / "pairs.csv"
    path.write_text(text)
    with pytest.raises(calfile.CalibrationError, match=message) as caught:
        read_pairs(path)
    assert str(path) in str(caught.value)


def _sensor_file(path: Path) -> Path:
    sensors = {"left": SensorCalibration("SIM-LEFT", look_at_transform(np.array([-1.2, 0, 3]),
                                                                       np.zeros(3)))}
    meta = {"zero_adjust": {"x_range": [-1.5, 1.5], "y_range": [-1.5, 1.5], "top_z": 0.0}}
    write_calibration(path, Calibration(sensors, meta))
    return path


def test_calibrate_boom_from_pairs_writes_the_boom_table_and_prints_each_residual(
        tmp_path, capsys):
    out = _sensor_file(tmp_path / "cal.toml")
    pairs = _write_pairs(tmp_path / "pairs.csv", _pairs(GRATE, noise_m=0.002))
    assert main(["calibrate", "boom", "--pairs", str(pairs), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert all(f"p{i}: world" in printed and "residual" in printed for i in range(1, 7))
    stored = read_calibration(out)
    assert stored.boom is not None and stored.boom.pairs == 6
    assert np.allclose(stored.boom.transform, TRUE_POSE, atol=0.01)
    assert 0 < stored.boom.rmse_m < 0.005 and len(stored.boom.residuals_m) == 6
    assert stored.sensors["left"].serial == "SIM-LEFT"  # the sensors are kept
    assert tomllib.loads(out.read_text())["boom"]["source"] == str(pairs)
    assert len(calfile.history_files(out)) == 1


def test_a_refused_boom_fit_exits_1_and_leaves_the_file_as_it_was(tmp_path, capsys):
    out = _sensor_file(tmp_path / "cal.toml")
    before = out.read_text()
    bunched = _write_pairs(tmp_path / "pairs.csv", _pairs(GRATE * 0.2))
    assert main(["calibrate", "boom", "--pairs", str(bunched), "--out", str(out)]) == 1
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "do not span the grate" in error[0]
    assert error[0].endswith("nothing written")
    assert out.read_text() == before and not calfile.history_files(out)


def test_calibrate_boom_without_a_sensor_calibration_is_refused(tmp_path, capsys):
    pairs = _write_pairs(tmp_path / "pairs.csv", _pairs(GRATE))
    out = tmp_path / "none.toml"
    assert main(["calibrate", "boom", "--pairs", str(pairs), "--out", str(out)]) == 1
    assert "run `edge calibrate` first" in capsys.readouterr().err
    assert not out.exists()


def test_live_boom_calibration_through_the_virtual_bus_and_the_simulated_controller(
        tmp_path, capsys):
    true_pose = _pose((0.5, -1.0, 75.0), (-2.0, 5.0, 1.2))
    site = tmp_path / "site.toml"
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in true_pose)
    site.write_text(f'[can]\nchannel = "boomcal-{uuid.uuid4().hex}"\n'
                    f"[boom_sim]\nboom_transform = [{rows}]\ntool_noise_m = 0.002\n"
                    f"[calibration]\nboom_touch_timeout_s = 20.0\n")
    out = _sensor_file(tmp_path / "cal.toml")
    assert main(["calibrate", "boom", "--config", str(site), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "point 5/9: touch the centre" in printed and "back left corner: world" in printed
    assert "left edge middle" in printed
    stored = read_calibration(out).boom
    assert stored is not None and stored.source == "live" and stored.pairs == 9
    assert np.abs(stored.transform[:3, 3] - true_pose[:3, 3]).max() < 0.005
    assert _angle_deg(stored.transform, true_pose) < 0.2


def test_live_boom_calibration_without_a_controller_times_out_with_exit_1(tmp_path, capsys):
    site = tmp_path / "site.toml"
    site.write_text(f'[can]\nchannel = "boomcal-{uuid.uuid4().hex}"\n'
                    "[boom_sim]\nenabled = false\n[calibration]\nboom_touch_timeout_s = 0.5\n")
    out = _sensor_file(tmp_path / "cal.toml")
    assert main(["calibrate", "boom", "--config", str(site), "--out", str(out)]) == 1
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert "no BOOM_TOOL from the boom controller at 0x81" in error
    assert "tool calibration mode" in error and read_calibration(out).boom is None


@pytest.mark.parametrize("matrix", [
    [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]],  # scale
    [[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],  # shear
    [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],  # mirror
    [[1, 0, 0, "nan"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    [[1, 0, 0, "inf"], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
])
def test_the_config_rejects_a_non_rigid_or_non_finite_boom_transform(tmp_path, matrix):
    rows = ", ".join("[" + ", ".join(str(v) if not isinstance(v, str) else v for v in row) + "]"
                     for row in matrix)
    site = tmp_path / "site.toml"
    site.write_text(f"[can]\nboom_transform = [{rows}]\n")
    with pytest.raises(ConfigError, match="config key can.boom_transform") as caught:
        load_config(site)
    assert str(site) in str(caught.value)


def _with_boom(path: Path, pose: np.ndarray) -> Path:
    current = read_calibration(path)
    boom = BoomCalibration(pose, 0.002, 5)
    write_calibration(path, Calibration(current.sensors, current.meta, boom=boom))
    return path


def test_the_deployed_config_needs_the_measured_boom_table_and_uses_it(tmp_path):
    cal = _sensor_file(tmp_path / "cal.toml")
    site = tmp_path / "site.toml"
    text = (ROOT / "deploy" / "service.toml").read_text().replace(
        'file = "/etc/rockbreaker/calibration.toml"', f'file = "{cal}"')
    site.write_text(text)
    config = load_config(site)
    assert config.can.target_frame == "boom" and config.can.boom_transform is None
    with pytest.raises(ConfigError, match=r'target_frame: "boom" but the boom transform was '
                                          r"never measured \(no \[boom\] table in"):
        with_boom_frame(config)
    _with_boom(cal, TRUE_POSE)
    assert np.allclose(with_boom_frame(config).can.boom_transform, TRUE_POSE)


def test_a_configured_transform_must_agree_with_the_measured_one(tmp_path):
    cal = _with_boom(_sensor_file(tmp_path / "cal.toml"), TRUE_POSE)
    site = tmp_path / "site.toml"
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in np.eye(4))
    site.write_text(f'[calibration]\nfile = "{cal}"\n[can]\ntarget_frame = "boom"\n'
                    f"boom_transform = [{rows}]\n")
    with pytest.raises(ConfigError, match="differs from the measured"):
        with_boom_frame(load_config(site))


def test_the_service_refuses_to_start_with_boom_frame_targets_and_no_measured_frame(
        tmp_path, capsys, caplog):
    site = tmp_path / "site.toml"
    site.write_text('[can]\ntarget_frame = "boom"\n[metrics]\nport = 0\n[ui]\nport = 0\n')
    line = refused_run(site, capsys, caplog)
    assert "never measured" in line and "edge calibrate boom" in line


def test_recalibrating_the_sensors_keeps_the_boom_table(tmp_path, monkeypatch, capsys):
    from calibration.sources import SensorCloud
    from calibration.zero_adjust import ZeroAdjustment
    from edge.commands import calibrate

    out = _with_boom(_sensor_file(tmp_path / "cal.toml"), TRUE_POSE)
    clouds = {name: SensorCloud(name, "", np.zeros((1, 3)), "x.ply") for name in ("a", "b")}
    adjustment = ZeroAdjustment(np.eye(4), (-1.5, 1.5), (-1.5, 1.5), 0.0, 0.002, 1000, True)
    fresh = Calibration({"left": SensorCalibration("SIM-LEFT", np.eye(4))}, {"date": "now"})
    monkeypatch.setattr(calibrate, "_clouds", lambda *_: clouds)
    monkeypatch.setattr(calibrate, "solve", lambda *_args, **_kw: (fresh, adjustment))
    assert main(["calibrate", "--ply", "a=x.ply", "--ply", "b=x.ply", "--out", str(out)]) == 0
    stored = read_calibration(out)
    assert np.allclose(stored.sensors["left"].transform, np.eye(4))  # the new calibration
    assert stored.boom is not None and np.allclose(stored.boom.transform, TRUE_POSE)
