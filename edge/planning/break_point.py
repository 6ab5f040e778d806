"""Where to strike: the centroid of the rock's largest upward-facing flat patch (seed 002).

Striking an inclined face makes the rock or the hammer slip, and the grizzly
only resists vertical blows, so seed 002 keeps the points whose normal points
up, clusters them, and aims at the centroid of the largest cluster. Here the
rock is first reduced to voxels of half the patch radius (seed 002 works on
20 mm voxels): patch sizes then measure area rather than point density (which
varies with range and with how many sensors see a face), and the search stays
cheap for rocks of tens of thousands of points. A voxel is upward-facing by
its mean normal, which averages out the noise of single-point normals (on a
rough face enough single normals pass the test to chain a sloped region into
a "flat" patch). The normal at the break point
is the RANSAC plane of its nearest voxels (seed 000), which also sets the
break point's height, so the point lies on the rock's surface.

A rock without a flat patch (a pyramid, a ridge) is aimed at its highest
region instead and flagged hard.

Everything after the normals is numpy on the voxel grid (neighbour look-ups in
a dense array over the rock's grid span, connected components by union-find
on those pairs): Open3D calls hold the GIL for their whole duration and would
stall the service's CAN status thread.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from edge.config import PlanningConfig
from edge.planning.ransac import ransac_plane

#: the smallest normal z for which the fitted plane sets the break point's height
_MIN_PLANE_NZ = 0.2
#: flat patches tried, largest first, before a rock counts as hard (bounds the time per rock)
_MAX_PATCH_TRIES = 3
#: voxel grids up to this many cells are indexed densely (a few MB), larger ones by sorting
_DENSE_GRID_CELLS = 4_000_000


@dataclass(frozen=True, slots=True)
class BreakPoint:
    """The chosen break point of one rock."""

    point_m: np.ndarray  # world frame, on the rock's surface
    normal: np.ndarray  # unit, z >= 0
    patch_area_m2: float  # area of the flat patch aimed at (0: none, hard)
    hard: bool  # no flat patch of min_patch_area_m2: aimed at the highest region


def _oriented_normals(
    points_m: np.ndarray, normals: np.ndarray | None, radius_m: float
) -> np.ndarray:
    """Unit normals with z >= 0 (normals may be oriented towards a sensor), zero where
    unknown, as 3 x N (one contiguous row per axis: the steps below work axis by axis).

    The fused cloud leaves normals unknown (NaN) across depth edges, i.e. on a rock's
    outline, where no face can be told anyway: such a point is no evidence of an upward
    face. Only a rock without any known normal (no normals given) gets them estimated, with
    Open3D: that call holds the GIL for its whole duration (tens of ms on 10 000 points),
    and the service, whose segmenter always supplies normals, never makes it.
    """
    if normals is None:
        normals = np.full(points_m.shape, np.nan)
    axes = np.array(normals.T, dtype=np.float64, order="C")
    known = np.isfinite(axes[0] + axes[1] + axes[2])
    if not known.any():
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=30))
        axes = np.where(known, axes, np.asarray(cloud.normals).T)
        known = np.isfinite(axes[0] + axes[1] + axes[2])
    if not known.all():
        axes[:, ~known] = 0.0
    length = np.sqrt(axes[0] * axes[0] + axes[1] * axes[1] + axes[2] * axes[2])
    axes *= np.where(axes[2] < 0, -1.0, 1.0) / np.where(length > 0, length, 1.0)
    return axes


def _voxel_index(axes_m: np.ndarray, size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The voxel (of edge `size_m`) of every point (3 x N coordinates), numbered 0..V-1, and
    the integer grid coordinates of the V voxels (V x 3)."""
    # The grid starts at the lowest point so that a face lying on a grid plane is not split
    # into two layers by rounding.
    keys = [((axis - axis.min()) / size_m).astype(np.int64) for axis in axes_m]
    span = [int(key.max()) + 1 for key in keys]
    flat = (keys[0] * span[1] + keys[1]) * span[2] + keys[2]
    cells = span[0] * span[1] * span[2]
    if cells <= _DENSE_GRID_CELLS:  # counting sort: no O(N log N) unique
        seen = np.zeros(cells, dtype=bool)
        seen[flat] = True
        occupied = np.flatnonzero(seen)
        slot = np.empty(cells, dtype=np.int64)
        slot[occupied] = np.arange(len(occupied))
        voxel = slot[flat]
    else:
        occupied, voxel = np.unique(flat, return_inverse=True)
        voxel = voxel.reshape(-1)
    grid = np.column_stack(np.unravel_index(occupied, span))
    return voxel, grid


