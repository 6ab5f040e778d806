"""Rectification of a stereo pair from its calibration (the calibration file's [stereo]).

`cv2.stereoRectify` turns both cameras so that their image rows are epipolar
lines and gives them one camera matrix; `cv2.initUndistortRectifyMap` turns
that and the lens distortion into a pixel map per camera. The maps are made
once per calibration (about 20 ms); rectifying a pair is two `cv2.remap`
calls. `alpha = 0` keeps only pixels valid in both views, so the rectified
images have no black border to match.

The rectified left camera is the stereo sensor's own frame (x right, y down,
z along its optical axis): depth and clouds are expressed in it, and its
sensor -> world transform in the calibration file places them in the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.model import StereoCalibration


@dataclass(frozen=True)
class RectifiedGeometry:
    """The rectified pair: one focal length and principal point, a baseline."""

    width: int
    height: int
    focal_px: float
    cx: float
    cy: float
    baseline_m: float
    left_rotation: np.ndarray  # R1: raw left camera -> rectified left camera

    def disparity_px(self, depth_m: float) -> float:
        return self.focal_px * self.baseline_m / depth_m


class Rectifier:
    """Maps of one calibration; `rectify` makes an 8-bit grey rectified pair."""

    def __init__(self, calibration: StereoCalibration) -> None:
        width, height = calibration.image_size
        left_to_right = np.linalg.inv(np.asarray(calibration.right_to_left, dtype=np.float64))
        rotation, translation = left_to_right[:3, :3], left_to_right[:3, 3]
        r1, r2, p1, p2, _q, _roi1, _roi2 = cv2.stereoRectify(
            calibration.left_matrix, calibration.left_distortion,
            calibration.right_matrix, calibration.right_distortion, (width, height),
            rotation, translation.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
        self.geometry = RectifiedGeometry(
            width=width, height=height, focal_px=float(p1[0, 0]), cx=float(p1[0, 2]),
            cy=float(p1[1, 2]), baseline_m=float(-p2[0, 3] / p2[0, 0]), left_rotation=r1)
        if not self.geometry.baseline_m > 0:
            raise ValueError("stereo calibration: the right camera is not to the right of "
                             "the left one (baseline along the left camera's +x expected)")
        self._maps = {
            "left": cv2.initUndistortRectifyMap(calibration.left_matrix,
                                                calibration.left_distortion, r1, p1,
                                                (width, height), cv2.CV_16SC2),
            "right": cv2.initUndistortRectifyMap(calibration.right_matrix,
                                                 calibration.right_distortion, r2, p2,
                                                 (width, height), cv2.CV_16SC2),
        }
        self.image_size = (width, height)

    def rectify(self, side: str, image: np.ndarray, *, nearest: bool = False) -> np.ndarray:
        """One raw image (grey or colour, any dtype remap takes) rectified; colour becomes
        grey. `nearest`: no interpolation (labels, truth)."""
        if image.shape[1::-1][:2] != self.image_size:
            raise ValueError(f"stereo {side} image is {image.shape[1]} x {image.shape[0]}, "
                             f"the calibration's is {self.image_size[0]} x {self.image_size[1]}")
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        map1, map2 = self._maps[side]
        return cv2.remap(image, map1, map2,
                         cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT,
                         borderValue=float("nan") if image.dtype.kind == "f" else 0)

    def rectify_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.rectify("left", left), self.rectify("right", right)
