"""What a rock presents to the grate: footprint, height and horizontal centre.

The sensors look down, so the underside of a rock is hidden. The horizontal
shape is therefore measured from the top view (the minimum-area rectangle and
the convex hull of the points in XY), and the vertical size as the height of
the highest point above the bar tops, on which the rock rests.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: the smallest footprint we divide by, so that a degenerate (one-line) rock stays finite
MIN_AREA_M2 = 1e-6


@dataclass(frozen=True, slots=True)
class RockShape:
    """The measured size of one rock, world frame, metres."""

    length_m: float  # longer side of the minimum-area rectangle around the footprint
    width_m: float  # shorter side of that rectangle
    height_m: float  # highest point above the grate top
    footprint_area_m2: float  # area of the convex hull in XY (horizontal cross-section)
    footprint_centroid_xy_m: np.ndarray  # area centroid of that hull
    top_z_m: float  # z of the highest point


def measure_rock(points_m: np.ndarray, top_z: float) -> RockShape:
    """Measure a rock from its (finite, N x 3) world-frame points."""
    if len(points_m) == 0:
        raise ValueError("cannot measure a rock without points")
    xy = np.ascontiguousarray(points_m[:, :2], dtype=np.float32)
    hull = cv2.convexHull(xy)
    (_, _), (side_a, side_b), _ = cv2.minAreaRect(hull)
    area = float(cv2.contourArea(hull))
    moments = cv2.moments(hull)
    if moments["m00"] > MIN_AREA_M2:
        centroid_xy = np.array([moments["m10"], moments["m01"]]) / moments["m00"]
    else:
        centroid_xy = points_m[:, :2].mean(axis=0)
    top = float(points_m[:, 2].max())
    return RockShape(
        length_m=float(max(side_a, side_b)),
        width_m=float(min(side_a, side_b)),
        height_m=max(top - top_z, 0.0),
        footprint_area_m2=max(area, MIN_AREA_M2),
        footprint_centroid_xy_m=np.asarray(centroid_xy, dtype=np.float64),
        top_z_m=top,
    )
