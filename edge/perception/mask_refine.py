"""BEV masks back on the points, refined in 3-D below the top layer and along mask edges.

A top view sees the top of each pixel: the points within `depth_m` of their pixel's
highest point (the top layer) take the pixel's instance. A point deeper in its pixel
(a steep flank, a rock under another's overhang) was never seen by the mask, and the
pixel's instance is that of whatever lies on top. The deep points instead take, the
shallowest first, the instance of the nearest point already placed within the
3 x 3 x 3 cells of `cell_m` around them (the top layer, then the deep points placed
before them, so an instance grows down a flank from its top edge; unlabelled points
count: a flank beside background goes to background); a deep point with none near
keeps its pixel's instance.

Given the instance map, the points of its edge pixels are placed the same way: a pixel
whose 8 neighbours are not all of its own instance (or all background) holds the
boundary between two rocks, or a rock and the ground, at the image's resolution, and a
mask's edge is where a model is least sure. Its points instead take the instance of
the nearest point of the interior pixels' top layer (or of an edge point placed before
them), so the boundary falls between the points, not on a pixel line. An instance
without interior pixels (a mask thinner than 3 pixels) keeps its edge: there is
nothing to grow it from.

A point with fewer than `min_neighbours` other points within `cell_m` is left without
an instance whatever its pixel says: a ToF flying pixel (a return mixed across a depth
edge, hanging in the air between the rock's rim and what lies behind) or a dust
speck lies alone in 3-D, and a mask takes it with its pixel. On the simulator's piles
those made 1.4 % of what the matched boulders' clusters held; two neighbours within
30 mm keep 99.8 % of the boulders' own points. What all three lift (the truth's own
masks at 20 mm pixels, and the shipped model's, mapped back to the points) is in
docs/learned.md.
"""

from __future__ import annotations

import numba
import numpy as np

from edge.perception.cells import cell_index


def refine_labels(points_m: np.ndarray, labels: np.ndarray, pixel_of_point: np.ndarray,
                  top_point: np.ndarray, *, depth_m: float, cell_m: float,
                  instances: np.ndarray | None = None, min_neighbours: int = 0
                  ) -> np.ndarray:
    """Per-point instances (`labels`, -1 none, from each point's pixel) with the points
    deeper than `depth_m` below their pixel's top (none when `depth_m` <= 0) and, given
    `instances` (the H x W instance map `labels` came from, -1 none), the points of its
    edge pixels (`edge_pixels`) relabelled from the nearest placed point, then the
    points with fewer than `min_neighbours` others within `cell_m` set to -1; with none
    of the three, `labels` unchanged. `top_point` is the flat per-pixel index of the
    highest point (`BevImage.top_point`)."""
    if (depth_m <= 0 and instances is None and min_neighbours <= 0) or len(labels) == 0:
        return labels
    points = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
    inside = pixel_of_point >= 0
    depth = np.zeros(len(points))
    tops = np.asarray(top_point).reshape(-1)[pixel_of_point[inside]]
    depth[inside] = points[tops, 2] - points[inside, 2]
    top_layer = ~inside | (depth <= depth_m) if depth_m > 0 else np.ones(len(points), bool)
    if instances is not None:
        on_edge = np.zeros(len(points), dtype=bool)
        on_edge[inside] = edge_pixels(instances).reshape(-1)[pixel_of_point[inside]]
        top_layer &= ~on_edge
    # the kernels run even with nothing to relabel, so the service's warm-up compiles them
    out = _grow_down(points, np.ascontiguousarray(labels, dtype=np.int32), depth,
                     top_layer, float(cell_m))
    if min_neighbours > 0:
        out[~_has_neighbours(points, out >= 0, float(cell_m), int(min_neighbours))] = -1
    return out


def edge_pixels(instances: np.ndarray) -> np.ndarray:
    """H x W: the pixels whose 8 neighbours (inside the image) are not all of their own
    instance (background: -1), less those of an instance without any interior pixel."""
    rows, cols = instances.shape
    padded = np.pad(instances, 1, mode="edge")
    edge = np.zeros((rows, cols), dtype=bool)
    for dr in range(3):
        for dc in range(3):
            edge |= padded[dr:dr + rows, dc:dc + cols] != instances
    interior = instances[~edge & (instances >= 0)]
    grows = np.zeros(int(instances.max(initial=-1)) + 2, dtype=bool)
    grows[interior + 1] = True
    grows[0] = True  # background's edge pixels (beside a rock) are placed too
    return edge & grows[instances + 1]


