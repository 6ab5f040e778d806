"""`edge calibrate` end to end on --ply files, its refusals, and the drift check."""

from __future__ import annotations

import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.calfile import Calibration, SensorCalibration, read_calibration, write_calibration
from calibration.check import registration_rmse_m
from drivers.sim import SimWorld
from edge.cli import main
from edge.config import GrateConfig, load_config
from edge.geometry import look_at_transform
from edge.model import Frame, FrameSet

POSES = {"left": look_at_transform(np.array([-1.2, -0.4, 3.0]), np.zeros(3)),
         "right": look_at_transform(np.array([1.2, 0.4, 3.0]), np.zeros(3)),
         "away": look_at_transform(np.array([7.0, 7.0, 3.0]), np.array([9.0, 9.0, 0.0]))}


def write_ply(path: Path, points: np.ndarray) -> Path:
    """ASCII PLY, NaN rows kept (as a driver dump would have them)."""
    header = ("ply\nformat ascii 1.0\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\n"
              "property float z\nend_header\n")
    rows = "".join(f"{x} {y} {z}\n" for x, y, z in points)
    path.write_text(header + rows)
    return path


@pytest.fixture(scope="module")
def frames() -> dict[str, np.ndarray]:
    """Organized sensor-frame clouds (quarter resolution) of the default sim station."""
    world = SimWorld(load_config())
    return {name: world.render(name, pose, seq=0, timestamp_s=0.0).xyz_m[::2, ::2]
            for name, pose in POSES.items()}


@pytest.fixture(scope="module")
def ply_mm(frames, tmp_path_factory) -> dict[str, Path]:
    """Each sensor's finite points as PLY in millimetres (the blaze's native unit)."""
    folder = tmp_path_factory.mktemp("ply")
    files = {}
    for name, xyz in frames.items():
        points = xyz.reshape(-1, 3)
        files[name] = write_ply(folder / f"{name}.ply",
                                points[np.all(np.isfinite(points), 1)] * 1000.0)
    return files


def _nudge(pose: np.ndarray) -> np.ndarray:
    nudge = np.eye(4)
    nudge[:3, :3] = cv2.Rodrigues(np.radians(np.array([1.5, -1.0, 2.0])))[0]
    nudge[:3, 3] = [0.04, -0.03, 0.05]
    return pose @ nudge


