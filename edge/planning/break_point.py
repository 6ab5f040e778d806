"""Where to strike: the centroid of the rock's largest upward-facing flat patch (seed 002).

Striking an inclined face makes the rock or the hammer slip, and the grizzly
only resists vertical blows, so seed 002 keeps the points whose normal points
up, clusters them, and aims at the centroid of the largest cluster. Here the
rock is first reduced to voxels of half the patch radius (seed 002 works on
20 mm voxels): patch sizes then measure area rather than point density (which
varies with range and with how many sensors see a face), and the search stays
cheap for rocks of tens of thousands of points. The normal at the break point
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


@dataclass(frozen=True, slots=True)
class BreakPoint:
    """The chosen break point of one rock."""

    point_m: np.ndarray  # world frame, on the rock's surface
    normal: np.ndarray  # unit, z >= 0
    patch_area_m2: float  # area of the largest upward-facing flat patch (0: none)
    hard: bool  # no flat patch of min_patch_area_m2: aimed at the highest region


@dataclass(frozen=True, slots=True)
class _Voxels:
    centres_m: np.ndarray  # V x 3, mean of the points in each voxel
    normals: np.ndarray  # V x 3 unit, z >= 0
    size_m: float


def _voxelize(points_m: np.ndarray, normals: np.ndarray | None, size_m: float) -> _Voxels:
    """Voxel means of the points and of their (upward-oriented) normals; missing normals
    are estimated from the neighbouring voxels."""
    keys = np.floor(points_m / size_m).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    n_voxels = len(counts)
    centres = (
        np.stack([np.bincount(inverse, points_m[:, axis], n_voxels) for axis in range(3)], axis=1)
        / counts[:, None]
    )
    voxel_normals = np.full((n_voxels, 3), np.nan)
    if normals is not None:
        valid = np.isfinite(normals).all(axis=1)
        oriented = np.where(normals[valid, 2:3] < 0, -normals[valid], normals[valid])
        sums = np.stack(
            [np.bincount(inverse[valid], oriented[:, axis], n_voxels) for axis in range(3)],
            axis=1,
        )
        lengths = np.linalg.norm(sums, axis=1)
        known = lengths > 1e-9
        voxel_normals[known] = sums[known] / lengths[known, None]
    missing = ~np.isfinite(voxel_normals).all(axis=1)
    if missing.any():
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * size_m, max_nn=30))
        estimated = np.asarray(cloud.normals)
        if len(estimated) == n_voxels:
            estimated = np.where(estimated[:, 2:3] < 0, -estimated, estimated)
            voxel_normals[missing] = estimated[missing]
        else:  # too few voxels to estimate: treat as horizontal
            voxel_normals[missing] = (0.0, 0.0, 1.0)
    return _Voxels(centres_m=centres, normals=voxel_normals, size_m=size_m)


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


def _highest_region(voxels: _Voxels, band_m: float, radius_m: float) -> np.ndarray:
    """Indices of the connected voxels within `band_m` below the top that hold the top."""
    z = voxels.centres_m[:, 2]
    near_top = np.flatnonzero(z >= z.max() - band_m)
    labels = _components(voxels.centres_m[near_top], radius_m)
    top_label = labels[int(np.argmax(z[near_top]))]
    return near_top[labels == top_label]


def find_break_point(
    points_m: np.ndarray, normals: np.ndarray | None, config: PlanningConfig
) -> BreakPoint:
    """The break point of one rock from its finite world-frame points (N x 3) and, where
    known, their normals (N x 3, NaN rows unknown; None: estimate them)."""
    if len(points_m) == 0:
        raise ValueError("cannot plan a rock without points")
    voxel_m = config.patch_radius_m / 2
    voxels = _voxelize(points_m, normals, voxel_m)
    voxel_area = voxel_m**2
    upward = np.flatnonzero(voxels.normals[:, 2] >= config.flat_normal_z_min)
    patch_area = 0.0
    patch = np.empty(0, dtype=np.int64)
    if len(upward):
        patch = upward[_largest_component(voxels.centres_m[upward], config.patch_radius_m)]
        patch_area = len(patch) * voxel_area
    hard = len(patch) == 0 or patch_area < config.min_patch_area_m2
    if hard:
        patch = _highest_region(voxels, config.patch_radius_m, config.patch_radius_m)
    patch_centres = voxels.centres_m[patch]
    centre = patch_centres.mean(axis=0)
    # An L- or ring-shaped patch has its centroid off the patch: move onto the nearest voxel.
    xy_distance = np.linalg.norm(patch_centres[:, :2] - centre[:2], axis=1)
    nearest = int(np.argmin(xy_distance))
    anchor = patch_centres[nearest].copy()
    if xy_distance[nearest] <= voxel_m:
        anchor[:2] = centre[:2]
    neighbours = _nearest(voxels.centres_m, anchor, config.normal_neighbors)
    if len(neighbours) >= 3:
        normal, offset, _ = ransac_plane(
            neighbours, config.ransac_distance_m, config.ransac_iterations
        )
    else:
        normal, offset = np.array([0.0, 0.0, 1.0]), -float(anchor[2])
    point = anchor
    if normal[2] >= _MIN_PLANE_NZ:
        point[2] = -(normal[0] * point[0] + normal[1] * point[1] + offset) / normal[2]
    return BreakPoint(point_m=point, normal=normal, patch_area_m2=patch_area, hard=hard)


def _nearest(points_m: np.ndarray, query_m: np.ndarray, count: int) -> np.ndarray:
    """The `count` points nearest `query_m` (all of them when there are fewer)."""
    if len(points_m) <= count:
        return points_m
    distances = np.linalg.norm(points_m - query_m, axis=1)
    return points_m[np.argpartition(distances, count - 1)[:count]]
