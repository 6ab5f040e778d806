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
"""

from __future__ import annotations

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
    """Unit normals with z >= 0 (normals may be oriented towards a sensor): the given ones,
    estimated with Open3D where unknown."""
    if normals is None:
        normals = np.full(points_m.shape, np.nan)
    missing = ~np.isfinite(normals[:, 0] + normals[:, 1] + normals[:, 2])
    if missing.any():
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=30))
        normals = np.where(missing[:, None], np.asarray(cloud.normals), normals)
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    sign = np.where(normals[:, 2] < 0, -1.0, 1.0) / np.where(length > 0, length, 1.0)
    return normals * sign[:, None]


def _voxel_index(points_m: np.ndarray, size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The voxel (of edge `size_m`) of every point, numbered 0..V-1, and the integer grid
    coordinates of the V voxels (V x 3)."""
    # The grid starts at the lowest point so that a face lying on a grid plane is not split
    # into two layers by rounding; column by column, as numpy reduces (N, 3) along axis 0
    # slowly.
    keys = [((points_m[:, i] - points_m[:, i].min()) / size_m).astype(np.int64) for i in range(3)]
    span = [int(key.max()) + 1 for key in keys]
    flat = (keys[0] * span[1] + keys[1]) * span[2] + keys[2]
    cells = span[0] * span[1] * span[2]
    if cells <= _DENSE_GRID_CELLS:  # counting sort: no O(N log N) unique
        occupied = np.flatnonzero(np.bincount(flat, minlength=cells))
        slot = np.empty(cells, dtype=np.int64)
        slot[occupied] = np.arange(len(occupied))
        voxel = slot[flat]
    else:
        occupied, voxel = np.unique(flat, return_inverse=True)
        voxel = voxel.reshape(-1)
    grid = np.column_stack(np.unravel_index(occupied, span))
    return voxel, grid


def _voxel_sums(values: np.ndarray, voxel: np.ndarray, voxels: int) -> np.ndarray:
    """Per-voxel sums of the rows of `values` (N x 3)."""
    return np.stack([np.bincount(voxel, values[:, i], voxels) for i in range(3)], axis=1)


def _voxel_centres(points_m: np.ndarray, size_m: float) -> np.ndarray:
    """Mean of the points in each occupied voxel of edge `size_m`."""
    voxel, grid = _voxel_index(points_m, size_m)
    counts = np.bincount(voxel, minlength=len(grid))
    return _voxel_sums(points_m, voxel, len(grid)) / counts[:, None]


@dataclass(frozen=True, slots=True)
class _FlatVoxels:
    """Upward-facing voxels, and the rim voxels that hold upward points but fail the test."""

    centres_m: np.ndarray  # F x 3, mean of each voxel's upward points
    grid: np.ndarray  # F x 3 integer voxel coordinates
    rim_centres_m: np.ndarray  # R x 3
    rim_grid: np.ndarray  # R x 3


def _flat_voxels(
    points_m: np.ndarray, normals: np.ndarray, size_m: float, normal_z_min: float
) -> _FlatVoxels:
    """The upward-facing voxels: those whose mean normal is within acos(normal_z_min) of
    vertical. A voxel's centre is the mean of its own upward points, so a voxel on the rim
    of a face sits on the face, not between it and the side below."""
    voxel, grid = _voxel_index(points_m, size_m)
    voxels = len(grid)
    mean_normal = _voxel_sums(normals, voxel, voxels)
    squared = np.einsum("ij,ij->i", mean_normal, mean_normal)
    flat = (mean_normal[:, 2] ** 2 >= normal_z_min**2 * squared) & (squared > 0)
    point_up = normals[:, 2] >= normal_z_min
    kept = voxel[point_up]
    counts = np.bincount(kept, minlength=voxels)
    sums = _voxel_sums(points_m[point_up], kept, voxels)
    centres = sums / np.maximum(counts, 1)[:, None]
    rim = ~flat & (counts > 0)
    flat &= counts > 0
    return _FlatVoxels(centres[flat], grid[flat], centres[rim], grid[rim])


