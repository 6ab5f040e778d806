"""Compiled loops over one rock's voxel grid for the break point (numba).

As numpy array programs these steps cost a temporary per step and a row per
neighbour offset (62 offsets per voxel for the patch connectivity), and made
the break point most of `make_plan`'s time. As compiled loops each point and
each neighbour is touched once, the GIL is released (the service's CAN status
thread keeps running), and the compiled code is cached on disk (`cache=True`).

Arithmetic is float64 with sums in point order; voxels are numbered by
ascending grid cell, so a cloud's plan is the same on every run.

The grid: a point's cell is (point - lowest point) / voxel size, truncated, per
axis, plus a margin of `pad` empty cells on every side, so that a neighbour up
to `pad` cells away is never out of the grid and its code is the cell's code
plus a fixed offset; a cell's code is (i * span_y + j) * span_z + k. Which
voxel sits at a code comes from a dense table over the span (`slot`, -1 where
empty) when the span is at most `dense_cells` cells, else from a binary search
in the sorted codes (`slot` then empty). Neighbour candidates are gathered
without a branch per cell: most cells around a surface voxel are empty, and a
mispredicted branch per cell cost more than the rest of the search.
"""

from __future__ import annotations

import numba
import numpy as np

from edge.union_find import component_labels, find_root

