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
import numba
import numpy as np

#: the smallest footprint we divide by, so that a degenerate (one-line) rock stays finite
MIN_AREA_M2 = 1e-6
#: cell of the top-view occupancy grid used to drop interior points before the hull
_OUTLINE_CELL_M = 0.02
#: rocks with fewer points go to the hull directly
_OUTLINE_MIN_POINTS = 2000
#: the lowest visible point is this fraction up the sorted z (one stray return does not count)
_LOWEST_FRACTION = 0.01

#: compiled loops (release the GIL, cached on disk); error_model "numpy": IEEE division
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _outline_xy(points_m: np.ndarray) -> np.ndarray:
    """The XY of the points (N x 3) that may be vertices of their convex hull, judged on a
    top-view occupancy grid, as float32 (what OpenCV takes); every point's for a rock under
    `_OUTLINE_MIN_POINTS`.

    A point whose cell has occupied cells strictly left and strictly right of its column in
    both neighbouring rows (or strictly below and above its row in both neighbouring
    columns) lies strictly inside the quadrilateral of four points in those cells, so it is
    no hull vertex; the rest have the same hull as all points, exactly (a cell index is
    monotonic in the coordinate). That drops the interior and most of the rim, and a large
    rock's hull then costs a tenth. The cells are computed in float32, from the float32
    coordinates.
    """
    count = points_m.shape[0]
    xy = np.empty((count, 2), dtype=np.float32)
    for row in range(count):
        xy[row, 0], xy[row, 1] = np.float32(points_m[row, 0]), np.float32(points_m[row, 1])
    if count < _OUTLINE_MIN_POINTS:
        return xy
    low_x, low_y = xy[0, 0], xy[0, 1]
    for row in range(count):  # scalars, not array reductions: kept in registers
        low_x, low_y = min(low_x, xy[row, 0]), min(low_y, xy[row, 1])
    cell_m = np.float32(_OUTLINE_CELL_M)
    column = np.empty(count, dtype=np.int64)
    line = np.empty(count, dtype=np.int64)
    for row in range(count):  # cell + 1: the grid has an empty border
        column[row] = np.int32((xy[row, 0] - low_x) / cell_m) + 1
        line[row] = np.int32((xy[row, 1] - low_y) / cell_m) + 1
    lines, columns = line.max() + 2, column.max() + 2
    occupied = np.zeros((lines, columns), dtype=np.bool_)
    for row in range(count):
        occupied[line[row], column[row]] = True
    # the occupied extent of every line (left, right) and column (bottom, top); empty: none
    left = np.full(lines, columns)
    right = np.full(lines, -1)
    bottom = np.full(columns, lines)
    top = np.full(columns, -1)
    for i in range(lines):  # per cell, not per point: a tenth of the steps
        for j in range(columns):
            if occupied[i, j]:
                left[i], right[i] = min(left[i], j), j
                bottom[j], top[j] = min(bottom[j], i), i
    vertex_cell = np.zeros((lines, columns), dtype=np.bool_)
    for i in range(1, lines - 1):
        for j in range(1, columns - 1):
            if not occupied[i, j]:
                continue
            inside_lines = (left[i - 1] < j < right[i - 1]) and (left[i + 1] < j < right[i + 1])
            inside_columns = (bottom[j - 1] < i < top[j - 1]) and (bottom[j + 1] < i < top[j + 1])
            vertex_cell[i, j] = not (inside_lines or inside_columns)
    kept = 0
    for row in range(count):
        if vertex_cell[line[row], column[row]]:
            xy[kept, 0], xy[kept, 1] = xy[row, 0], xy[row, 1]
            kept += 1
    return xy[:kept]


@_jit
def _z_range(points_m: np.ndarray, rank: int) -> tuple[float, float]:
    """(the rank-th lowest z, 0 the lowest; the highest z) of N x 3 points, N > rank.

    The rank + 1 lowest are kept in a max-heap: one pass, without numpy's copy and
    partition of the strided z column (ten times the time)."""
    size = rank + 1
    heap = -np.sort(-points_m[:size, 2])  # descending: a valid max-heap
    top = heap[0]
    for row in range(size, points_m.shape[0]):
        z = points_m[row, 2]
        top = max(top, z)
        if z >= heap[0]:
            continue
        at = 0  # replace the root by z and sift it down
        while True:
            child = 2 * at + 1
            if child >= size:
                break
            if child + 1 < size and heap[child + 1] > heap[child]:
                child += 1
            if heap[child] <= z:
                break
            heap[at] = heap[child]
            at = child
        heap[at] = z
    return heap[0], top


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
    points = np.ascontiguousarray(points_m, dtype=np.float64)
    hull = cv2.convexHull(_outline_xy(points))
    (_, _), (side_a, side_b), _ = cv2.minAreaRect(hull)
    area = float(cv2.contourArea(hull))
    moments = cv2.moments(hull)
    if moments["m00"] > MIN_AREA_M2:
        centroid_xy = np.array([moments["m10"], moments["m01"]]) / moments["m00"]
    else:
        centroid_xy = points[:, :2].mean(axis=0)
    lowest, top = _z_range(points, int(len(points) * _LOWEST_FRACTION))
    bottom = max(top_z, lowest - hidden_base_m)
    return RockShape(
        length_m=float(max(side_a, side_b)),
        width_m=float(min(side_a, side_b)),
        height_m=max(top - bottom, 0.0),
        footprint_area_m2=max(area, MIN_AREA_M2),
        footprint_centroid_xy_m=np.asarray(centroid_xy, dtype=np.float64),
        top_z_m=top,
    )