def test_calibrate_from_ply_files_writes_the_file_and_prints_grate_lines(ply_mm, tmp_path,
                                                                         capsys):
    rough = tmp_path / "rough.toml"
    write_calibration(rough, Calibration({name: SensorCalibration("", _nudge(POSES[name]))
                                          for name in ("left", "right")}))
    out = tmp_path / "cal.toml"
    code = main(["calibrate", "--ply", f"left={ply_mm['left']}", "--ply",
                 f"right={ply_mm['right']}", "--units", "mm", "--init", str(rough),
                 "--origin", "0,-1.4,0", "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    pasted = tomllib.loads(printed[printed.index("[site.grate]"):])["site"]["grate"]
    grate = GrateConfig(**pasted)  # valid config as printed
    assert grate.y_range[0] == pytest.approx(1.4 - 1.5, abs=0.1)  # origin moved to the front
    assert grate.x_range == pytest.approx((-1.5, 1.5), abs=0.1)
    stored = read_calibration(out)
    assert stored.sensors["left"].serial == "SIM-LEFT"  # from the config's sensors
    assert stored.sensors["right"].registered_to == "left"
    assert 0.3 < stored.sensors["right"].fitness <= 1.0 and stored.sensors["right"].rmse_m > 0
    assert {"software_version", "date", "zero_adjust"} <= set(stored.meta)
    relative = np.linalg.inv(stored.sensors["left"].transform) @ stored.sensors["right"].transform
    truth = np.linalg.inv(POSES["left"]) @ POSES["right"]
    assert np.linalg.norm(relative[:3, 3] - truth[:3, 3]) < 0.002
    # the sim's world has its origin at the grate centre; --origin moved it 1.4 m to -y
    assert stored.sensors["left"].transform[:3, 3] == pytest.approx([-1.2, -0.4 + 1.4, 3.0],
                                                                     abs=0.05)


@pytest.mark.parametrize(("case", "message"), [
    ("mm_read_as_m", "looks like millimetres read as metres"),
    ("m_read_as_mm", "looks like metres read as millimetres"),
    ("no_overlap", "looks elsewhere than the grate"),
    ("empty", "the cloud has no points"),
    ("nan_only", "no valid points"),
])
def test_bad_clouds_are_refused_with_the_reason_and_nothing_is_written(
        case, message, ply_mm, frames, tmp_path, capsys):
    units = "mm"
    right = ply_mm["right"]
    if case == "mm_read_as_m":
        units = "m"
    elif case == "m_read_as_mm":
        right = write_ply(tmp_path / "right_m.ply",
                          np.loadtxt(ply_mm["right"], skiprows=7) / 1000.0)
    elif case == "no_overlap":
        right = ply_mm["away"]
    elif case == "empty":
        right = write_ply(tmp_path / "empty.ply", np.empty((0, 3)))
    elif case == "nan_only":
        right = write_ply(tmp_path / "nan.ply", np.full((50, 3), np.nan))
    out = tmp_path / "cal.toml"
    code = main(["calibrate", "--ply", f"left={ply_mm['left']}", "--ply", f"right={right}",
                 "--units", units, "--coarse", "features", "--out", str(out)])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 1
    assert message in error and "nothing written" in error
    assert not out.exists()


def test_check_passes_a_good_calibration_and_flags_a_knocked_camera(frames, ply_mm, tmp_path,
                                                                    capsys):
    good = tmp_path / "good.toml"
    write_calibration(good, Calibration({n: SensorCalibration("", POSES[n])
                                         for n in ("left", "right")}))
    args = ["calibrate", "--check", "--ply", f"left={ply_mm['left']}", "--ply",
            f"right={ply_mm['right']}", "--units", "mm"]
    assert main([*args, "--out", str(good)]) == 0
    assert "registration residual" in capsys.readouterr().out
    knocked = np.eye(4)
    knocked[:3, :3] = cv2.Rodrigues(np.radians(np.array([0.0, 1.0, 0.0])))[0]
    moved = tmp_path / "moved.toml"
    sensors = {"left": SensorCalibration("", POSES["left"]),
               "right": SensorCalibration("", POSES["right"] @ knocked)}
    write_calibration(moved, Calibration(sensors))
    assert main([*args, "--out", str(moved)]) == 1
    assert "a sensor has moved" in capsys.readouterr().err


def _frame_set(frames: dict[str, np.ndarray], names: list[str]) -> FrameSet:
    return FrameSet(1, {name: Frame(name, "", 0, 0.0, frames[name]) for name in names})


def test_registration_rmse_grows_when_a_transform_is_off(frames):
    both = _frame_set(frames, ["left", "right"])
    right = POSES["right"]
    calibrated = registration_rmse_m(both, {"left": POSES["left"], "right": right})
    shifted = right.copy()
    shifted[:3, 3] += [0.0, 0.0, 0.02]
    drifted = registration_rmse_m(both, {"left": POSES["left"], "right": shifted})
    assert calibrated is not None and drifted is not None
    assert calibrated < 0.012  # two sensors' range noise (~6 mm each), not misalignment
    assert drifted > 1.5 * calibrated


def test_registration_rmse_is_none_for_one_sensor_or_no_overlap(frames):
    assert registration_rmse_m(_frame_set(frames, ["left"]), {"left": POSES["left"]}) is None
    apart = _frame_set(frames, ["left", "away"])
    far = POSES["away"].copy()
    far[:3, 3] += [50.0, 0.0, 0.0]
    assert registration_rmse_m(apart, {"left": POSES["left"], "away": far}) is None
