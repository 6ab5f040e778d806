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
#: voxel grids up to this many cells are indexed densely (a few MB), larger ones by sorting
_DENSE_GRID_CELLS = 4_000_000


@dataclass(frozen=True, slots=True)
class BreakPoint:
    """The chosen break point of one rock."""

    point_m: np.ndarray  # world frame, on the rock's surface
    normal: np.ndarray  # unit, z >= 0
    patch_area_m2: float  # area of the largest upward-facing flat patch (0: none)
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


def _voxel_index(points_m: np.ndarray, size_m: float) -> tuple[np.ndarray, int]:
    """The voxel (of edge `size_m`) of every point, numbered 0..V-1, and V."""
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
        return slot[flat], len(occupied)
    _, inverse = np.unique(flat, return_inverse=True)
    return inverse.reshape(-1), int(inverse.max()) + 1


def _voxel_sums(values: np.ndarray, voxel: np.ndarray, voxels: int) -> np.ndarray:
    """Per-voxel sums of the rows of `values` (N x 3)."""
    return np.stack([np.bincount(voxel, values[:, i], voxels) for i in range(3)], axis=1)


def _voxel_centres(points_m: np.ndarray, size_m: float) -> np.ndarray:
    """Mean of the points in each occupied voxel of edge `size_m`."""
    voxel, voxels = _voxel_index(points_m, size_m)
    return _voxel_sums(points_m, voxel, voxels) / np.bincount(voxel, minlength=voxels)[:, None]


def _flat_voxels(
    points_m: np.ndarray, normals: np.ndarray, size_m: float, normal_z_min: float
) -> np.ndarray:
    """Centres of the upward-facing voxels: those whose mean normal is within
    acos(normal_z_min) of vertical. A voxel's centre is the mean of its own upward points,
    so a voxel on the rim of a face sits on the face, not between it and the side below."""
    voxel, voxels = _voxel_index(points_m, size_m)
    mean_normal = _voxel_sums(normals, voxel, voxels)
    squared = np.einsum("ij,ij->i", mean_normal, mean_normal)
    flat = (mean_normal[:, 2] ** 2 >= normal_z_min**2 * squared) & (squared > 0)
    point_up = flat[voxel] & (normals[:, 2] >= normal_z_min)
    if not point_up.any():
        return np.empty((0, 3))
    kept = voxel[point_up]
    counts = np.bincount(kept, minlength=voxels)
    centres = _voxel_sums(points_m[point_up], kept, voxels)
    occupied = counts > 0
    return centres[occupied] / counts[occupied, None]


def _components(points_m: np.ndarray, radius_m: float) -> np.ndarray:
    """Connected-component label per point, neighbours within `radius_m` (single linkage)."""
    if len(points_m) == 1:
        return np.zeros(1, dtype=np.int64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
    return np.asarray(cloud.cluster_dbscan(eps=radius_m, min_points=1, print_progress=False))


def _largest_component(points_m: np.ndarray, radius_m: float) -> np.ndarray:
    """Indices of the largest connected group of `points_m` (ties: the higher one)."""
    labels = _components(points_m, radius_m)
    sizes = np.bincount(labels)
    best = np.flatnonzero(sizes == sizes.max())
    if len(best) > 1:
        heights = [points_m[labels == label, 2].mean() for label in best]
        best = best[[int(np.argmax(heights))]]
    return np.flatnonzero(labels == best[0])


def _highest_region(voxels_m: np.ndarray, band_m: float, radius_m: float) -> np.ndarray:
    """The connected voxels within `band_m` below the top that hold the top."""
    z = voxels_m[:, 2]
    near_top = voxels_m[z >= z.max() - band_m]
    labels = _components(near_top, radius_m)
    return near_top[labels == labels[int(np.argmax(near_top[:, 2]))]]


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
    patch = np.empty((0, 3))
    if len(flat):
        patch = flat[_largest_component(flat, config.patch_radius_m)]
    patch_area = len(patch) * voxel_m**2
    hard = patch_area == 0 or patch_area < config.min_patch_area_m2
    if hard:
        surface = _voxel_centres(points_m, voxel_m)
        patch = _highest_region(surface, config.patch_radius_m, config.patch_radius_m)
    else:
        surface = patch
    centre = patch.mean(axis=0)
    # An L- or ring-shaped patch has its centroid off the patch: move onto the nearest voxel.
    xy_distance = np.linalg.norm(patch[:, :2] - centre[:2], axis=1)
    nearest = int(np.argmin(xy_distance))
    point = patch[nearest].copy()
    if xy_distance[nearest] <= voxel_m:
        point[:2] = centre[:2]
    neighbours = _nearest(surface, point, config.normal_neighbors)
    if len(neighbours) >= 3:
        normal, offset, _ = ransac_plane(
            neighbours, config.ransac_distance_m, config.ransac_iterations
        )
    else:
        normal, offset = np.array([0.0, 0.0, 1.0]), -float(point[2])
    if normal[2] >= _MIN_PLANE_NZ:
        point[2] = -(normal[0] * point[0] + normal[1] * point[1] + offset) / normal[2]
    return BreakPoint(point_m=point, normal=normal, patch_area_m2=patch_area, hard=hard)


def _nearest(points_m: np.ndarray, query_m: np.ndarray, count: int) -> np.ndarray:
    """The `count` points nearest `query_m` (all of them when there are fewer)."""
    if len(points_m) <= count:
        return points_m
    distances = np.linalg.norm(points_m - query_m, axis=1)
    return points_m[np.argpartition(distances, count - 1)[:count]]