def _with_rim(patch: np.ndarray, voxels: _FlatVoxels) -> np.ndarray:
    """Centres of the patch's voxels (indices into `voxels`) and of the rim voxels next to
    them. A voxel on a face's edge mixes the face with the side below and fails the
    mean-normal test; without it the patch would shrink by up to one voxel on whichever
    sides the grid happens to cut, and its centroid would shift."""
    if not len(voxels.rim_grid):
        return voxels.centres_m[patch]
    codes = _codes(voxels.grid[patch])
    offsets = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])
    neighbours = _codes((voxels.rim_grid[:, None, :] + offsets[None, :, :]).reshape(-1, 3))
    touching = np.isin(neighbours, codes).reshape(len(voxels.rim_grid), -1).any(axis=1)
    return np.vstack([voxels.centres_m[patch], voxels.rim_centres_m[touching]])


def _codes(grid: np.ndarray) -> np.ndarray:
    """One int64 per voxel coordinate triple (coordinates may be -1 at the grid's edge)."""
    shifted = grid + 1
    return (shifted[:, 0] << 42) | (shifted[:, 1] << 21) | shifted[:, 2]


def _components(points_m: np.ndarray, radius_m: float) -> np.ndarray:
    """Connected-component label per point, neighbours within `radius_m` (single linkage)."""
    if len(points_m) == 1:
        return np.zeros(1, dtype=np.int64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
    return np.asarray(cloud.cluster_dbscan(eps=radius_m, min_points=1, print_progress=False))


def _patches_by_size(flat_m: np.ndarray, radius_m: float) -> list[np.ndarray]:
    """Indices of the connected groups of `flat_m`, largest first (ties: higher first)."""
    labels = _components(flat_m, radius_m)
    sizes = np.bincount(labels)
    heights = np.bincount(labels, flat_m[:, 2]) / sizes
    ranked = sorted(range(len(sizes)), key=lambda label: (-sizes[label], -heights[label]))
    return [np.flatnonzero(labels == label) for label in ranked]


def _highest_region(voxels_m: np.ndarray, band_m: float, radius_m: float) -> np.ndarray:
    """The connected voxels within `band_m` below the top that hold the top."""
    z = voxels_m[:, 2]
    near_top = voxels_m[z >= z.max() - band_m]
    labels = _components(near_top, radius_m)
    return near_top[labels == labels[int(np.argmax(near_top[:, 2]))]]


def _aim(
    patch_m: np.ndarray, surface_m: np.ndarray, config: PlanningConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Break point and normal for a patch: its centroid (moved onto the patch when it falls
    off it), raised or lowered onto the RANSAC plane of the nearest `surface_m` voxels."""
    voxel_m = config.patch_radius_m / 2
    centre = patch_m.mean(axis=0)
    # An L- or ring-shaped patch has its centroid off the patch: move onto the nearest voxel.
    xy_distance = np.linalg.norm(patch_m[:, :2] - centre[:2], axis=1)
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
    flat = _flat_voxels(points_m, unit_normals, voxel_m, config.flat_normal_z_min)
    patches = _patches_by_size(flat.centres_m, config.patch_radius_m) if len(flat.grid) else []
    for patch in patches[:_MAX_PATCH_TRIES]:
        if len(patch) * voxel_m**2 < config.min_patch_area_m2:
            break
        centres = _with_rim(patch, flat)
        area = len(centres) * voxel_m**2
        point, normal = _aim(centres, centres, config)
        # Noisy normals can chain voxels of a sloped face into a "flat" patch: the plane
        # through the patch tells.
        if normal[2] >= config.flat_normal_z_min:
            return BreakPoint(point_m=point, normal=normal, patch_area_m2=area, hard=False)
    surface = _voxel_centres(points_m, voxel_m)
    region = _highest_region(surface, config.patch_radius_m, config.patch_radius_m)
    point, normal = _aim(region, surface, config)
    return BreakPoint(point_m=point, normal=normal, patch_area_m2=0.0, hard=True)


def _nearest(points_m: np.ndarray, query_m: np.ndarray, count: int) -> np.ndarray:
    """The `count` points nearest `query_m` (all of them when there are fewer)."""
    if len(points_m) <= count:
        return points_m
    distances = np.linalg.norm(points_m - query_m, axis=1)
    return points_m[np.argpartition(distances, count - 1)[:count]]