def _rows(mask: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The rows of `values` where `mask` is True (np.compress: several times faster than
    boolean indexing of a 2-D array)."""
    return np.compress(mask, values, axis=0)


def _voxel_sums(axes: np.ndarray, voxel: np.ndarray, voxels: int) -> np.ndarray:
    """Per-voxel sums (V x 3) of per-point values given as 3 x N."""
    return np.column_stack([np.bincount(voxel, axis, voxels) for axis in axes])


class _CellLookup:
    """Which of a set of voxels (integer grid coordinates) sits at a coordinate: a dense
    array over the set's span when that is small, else a sorted search. Look-ups are valid
    for a cell within `reach` of the set's box (`near`) plus an offset of up to `reach`."""

    def __init__(self, grid: np.ndarray, reach: int) -> None:
        self._box = grid.min(axis=0) - reach, grid.max(axis=0) + reach
        self._low = self._box[0] - reach
        self._span = self._box[1] + reach - self._low + 1
        codes = self.codes(grid)
        cells = int(np.prod(self._span))
        if cells <= _DENSE_GRID_CELLS:
            self._dense: np.ndarray | None = np.full(cells, -1, dtype=np.int64)
            self._dense[codes] = np.arange(len(grid))
        else:
            self._dense = None
            self._order = np.argsort(codes)
            self._sorted = codes[self._order]

    def near(self, grid: np.ndarray) -> np.ndarray:
        """Which rows of `grid` lie within `reach` of the set's box."""
        return np.all((grid >= self._box[0]) & (grid <= self._box[1]), axis=1)

    def codes(self, grid: np.ndarray) -> np.ndarray:
        """Flat cell numbers of grid coordinates (N x 3, or any shape ending in 3)."""
        shifted = grid - self._low
        return (shifted[..., 0] * self._span[1] + shifted[..., 1]) * self._span[2] + shifted[..., 2]

    def offset_codes(self, offsets: np.ndarray) -> np.ndarray:
        """What adding each grid offset (K x 3) adds to a cell number."""
        return (offsets[:, 0] * self._span[1] + offsets[:, 1]) * self._span[2] + offsets[:, 2]

    def find(self, codes: np.ndarray) -> np.ndarray:
        """Index into the set of the voxel at each cell number, -1 where none."""
        if self._dense is not None:
            return self._dense[codes]
        at = np.minimum(np.searchsorted(self._sorted, codes), len(self._sorted) - 1)
        return np.where(self._sorted[at] == codes, self._order[at], -1)


@functools.cache
def _offsets(reach: int, half: bool) -> np.ndarray:
    """Grid offsets within `reach` in every axis, without (0, 0, 0); with `half`, only one
    of each pair +d/-d (enough for symmetric neighbour pairs)."""
    steps = np.arange(-reach, reach + 1)
    offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
    key = (offsets[:, 0] * (2 * reach + 1) + offsets[:, 1]) * (2 * reach + 1) + offsets[:, 2]
    chosen = offsets[key > 0] if half else offsets[key != 0]
    chosen.flags.writeable = False  # cached: shared by every call
    return chosen


@dataclass(frozen=True, slots=True)
class _FlatVoxels:
    """Upward-facing voxels, and the rim voxels that hold upward points but fail the test."""

    centres_m: np.ndarray  # F x 3, mean of each voxel's upward points
    grid: np.ndarray  # F x 3 integer voxel coordinates
    rim_centres_m: np.ndarray  # R x 3
    rim_grid: np.ndarray  # R x 3


def _flat_voxels(
    axes_m: np.ndarray,
    normals: np.ndarray,
    voxel: np.ndarray,
    grid: np.ndarray,
    normal_z_min: float,
) -> _FlatVoxels:
    """The upward-facing voxels: those whose mean normal is within acos(normal_z_min) of
    vertical (points and normals given as 3 x N). A voxel's centre is the mean of its own
    upward points, so a voxel on the rim of a face sits on the face, not between it and the
    side below."""
    voxels = len(grid)
    mean_normal = _voxel_sums(normals, voxel, voxels)
    squared = np.einsum("ij,ij->i", mean_normal, mean_normal)
    flat = (mean_normal[:, 2] ** 2 >= normal_z_min**2 * squared) & (squared > 0)
    point_up = normals[2] >= normal_z_min
    kept = voxel[point_up]
    counts = np.bincount(kept, minlength=voxels)
    sums = _voxel_sums(np.compress(point_up, axes_m, axis=1), kept, voxels)
    centres = sums / np.maximum(counts, 1)[:, None]
    rim = ~flat & (counts > 0)
    flat &= counts > 0
    return _FlatVoxels(
        _rows(flat, centres), _rows(flat, grid), _rows(rim, centres), _rows(rim, grid)
    )


def _with_rim(patch: np.ndarray, voxels: _FlatVoxels) -> np.ndarray:
    """Centres of the patch's voxels (indices into `voxels`) and of the rim voxels next to
    them. A voxel on a face's edge mixes the face with the side below and fails the
    mean-normal test; without it the patch would shrink by up to one voxel on whichever
    sides the grid happens to cut, and its centroid would shift."""
    own = np.take(voxels.centres_m, patch, axis=0)
    if not len(voxels.rim_grid):
        return own
    lookup = _CellLookup(np.take(voxels.grid, patch, axis=0), reach=1)
    rim = voxels.rim_grid
    near = np.flatnonzero(lookup.near(rim))
    neighbours = lookup.codes(np.take(rim, near, axis=0))[:, None] + lookup.offset_codes(
        _offsets(1, False)
    )
    touching = near[(lookup.find(neighbours) >= 0).any(axis=1)]
    return np.vstack([own, np.take(voxels.rim_centres_m, touching, axis=0)])


def _components(
    centres_m: np.ndarray, grid: np.ndarray, radius_m: float, voxel_m: float
) -> np.ndarray:
    """Connected-component label (0..K-1) per voxel, neighbours with centres within
    `radius_m` (single linkage). Candidate pairs come from the grid (centres lie inside
    their voxels, so a partner is at most ceil(radius / voxel) cells away); the components
    are found by union-find with path halving over all pairs at once."""
    count = len(centres_m)
    if count == 1:
        return np.zeros(1, dtype=np.int64)
    reach = int(np.ceil(radius_m / voxel_m))
    lookup = _CellLookup(grid, reach)
    offsets = lookup.offset_codes(_offsets(reach, half=True))
    partners = lookup.find(lookup.codes(grid)[:, None] + offsets).reshape(-1)
    hits = np.flatnonzero(partners >= 0)
    first, second = hits // len(offsets), partners[hits]
    # column by column: numpy reduces (N, 3) along axis 1 slowly
    squared = sum((np.take(column, first) - np.take(column, second)) ** 2 for column in centres_m.T)
    close = squared <= radius_m**2
    first, second = first[close], second[close]
    parent = np.arange(count)
    while True:
        root_a, root_b = parent[first], parent[second]
        differ = root_a != root_b
        if not differ.any():
            break
        first, second = first[differ], second[differ]
        root_a, root_b = root_a[differ], root_b[differ]
        # A root hooks under a smaller root it touches (any one of them when several do:
        # all are in its component): indices only decrease along parents, so no cycles.
        parent[np.maximum(root_a, root_b)] = np.minimum(root_a, root_b)
        while True:  # compress every path to its root
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    return np.unique(parent, return_inverse=True)[1].reshape(-1)


def _patches_by_size(flat: _FlatVoxels, radius_m: float, voxel_m: float) -> list[np.ndarray]:
    """Indices of the connected groups of flat voxels, largest first (ties: higher first)."""
    labels = _components(flat.centres_m, flat.grid, radius_m, voxel_m)
    sizes = np.bincount(labels)
    heights = np.bincount(labels, flat.centres_m[:, 2]) / sizes
    ranked = np.lexsort((-heights, -sizes))[:_MAX_PATCH_TRIES]
    return [np.flatnonzero(labels == label) for label in ranked]


def _highest_region(
    centres_m: np.ndarray, grid: np.ndarray, band_m: float, radius_m: float, voxel_m: float
) -> np.ndarray:
    """The connected voxels within `band_m` below the top that hold the top."""
    z = centres_m[:, 2]
    near = z >= z.max() - band_m
    near_top, near_grid = _rows(near, centres_m), _rows(near, grid)
    labels = _components(near_top, near_grid, radius_m, voxel_m)
    return near_top[labels == labels[int(np.argmax(near_top[:, 2]))]]


def _aim(
    patch_m: np.ndarray, surface_m: np.ndarray, config: PlanningConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Break point and normal for a patch: its centroid (moved onto the patch when it falls
    off it), raised or lowered onto the RANSAC plane of the nearest `surface_m` voxels."""
    voxel_m = config.patch_radius_m / 2
    centre = patch_m.mean(axis=0)
    # An L- or ring-shaped patch has its centroid off the patch: move onto the nearest voxel.
    xy_distance = np.hypot(patch_m[:, 0] - centre[0], patch_m[:, 1] - centre[1])
    nearest = int(np.argmin(xy_distance))
    point = patch_m[nearest].copy()
    if xy_distance[nearest] <= voxel_m:
        point[:2] = centre[:2]
    neighbours = _nearest(surface_m, point, config.normal_neighbors)
    if len(neighbours) >= 3:
        normal, offset, _ = ransac_plane(
            neighbours, config.ransac_distance_m, config.ransac_iterations
        )
    else:
        normal, offset = np.array([0.0, 0.0, 1.0]), -float(point[2])
    if normal[2] >= _MIN_PLANE_NZ:
        point[2] = -(normal[0] * point[0] + normal[1] * point[1] + offset) / normal[2]
    return point, normal


def find_break_point(
    points_m: np.ndarray, normals: np.ndarray | None, config: PlanningConfig
) -> BreakPoint:
    """The break point of one rock from its finite world-frame points (N x 3) and, where
    known, their normals (N x 3, NaN rows unknown; None: estimate them)."""
    if len(points_m) == 0:
        raise ValueError("cannot plan a rock without points")
    voxel_m = config.patch_radius_m / 2
    unit_normals = _oriented_normals(points_m, normals, config.patch_radius_m)
    axes_m = np.array(points_m.T, dtype=np.float64, order="C")
    voxel, grid = _voxel_index(axes_m, voxel_m)
    flat = _flat_voxels(axes_m, unit_normals, voxel, grid, config.flat_normal_z_min)
    patches = _patches_by_size(flat, config.patch_radius_m, voxel_m) if len(flat.grid) else []
    for patch in patches:
        if len(patch) * voxel_m**2 < config.min_patch_area_m2:
            break
        centres = _with_rim(patch, flat)
        area = len(centres) * voxel_m**2
        point, normal = _aim(centres, centres, config)
        # Noisy normals can chain voxels of a sloped face into a "flat" patch: the plane
        # through the patch tells.
        if normal[2] >= config.flat_normal_z_min:
            return BreakPoint(point_m=point, normal=normal, patch_area_m2=area, hard=False)
    counts = np.bincount(voxel, minlength=len(grid))
    surface = _voxel_sums(axes_m, voxel, len(grid)) / counts[:, None]
    region = _highest_region(surface, grid, config.patch_radius_m, config.patch_radius_m, voxel_m)
    point, normal = _aim(region, surface, config)
    return BreakPoint(point_m=point, normal=normal, patch_area_m2=0.0, hard=True)


def _nearest(points_m: np.ndarray, query_m: np.ndarray, count: int) -> np.ndarray:
    """The `count` points nearest `query_m` (all of them when there are fewer)."""
    if len(points_m) <= count:
        return points_m
    gap = points_m - query_m
    distances = np.einsum("ij,ij->i", gap, gap)
    return np.take(points_m, np.argpartition(distances, count - 1)[:count], axis=0)
