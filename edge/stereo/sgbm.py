"""OpenCV's semi-global block matching (Hirschmüller's SGM) on a rectified pair.

The alternative to the plane sweep, selected with `[stereo] method = "sgbm"`.
The same disparity range (the planes between z_min_m and z_max_m) and the
same window; OpenCV's own left-right check (`disp12MaxDiff` =
`lr_max_diff_px`), uniqueness ratio and speckle filter decide validity.
Smoothness penalties are OpenCV's recommended 8 and 32 x window area.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from edge.config import StereoConfig
from edge.stereo.plane_sweep import disparity_range
from edge.stereo.rectify import RectifiedGeometry

#: OpenCV's SGBM wants a smaller block than a plain window cost: SGM smooths
SGBM_BLOCK_PX = 5


class SgbmMatcher:
    """One configured cv2.StereoSGBM for a rectified geometry."""

    def __init__(self, geometry: RectifiedGeometry, settings: StereoConfig) -> None:
        low, high = disparity_range(geometry, settings)
        count = 16 * math.ceil((high - low + 1) / 16)
        block = SGBM_BLOCK_PX
        self._low = low
        self._matcher = cv2.StereoSGBM_create(
            minDisparity=low, numDisparities=count, blockSize=block,
            P1=8 * block * block, P2=32 * block * block,
            disp12MaxDiff=max(1, round(settings.lr_max_diff_px)),
            uniquenessRatio=max(0, round(100 * settings.uniqueness)),
            speckleWindowSize=100, speckleRange=2, preFilterCap=31,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity (pixels, float32, NaN invalid)."""
        fixed = self._matcher.compute(left, right)
        disparity = fixed.astype(np.float32) / 16.0
        disparity[fixed < self._low * 16] = np.nan
        return disparity
