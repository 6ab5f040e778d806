"""What a calibration is: the values `edge calibrate` measures and the service uses.

Free of file I/O so that the simulator and the stereo pipeline, which only hold
these values, do not depend on how calibration/calfile.py reads and writes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class CalibrationError(Exception):
    """A calibration that cannot be made or used; the message names the file or input and
    what in it is wrong."""


@dataclass(frozen=True)
class SensorCalibration:
    serial: str
    transform: np.ndarray  # 4 x 4, sensor -> world, metres
    fitness: float = 1.0
    rmse_m: float = 0.0
    registered_to: str = ""  # the sensor this one was aligned to ("" for the reference)


@dataclass(frozen=True)
class StereoCalibration:
    """A stereo pair: pinhole intrinsics + OpenCV distortion of both cameras and the
    right camera's pose in the left camera's frame (`right_to_left`, metres)."""

    image_size: tuple[int, int]  # width, height in pixels
    left_matrix: np.ndarray  # 3 x 3
    left_distortion: np.ndarray  # OpenCV (k1, k2, p1, p2, k3)
    right_matrix: np.ndarray
    right_distortion: np.ndarray
    right_to_left: np.ndarray  # 4 x 4
    rms_px: float
    pairs: int
    sensor: str = ""

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.right_to_left[:3, 3]))


@dataclass(frozen=True)
class BoomCalibration:
    """The measured world -> boom base transform (`edge calibrate boom`) and its quality."""

    transform: np.ndarray  # 4 x 4, world -> boom base, metres, rigid
    rmse_m: float
    pairs: int
    residuals_m: tuple[float, ...] = ()
    source: str = ""  # "live" or the pairs file
    date: str = ""


@dataclass(frozen=True)
class Calibration:
    sensors: dict[str, SensorCalibration]
    meta: dict[str, object] = field(default_factory=dict)
    stereo: StereoCalibration | None = None
    boom: BoomCalibration | None = None
