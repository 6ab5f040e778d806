"""BEV masks back on the points, refined in 3-D below the top layer.

A top view sees the top of each pixel: the points within `depth_m` of their pixel's
highest point (the top layer) take the pixel's instance. A point deeper in its pixel
(a steep flank, a rock under another's overhang) was never seen by the mask, and the
pixel's instance is that of whatever lies on top. The deep points instead take, the
shallowest first, the instance of the nearest point already placed within the
3 x 3 x 3 cells of `cell_m` around them (the top layer, then the deep points placed
before them, so an instance grows down a flank from its top edge; unlabelled points
count: a flank beside background goes to background); a deep point with none near
keeps its pixel's instance. The ceiling this lifts (the truth's own
masks at 20 mm pixels, mapped back to the points) is in docs/learned.md.
"""

from __future__ import annotations

import numba
import numpy as np

from edge.perception.cells import cell_index


def refine_labels(points_m: np.ndarray, labels: np.ndarray, pixel_of_point: np.ndarray,
                  top_point: np.ndarray, *, depth_m: float, cell_m: float) -> np.ndarray:
    """Per-point instances (`labels`, -1 none, from each point's pixel) with the points
    deeper than `depth_m` below their pixel's top relabelled from the nearest top-layer
    point; `depth_m` <= 0 returns `labels` unchanged. `top_point` is the flat per-pixel
    index of the highest point (`BevImage.top_point`)."""
    if depth_m <= 0 or len(labels) == 0:
        return labels
    points = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
    inside = pixel_of_point >= 0
    depth = np.zeros(len(points))
    tops = np.asarray(top_point).reshape(-1)[pixel_of_point[inside]]
    depth[inside] = points[tops, 2] - points[inside, 2]
    top_layer = ~inside | (depth <= depth_m)
    # the kernel runs even with nothing to relabel, so the service's warm-up compiles it
    return _grow_down(points, np.ascontiguousarray(labels, dtype=np.int32), depth,
                      top_layer, float(cell_m))


@numba.njit(cache=True, nogil=True)
def _grow_down(points: np.ndarray, labels: np.ndarray, depth: np.ndarray,
               top_layer: np.ndarray, cell_m: float) -> np.ndarray:  # pragma: no cover
    """Deep points, shallowest first, take the label of the nearest point already
    placed (the top layer, then the deep points resolved before them) within the 27
    cells around them, and are placed themselves; one with none keeps its label and is
    not placed. The cells (`cell_index`) live in a hash table with chaining (`head`,
    `chain`): points join it as they are placed."""
    n = points.shape[0]
    cells, _ = cell_index(points, cell_m)
    size = 1
    while size < 2 * n:
        size *= 2
    head = np.full(size, -1, dtype=np.int64)
    chain = np.full(n, -1, dtype=np.int64)
    out = labels.copy()
    for i in range(n):
        if top_layer[i]:
            h = _slot(cells[i, 0], cells[i, 1], cells[i, 2], size)
            chain[i] = head[h]
            head[h] = i
    deep = np.flatnonzero(~top_layer)
    deep = deep[np.argsort(depth[deep], kind="mergesort")]
    for i in deep:
        best = np.inf
        found = -1
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    cx, cy, cz = cells[i, 0] + dx, cells[i, 1] + dy, cells[i, 2] + dz
                    j = head[_slot(cx, cy, cz, size)]
                    while j >= 0:
                        if cells[j, 0] == cx and cells[j, 1] == cy and cells[j, 2] == cz:
                            d = ((points[i, 0] - points[j, 0]) ** 2
                                 + (points[i, 1] - points[j, 1]) ** 2
                                 + (points[i, 2] - points[j, 2]) ** 2)
                            if d < best:
                                best = d
                                found = j
                        j = chain[j]
        if found >= 0:
            out[i] = out[found]
            h = _slot(cells[i, 0], cells[i, 1], cells[i, 2], size)
            chain[i] = head[h]
            head[h] = i
    return out


@numba.njit(cache=True, inline="always")
def _slot(cx: int, cy: int, cz: int, size: int) -> int:  # pragma: no cover - compiled
    return ((cx * 73856093) ^ (cy * 19349663) ^ (cz * 83492791)) & (size - 1)
