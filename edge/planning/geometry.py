"""What a rock presents to the grate: footprint, height and horizontal centre.

The sensors look down, so the underside of a rock is hidden. The horizontal
shape is therefore measured from the top view (the minimum-area rectangle and
the convex hull of the points in XY). The vertical size is the highest point
minus the rock's bottom, and the bottom is estimated: a rock rests on the bars
or on other rocks, and the lowest part of its flank is hidden by whatever
supports it, so its bottom lies about `hidden_base_m` below its lowest visible
point, and never below the bar tops. (Measuring from the bar tops alone would
count the rocks beneath a stacked one into its height.)
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: the smallest footprint we divide by, so that a degenerate (one-line) rock stays finite
MIN_AREA_M2 = 1e-6
#: cell of the top-view occupancy grid used to drop interior points before the hull
_OUTLINE_CELL_M = 0.02
#: rocks with fewer points go to the hull directly
_OUTLINE_MIN_POINTS = 2000
#: the lowest visible point is this fraction up the sorted z (one stray return does not count)
_LOWEST_FRACTION = 0.01


def _outline_xy(xy: np.ndarray) -> np.ndarray:
    """The points of `xy` in cells on the rim of the top-view occupancy grid.

    Only points near the rim can be hull vertices, so the hull of these equals the hull of
    all points (up to points hidden in a cell surrounded by occupied cells, i.e. within
    a cell of the rim): a large rock's hull then costs a tenth.
    """
    if len(xy) < _OUTLINE_MIN_POINTS:
        return xy
    x, y = xy[:, 0], xy[:, 1]  # column by column: numpy reduces (N, 2) along axis 0 slowly
    column = ((x - x.min()) / _OUTLINE_CELL_M).astype(np.int32) + 1
    row = ((y - y.min()) / _OUTLINE_CELL_M).astype(np.int32) + 1
    grid = np.zeros((row.max() + 2, column.max() + 2), dtype=bool)
    grid[row, column] = True
    interior = grid[1:-1, 1:-1].copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            interior &= grid[1 + dr : grid.shape[0] - 1 + dr, 1 + dc : grid.shape[1] - 1 + dc]
    return np.compress(~interior[row - 1, column - 1], xy, axis=0)  # faster than xy[mask]


@dataclass(frozen=True, slots=True)
class RockShape:
    """The measured size of one rock, world frame, metres."""

    length_m: float  # longer side of the minimum-area rectangle around the footprint
    width_m: float  # shorter side of that rectangle
    height_m: float  # highest point above the estimated bottom
    footprint_area_m2: float  # area of the convex hull in XY (horizontal cross-section)
    footprint_centroid_xy_m: np.ndarray  # area centroid of that hull
    top_z_m: float  # z of the highest point


def measure_rock(points_m: np.ndarray, top_z: float, hidden_base_m: float) -> RockShape:
    """Measure a rock from its (finite, N x 3) world-frame points; `top_z` is the bar tops."""
    if len(points_m) == 0:
        raise ValueError("cannot measure a rock without points")
    xy = np.ascontiguousarray(points_m[:, :2], dtype=np.float32)
    hull = cv2.convexHull(_outline_xy(xy))
    (_, _), (side_a, side_b), _ = cv2.minAreaRect(hull)
    area = float(cv2.contourArea(hull))
    moments = cv2.moments(hull)
    if moments["m00"] > MIN_AREA_M2:
        centroid_xy = np.array([moments["m10"], moments["m01"]]) / moments["m00"]
    else:
        centroid_xy = points_m[:, :2].mean(axis=0)
    z = points_m[:, 2]
    top = float(z.max())
    rank = int(len(z) * _LOWEST_FRACTION)
    lowest = float(np.partition(z, rank)[rank])
    bottom = max(top_z, lowest - hidden_base_m)
    return RockShape(
        length_m=float(max(side_a, side_b)),
        width_m=float(min(side_a, side_b)),
        height_m=max(top - bottom, 0.0),
        footprint_area_m2=max(area, MIN_AREA_M2),
        footprint_centroid_xy_m=np.asarray(centroid_xy, dtype=np.float64),
        top_z_m=top,
    )