@numba.njit(cache=True, nogil=True)
def _grow_down(points: np.ndarray, labels: np.ndarray, depth: np.ndarray,
               top_layer: np.ndarray, cell_m: float) -> np.ndarray:  # pragma: no cover
    """The points outside `top_layer` (deep, or on a mask edge), shallowest first, take
    the label of the nearest point already placed (the top layer, then those resolved
    before them) within the 27 cells around them, and are placed themselves; one with
    none keeps its label and is not placed. The cells (`cell_index`) live in a hash
    table with chaining (`head`, `chain`): points join it as they are placed."""
    n = points.shape[0]
    cells, _ = cell_index(points, cell_m)
    size, head, chain = _empty_table(n)
    out = labels.copy()
    for i in range(n):
        if top_layer[i]:
            _join(i, cells, head, chain, size)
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
            _join(i, cells, head, chain, size)
    return out


@numba.njit(cache=True, nogil=True)
def _has_neighbours(points: np.ndarray, asked: np.ndarray, cell_m: float,
                    wanted: int) -> np.ndarray:  # pragma: no cover - compiled
    """Per point: True unless it is `asked` and has fewer than `wanted` other points
    within `cell_m` (all points count, in the 27 cells around its own)."""
    n = points.shape[0]
    cells, _ = cell_index(points, cell_m)
    size, head, chain = _empty_table(n)
    for i in range(n):
        _join(i, cells, head, chain, size)
    limit = cell_m * cell_m
    out = np.ones(n, dtype=np.bool_)
    for i in range(n):
        if asked[i]:
            out[i] = _count_near(points, cells, head, chain, size, i, limit, wanted) >= wanted
    return out


@numba.njit(cache=True, nogil=True)
def _count_near(points: np.ndarray, cells: np.ndarray, head: np.ndarray, chain: np.ndarray,
                size: int, i: int, limit: float, wanted: int) -> int:  # pragma: no cover
    """Other points within sqrt(`limit`) of point `i`, counted up to `wanted`: its own
    cell first (where a point of a surface finds them), then the 26 around it."""
    found = 0
    for step in range(27):
        # step 0 is the own cell (offset 0, 0, 0); the others in any order
        code = 13 if step == 0 else (step - 1 if step <= 13 else step)
        cx = cells[i, 0] + code // 9 - 1
        cy = cells[i, 1] + (code // 3) % 3 - 1
        cz = cells[i, 2] + code % 3 - 1
        j = head[_slot(cx, cy, cz, size)]
        while j >= 0:
            if (j != i and cells[j, 0] == cx and cells[j, 1] == cy and cells[j, 2] == cz
                    and (points[i, 0] - points[j, 0]) ** 2
                    + (points[i, 1] - points[j, 1]) ** 2
                    + (points[i, 2] - points[j, 2]) ** 2 <= limit):
                found += 1
                if found >= wanted:
                    return found
            j = chain[j]
    return found


@numba.njit(cache=True, nogil=True)
def _empty_table(n: int) -> tuple[int, np.ndarray, np.ndarray]:  # pragma: no cover
    """A hash table of cells for up to `n` points, empty: its `size` (a power of two, at
    least 2 n slots, so chains stay short), `head` (each slot's last point joined, -1)
    and `chain` (each point's next in its slot, -1)."""
    size = 1
    while size < 2 * n:
        size *= 2
    return size, np.full(size, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64)


@numba.njit(cache=True, inline="always")
def _join(i: int, cells: np.ndarray, head: np.ndarray, chain: np.ndarray,
          size: int) -> None:  # pragma: no cover - compiled
    """Point `i` joins the table under its cell."""
    h = _slot(cells[i, 0], cells[i, 1], cells[i, 2], size)
    chain[i] = head[h]
    head[h] = i


@numba.njit(cache=True, inline="always")
def _slot(cx: int, cy: int, cz: int, size: int) -> int:  # pragma: no cover - compiled
    return ((cx * 73856093) ^ (cy * 19349663) ^ (cz * 83492791)) & (size - 1)
