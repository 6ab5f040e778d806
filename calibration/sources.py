"""The clouds calibration works on: point-cloud files or a few averaged live frames.

Every cloud is in its own sensor's frame, in metres, and is checked before
use so that a wrong file fails with a message that names it and says what is
wrong (empty, all NaN, millimetres read as metres) instead of a poor fit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from calibration.model import CalibrationError
from drivers.base import SensorError
from drivers.context import SensorContext
from edge.cloud_file import CloudFileError, read_cloud
from edge.config import Config

#: blaze-101 working range is 0.3 .. 10 m; a median range outside this band means wrong units
PLAUSIBLE_RANGE_M = (0.1, 20.0)
MIN_POINTS = 1000
_READ_TIMEOUT_S = 2.0
_READ_ATTEMPTS = 5

Units = Literal["m", "mm"]


@dataclass(frozen=True)
class SensorCloud:
    """One sensor's finite points (N x 3, metres, sensor frame) and where they came from."""

    name: str
    serial: str
    points_m: np.ndarray
    origin: str  # file path, or "live"


def check_cloud(name: str, points_m: np.ndarray, origin: str, units: Units = "m") -> np.ndarray:
    """The finite points of a cloud, or a CalibrationError that says what is wrong."""
    where = f"sensor {name!r} ({origin})"
    if len(points_m) == 0:
        raise CalibrationError(f"{where}: the cloud has no points")
    finite = points_m[np.all(np.isfinite(points_m), axis=1)]
    if len(finite) == 0:
        raise CalibrationError(f"{where}: no valid points (all {len(points_m)} are NaN)")
    median_m = float(np.median(np.linalg.norm(finite, axis=1)))
    low, high = PLAUSIBLE_RANGE_M
    if median_m > high:
        hint = "use --units mm" if units == "m" else "are these not sensor-frame points?"
        raise CalibrationError(
            f"{where}: median range {median_m:.1f} m is beyond a ToF sensor's reach: the cloud "
            f"looks like millimetres read as metres ({hint})")
    if median_m < low:
        hint = "use --units m" if units == "mm" else "is the cloud in its own sensor frame?"
        raise CalibrationError(
            f"{where}: median range {median_m:.4f} m is closer than a ToF sensor sees: the "
            f"cloud looks like metres read as millimetres ({hint})")
    if len(finite) < MIN_POINTS:
        raise CalibrationError(f"{where}: only {len(finite)} valid points (need {MIN_POINTS})")
    return finite.astype(np.float64)


def read_cloud_file(name: str, path: str | Path, units: Units, serial: str = "") -> SensorCloud:
    """A PLY/PCD file of one sensor's points in its own frame, in `units`; a truncated,
    zero-padded or corrupt file is refused by the shared reader (edge.cloud_file)."""
    try:
        points = read_cloud(path, 0.001 if units == "mm" else 1.0)
    except CloudFileError as exc:
        raise CalibrationError(f"sensor {name!r}: {exc}") from None
    return SensorCloud(name, serial, check_cloud(name, points, str(path), units), str(path))


def average_frames(xyz_frames: list[np.ndarray]) -> np.ndarray:
    """Per-pixel mean of organized frames over the frames where the pixel is valid;
    NaN where it is valid in fewer than half of them (flicker, dust)."""
    stack = np.stack([np.asarray(frame, dtype=np.float64) for frame in xyz_frames])
    valid = np.all(np.isfinite(stack), axis=-1)
    count = valid.sum(axis=0)
    total = np.where(valid[..., None], stack, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count[..., None]
    mean[count * 2 < len(xyz_frames)] = np.nan
    return mean


def capture_live(config: Config, names: list[str], frames: int,
                 tick: Callable[[str], None] = lambda _: None) -> dict[str, SensorCloud]:
    """`frames` averaged frames of every named sensor, opened through the driver registry."""
    from edge.stereo.sensor import create_sensor  # stereo sensors deliver their depth cloud

    context = SensorContext()
    clouds = {}
    try:
        for name in names:
            sensor = create_sensor(name, config, context)
            try:
                sensor.open()
                taken, failures = [], 0
                serial = sensor.serial
                while len(taken) < frames:
                    try:
                        frame = sensor.read(_READ_TIMEOUT_S)
                    except SensorError as exc:
                        failures += 1
                        if failures >= _READ_ATTEMPTS:
                            raise CalibrationError(f"sensor {name!r}: no frames: {exc}") from None
                        continue
                    if frame.xyz_m is None:
                        raise CalibrationError(
                            f"sensor {name!r} delivers no 3D points (a stereo pair?): use "
                            f"`edge calibrate stereo` for its cameras")
                    serial = serial or frame.serial
                    taken.append(frame.xyz_m)
                    tick(f"{name}: frame {len(taken)}/{frames}")
            except SensorError as exc:
                raise CalibrationError(f"sensor {name!r}: {exc}") from None
            finally:
                sensor.close()
            points = average_frames(taken).reshape(-1, 3)
            clouds[name] = SensorCloud(name, serial, check_cloud(name, points, "live"), "live")
    finally:
        context.close()
    return clouds