#: error_model "numpy": float division by zero gives inf or NaN (IEEE), no exception
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def voxel_index(
    points_m: np.ndarray, voxel_m: float, pad: int, dense_cells: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The voxel grid of N x 3 finite points: (voxel of each point, numbered 0..V-1 in
    ascending code; sorted codes (V); span (3, margins included); slot table). The grid
    starts at the lowest point so that a face lying on a grid plane is not split into two
    layers by rounding."""
    count = points_m.shape[0]
    low_x, low_y, low_z = points_m[0, 0], points_m[0, 1], points_m[0, 2]
    high_x, high_y, high_z = low_x, low_y, low_z
    for row in range(count):  # scalars, not arrays: kept in registers (a quarter of the time)
        x, y, z = points_m[row, 0], points_m[row, 1], points_m[row, 2]
        low_x, low_y, low_z = min(low_x, x), min(low_y, y), min(low_z, z)
        high_x, high_y, high_z = max(high_x, x), max(high_y, y), max(high_z, z)
    low = np.array([low_x, low_y, low_z])
    high = np.array([high_x, high_y, high_z])
    # a cell index is monotonic in the coordinate, so the highest point has the highest
    span = np.empty(3, dtype=np.int64)
    for axis in range(3):
        span[axis] = np.int64((high[axis] - low[axis]) / voxel_m) + 1 + 2 * pad
    flat = np.empty(count, dtype=np.int64)
    for row in range(count):
        i = np.int64((points_m[row, 0] - low_x) / voxel_m) + pad
        j = np.int64((points_m[row, 1] - low_y) / voxel_m) + pad
        k = np.int64((points_m[row, 2] - low_z) / voxel_m) + pad
        flat[row] = (i * span[1] + j) * span[2] + k
    cells = span[0] * span[1] * span[2]
    if cells > dense_cells:
        codes = np.unique(flat)
        return np.searchsorted(codes, flat), codes, span, np.empty(0, dtype=np.int32)
    slot = np.full(cells, -1, dtype=np.int32)
    seen = np.empty(count, dtype=np.int64)
    voxels = 0
    for row in range(count):
        if slot[flat[row]] < 0:
            slot[flat[row]] = 0
            seen[voxels] = flat[row]
            voxels += 1
    codes = np.sort(seen[:voxels])
    for index in range(voxels):
        slot[codes[index]] = index
    voxel = np.empty(count, dtype=np.int64)
    for row in range(count):
        voxel[row] = slot[flat[row]]
    return voxel, codes, span, slot


@_jit
def _voxel_at(code: int, slot: np.ndarray, codes: np.ndarray) -> int:
    """The voxel at a cell code, -1 where none."""
    if slot.size:
        return slot[code]
    at = np.searchsorted(codes, code)
    if at < len(codes) and codes[at] == code:
        return at
    return -1


@_jit
def _offset_codes(span: np.ndarray, reach: int, half: bool) -> np.ndarray:
    """What a step of up to `reach` cells per axis (not none) adds to a code; with `half`,
    only the steps that increase it (one of each pair +d/-d: enough for symmetric pairs)."""
    steps = np.empty((2 * reach + 1) ** 3, dtype=np.int64)
    count = 0
    for dx in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            for dz in range(-reach, reach + 1):
                step = (dx * span[1] + dy) * span[2] + dz
                if step > 0 or (step < 0 and not half):
                    steps[count] = step
                    count += 1
    return steps[:count]


@_jit
def voxel_faces(
    points_m: np.ndarray,
    normals: np.ndarray,
    voxel: np.ndarray,
    voxels: int,
    normal_z_min: float,
    normal_z_min_sq: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(mean of each voxel's upward points (V x 3), upward-facing flag, rim flag, how many
    normals were known) per voxel.

    Normals (N x 3) are made unit with z >= 0 (they may be oriented towards a sensor); an
    unknown one (any NaN) is no evidence of an upward face. A voxel is upward-facing when
    its summed unit normal is within acos(normal_z_min) of vertical; a rim voxel holds
    upward points but fails that test."""
    normal_sum = np.zeros((voxels, 3))
    up_sum = np.zeros((voxels, 3))
    up_count = np.zeros(voxels, dtype=np.int64)
    known = 0
    for row in range(points_m.shape[0]):
        x, y, z = normals[row, 0], normals[row, 1], normals[row, 2]
        if not np.isfinite(x + y + z):
            continue
        known += 1
        length = np.sqrt(x * x + y * y + z * z)
        factor = (-1.0 if z < 0 else 1.0) / (length if length > 0 else 1.0)
        at = voxel[row]
        normal_sum[at, 0] += x * factor
        normal_sum[at, 1] += y * factor
        normal_sum[at, 2] += z * factor
        if z * factor >= normal_z_min:
            up_count[at] += 1
            for axis in range(3):
                up_sum[at, axis] += points_m[row, axis]
    centres = np.empty((voxels, 3))
    flat = np.zeros(voxels, dtype=np.bool_)
    rim = np.zeros(voxels, dtype=np.bool_)
    for at in range(voxels):
        nx, ny, nz = normal_sum[at, 0], normal_sum[at, 1], normal_sum[at, 2]
        squared = (nx * nx + nz * nz) + ny * ny  # the order numpy's einsum sums 3 terms in
        upward = nz * nz >= normal_z_min_sq * squared and squared > 0
        divisor = max(up_count[at], 1)
        for axis in range(3):
            centres[at, axis] = up_sum[at, axis] / divisor
        if up_count[at] > 0:
            flat[at] = upward
            rim[at] = not upward
    return centres, flat, rim, known


@_jit
def components(
    centres_m: np.ndarray,
    members: np.ndarray,
    codes: np.ndarray,
    span: np.ndarray,
    slot: np.ndarray,
    reach: int,
    radius_sq: float,
) -> np.ndarray:
    """Single-linkage component label per member voxel (`members`: F voxel numbers,
    ascending; `centres_m`: F x 3), neighbours with centres within sqrt(radius_sq).

    Partners are looked up in the cells within `reach` (<= the grid's margin; centres lie
    inside their voxels); each pair is visited once, from its lower-coded voxel. Labels
    number the components by their lowest member, 0 first."""
    count = len(members)
    member_of = np.full(len(codes), -1, dtype=np.int64)
    for index in range(count):
        member_of[members[index]] = index
    steps = _offset_codes(span, reach, True)
    found = np.empty(len(steps), dtype=np.int64)
    parent = np.arange(count)
    for first in range(count):
        code = codes[members[first]]
        occupied = 0
        for step in steps:  # no branch per cell: most are empty
            at = _voxel_at(code + step, slot, codes)
            found[occupied] = at
            occupied += at >= 0
        root = find_root(parent, first)
        for index in range(occupied):
            second = member_of[found[index]]
            if second < 0:
                continue
            gap_x = centres_m[first, 0] - centres_m[second, 0]
            gap_y = centres_m[first, 1] - centres_m[second, 1]
            gap_z = centres_m[first, 2] - centres_m[second, 2]
            if gap_x * gap_x + gap_y * gap_y + gap_z * gap_z > radius_sq:
                continue
            other = find_root(parent, second)
            if other > root:  # the lower root stays: roots are lowest members
                parent[other] = root
            elif other < root:
                parent[root] = other
                root = other
    return component_labels(parent)


@_jit
def touching(
    patch: np.ndarray, candidates: np.ndarray, codes: np.ndarray, span: np.ndarray,
    slot: np.ndarray
) -> np.ndarray:
    """Which `candidates` (voxel numbers) have a `patch` voxel among their 26 neighbours
    (the grid's margin must be at least one cell)."""
    in_patch = np.zeros(len(codes), dtype=np.bool_)
    for index in range(len(patch)):
        in_patch[patch[index]] = True
    steps = _offset_codes(span, 1, False)
    found = np.zeros(len(candidates), dtype=np.bool_)
    for index in range(len(candidates)):
        code = codes[candidates[index]]
        for step in steps:
            at = _voxel_at(code + step, slot, codes)
            if at >= 0 and in_patch[at]:
                found[index] = True
                break
    return found
