"""`StereoDepth`: a raw stereo pair in, depth and the organized cloud out.

Depth is metres along the rectified left camera's optical axis (NaN invalid),
z = f b / d for disparity d; the cloud is that camera's frame (x right, y
down, z forward), H x W x 3 float32, so fusion, health and every segmenter
take a stereo frame like a ToF frame (fusion leaves out the band along its depth
edges that a matching window cannot place: `edge_band`).
`with_depth` makes that Frame: `xyz_m` filled, the raw pictures kept in `images`
with the rectified left one beside them (`RECTIFIED_LEFT`, for the image pipeline),
and simulator truth (per raw left pixel) moved to the rectified pixel grid.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numba
import numpy as np

from calibration.model import StereoCalibration
from edge.config import StereoConfig
from edge.model import RECTIFIED_LEFT, Frame
from edge.stereo.plane_sweep import plane_sweep_disparity
from edge.stereo.rectify import Rectifier
from edge.stereo.sgbm import SgbmMatcher


@dataclass(frozen=True)
class DepthResult:
    depth_m: np.ndarray  # H x W float32, NaN invalid
    xyz_m: np.ndarray  # H x W x 3 float32, rectified left camera frame
    left: np.ndarray  # the rectified left picture, dust motes removed (`despeckle`)
    right: np.ndarray


#: a pixel this much brighter than its 3 x 3 median is a dust mote (grey levels)
MOTE_CONTRAST = 25


def despeckle(image: np.ndarray) -> np.ndarray:
    """The picture with dust motes (small bright spots, different in each camera, that
    spoil the match of every window they fall in) replaced by their 3 x 3 median; the
    rest, texture included, untouched."""
    median = cv2.medianBlur(image, 3)
    motes = image.astype(np.int16) > median.astype(np.int16) + MOTE_CONTRAST
    return np.where(motes, median, image)


def edge_band(depth_m: np.ndarray, step_m: float, band_px: int, gap_px: int = 0
              ) -> np.ndarray:
    """The pixels within `band_px` of a depth edge (H x W bool): a 3 x 3 neighbourhood
    whose valid depths spread by more than `step_m` (NaN takes no part), after each
    row's invalid runs of up to `gap_px` pixels between two valid depths take the
    farther of the two (`bridge_row_gaps`), so a step with a gap in it is an edge too.

    A matching window straddling a depth edge takes one side's depth for both, so
    either the nearer surface spreads over the farther one's pixels for up to the
    window's half-width (edge fattening) or the band between them is a smooth ramp:
    in the cloud, a skirt that joins a boulder to the gravel or the neighbour against
    it and rounds the valley between them, which the geometric pipeline's fill and
    seam tests then read as one surface. Without the band the two surfaces are apart
    by more than the fill's search radius (docs/stereo.md has the figures). Where the
    left-right check or the uniqueness test left the pixels between the two surfaces
    without depth (the farther surface's strip the right camera cannot see beside a
    nearer rock, a contact's valley), no 3 x 3 neighbourhood held both depths and the
    step was no edge: the band missed exactly the edges the matching found hardest.
    Fusion leaves the band out of a stereo frame's points (`fusion.crop_frame`); the
    depth, health's valid pixels and registration keep it."""
    if band_px <= 0:
        return np.zeros(depth_m.shape, dtype=bool)
    if gap_px > 0:
        depth_m = bridge_row_gaps(depth_m, gap_px)
    valid = np.isfinite(depth_m)
    box = np.ones((3, 3), np.uint8)
    highest = cv2.dilate(np.where(valid, depth_m, 0.0).astype(np.float32), box)
    lowest = cv2.erode(np.where(valid, depth_m, np.inf).astype(np.float32), box)
    with np.errstate(invalid="ignore"):
        edge = (highest - lowest > step_m) & (highest > 0) & np.isfinite(lowest)
    size = 2 * band_px + 1
    return cv2.dilate(edge.astype(np.uint8), np.ones((size, size), np.uint8)) > 0


def bridge_row_gaps(depth_m: np.ndarray, gap_px: int) -> np.ndarray:
    """`depth_m` with each row's invalid runs of at most `gap_px` pixels that have a
    valid depth on both sides set to the farther (larger) of those two; longer runs
    and runs at a row's ends stay NaN.

    Along the rows because a rectified pair's occlusions lie along them: the pixels
    of the farther surface beside a nearer one that the other camera cannot see. The
    farther depth because the unmatched pixels are the farther surface's (the
    background filling of occlusions, as in Hirschmueller 2008's semi-global matching)."""
    return _bridge_rows(np.ascontiguousarray(depth_m, dtype=np.float32), gap_px)


@numba.njit(cache=True, nogil=True)
def _bridge_rows(depth_m: np.ndarray, gap_px: int) -> np.ndarray:
    """`bridge_row_gaps`, one pass over each row (a tenth of the vectorized version's
    processor time: the service runs it on every stereo frame)."""
    bridged = depth_m.copy()
    height, width = depth_m.shape
    for v in range(height):
        u = 0
        while u < width:
            if not np.isnan(depth_m[v, u]):
                u += 1
                continue
            start = u
            while u < width and np.isnan(depth_m[v, u]):
                u += 1
            if start > 0 and u < width and u - start <= gap_px:
                farther = max(depth_m[v, start - 1], depth_m[v, u])
                for k in range(start, u):
                    bridged[v, k] = farther
    return bridged


class StereoDepth:
    """Rectification maps and the matcher of one calibration, made once."""

    def __init__(self, calibration: StereoCalibration, settings: StereoConfig) -> None:
        self.calibration = calibration
        self.settings = settings
        self.rectifier = Rectifier(calibration)
        self.geometry = self.rectifier.geometry
        self._sgbm = (SgbmMatcher(self.geometry, settings) if settings.method == "sgbm"
                      else None)
        height, width = self.geometry.height, self.geometry.width
        cols, rows = np.meshgrid(np.arange(width, dtype=np.float32),
                                 np.arange(height, dtype=np.float32))
        self._rays = np.stack([(cols - self.geometry.cx) / self.geometry.focal_px,
                               (rows - self.geometry.cy) / self.geometry.focal_px,
                               np.ones_like(cols)], axis=-1)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity of a rectified pair by the configured method."""
        if self._sgbm is not None:
            return self._sgbm.disparity(left, right)
        return plane_sweep_disparity(left, right, self.geometry, self.settings)

    def compute(self, left: np.ndarray, right: np.ndarray) -> DepthResult:
        """Depth and cloud of a raw pair."""
        if left.shape[:2] != right.shape[:2]:
            raise ValueError(f"stereo pair of different sizes: left {left.shape[:2]}, right "
                             f"{right.shape[:2]}")
        rect_left, rect_right = (despeckle(image) for image in
                                 self.rectifier.rectify_pair(left, right))
        disparity = self.disparity(rect_left, rect_right)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = (self.geometry.focal_px * self.geometry.baseline_m / disparity
                     ).astype(np.float32)
        depth[~(depth > 0)] = np.nan
        return DepthResult(depth, self._rays * depth[..., None], rect_left, rect_right)

    def with_depth(self, frame: Frame) -> tuple[Frame, DepthResult]:
        """`frame` (a stereo pair) with `xyz_m` from its pictures."""
        if "left" not in frame.images or "right" not in frame.images:
            raise ValueError(f"{frame.sensor}: frame {frame.seq} has no left/right pictures")
        result = self.compute(frame.images["left"], frame.images["right"])
        truth_ids = truth_depth = None
        if frame.truth_ids is not None:
            truth_ids = self.rectifier.rectify(
                "left", np.asarray(frame.truth_ids, dtype=np.float32) + 1.0, nearest=True)
            truth_ids = np.nan_to_num(truth_ids, nan=0.0).astype(np.int32) - 1
        if frame.truth_depth_m is not None:
            truth_depth = self._truth_depth(np.asarray(frame.truth_depth_m, np.float32))
        return replace(frame, xyz_m=result.xyz_m, truth_ids=truth_ids,
                       truth_depth_m=truth_depth,
                       normal_window_px=self.settings.normal_window_px,
                       images={**frame.images, RECTIFIED_LEFT: result.left}), result

    def _truth_depth(self, raw_depth_m: np.ndarray) -> np.ndarray:
        """The raw left camera's depth on the rectified grid, along the rectified axis.

        Nearest raw pixel; the depth turned by R1 (exact for the simulator's parallel
        rigs, where R1 is the identity, close for small R1)."""
        rotation = self.geometry.left_rotation
        depth = self.rectifier.rectify("left", raw_depth_m, nearest=True)
        if np.allclose(rotation, np.eye(3), atol=1e-9):
            return depth
        raw_rays = self._rays @ rotation  # R1^T: each rectified ray in the raw frame
        return (depth / raw_rays[..., 2]).astype(np.float32)
