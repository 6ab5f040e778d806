"""Where to strike: the centroid of the rock's largest upward flat patch (Lampinen & Mattila 2021).

Striking an inclined face makes the rock or the hammer slip, and the grizzly
only resists vertical blows, so Lampinen & Mattila 2021 keep the points whose normal points
up, clusters them, and aims at the centroid of the largest cluster. Here the
rock is first reduced to voxels of half the patch radius (Lampinen & Mattila 2021 work on
20 mm voxels): patch sizes then measure area rather than point density (which
varies with range and with how many sensors see a face), and the search stays
cheap for rocks of tens of thousands of points. A voxel is upward-facing by
its mean normal, which averages out the noise of single-point normals (on a
rough face enough single normals pass the test to chain a sloped region into
a "flat" patch). The normal at the break point
is the RANSAC plane of its nearest voxels (Niu et al. 2019), which also sets the
break point's height, so the point lies on the rock's surface.

A rock without a flat patch (a pyramid, a ridge) is aimed at its highest
region instead and flagged hard.

Everything after the normals runs on the voxel grid in compiled loops
(`patch_kernels`: neighbour look-ups in a dense table over the rock's grid
span, connected components by union-find), which release the GIL; Open3D
calls hold it for their whole duration and would stall the service's CAN
status thread.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from edge.config import PlanningConfig
from edge.planning import patch_kernels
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


def _voxel_faces(
    points_m: np.ndarray,
    normals: np.ndarray | None,
    voxel: np.ndarray,
    voxels: int,
    config: PlanningConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean of each voxel's upward points, upward-facing flag, rim flag) per voxel: see
    `patch_kernels.voxel_faces`.

    The fused cloud leaves normals unknown (NaN) across depth edges, i.e. on a rock's
    outline, where no face can be told anyway: such a point is no evidence of an upward
    face. Only a rock without any known normal (no normals given) gets them estimated, with
    Open3D: that call holds the GIL for its whole duration (tens of ms on 10 000 points),
    and the service, whose segmenter always supplies normals, never makes it.
    """
    z_min = config.flat_normal_z_min
    if normals is not None:
        given = np.ascontiguousarray(normals, dtype=np.float64)
        centres, flat, rim, known = patch_kernels.voxel_faces(
            points_m, given, voxel, voxels, z_min, z_min**2
        )
        if known:
            return centres, flat, rim
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
    cloud.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=config.patch_radius_m, max_nn=30)
    )
    estimated = np.asarray(cloud.normals)
    centres, flat, rim, _ = patch_kernels.voxel_faces(
        points_m, estimated, voxel, voxels, z_min, z_min**2
    )
    return centres, flat, rim


@dataclass(frozen=True, slots=True)
class _Grid:
    """One rock's voxel grid as the kernels look voxels up in it (see `patch_kernels`)."""

    codes: np.ndarray  # V sorted cell codes: voxel v sits at codes[v]
    span: np.ndarray  # cells per axis, margins included
    slot: np.ndarray  # dense code -> voxel table, empty for a sparse grid
    reach: int  # patch connectivity in cells, also the grid's margin
    radius_m: float  # patch connectivity

    def components(self, centres_m: np.ndarray, members: np.ndarray) -> np.ndarray:
        """Connected-component label (0..K-1, by lowest member) per member voxel, neighbours
        with centres within `radius_m` (single linkage)."""
        return patch_kernels.components(
            centres_m, members, self.codes, self.span, self.slot, self.reach, self.radius_m**2
        )

    def touching(self, patch: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """Which `candidates` have a `patch` voxel among their 26 neighbours."""
        return patch_kernels.touching(patch, candidates, self.codes, self.span, self.slot)


def _voxel_means(points_m: np.ndarray, voxel: np.ndarray, voxels: int) -> np.ndarray:
    """The mean of every voxel's points (V x 3). numpy, not a kernel: only a hard rock needs
    it, and a kernel that the start-up warm-up (one flat-topped dome) never runs would
    compile or load on the service's first hard rock instead."""
    counts = np.bincount(voxel, minlength=voxels)
    sums = np.column_stack([np.bincount(voxel, column, voxels) for column in points_m.T])
    return sums / counts[:, None]


def _with_rim(
    patch: np.ndarray, rim: np.ndarray, centres_m: np.ndarray, grid: _Grid
) -> np.ndarray:
    """Centres of the patch's voxels and of the rim voxels next to them (both given as
    voxel numbers). A voxel on a face's edge mixes the face with the side below and fails
    the mean-normal test; without it the patch would shrink by up to one voxel on whichever
    sides the grid happens to cut, and its centroid would shift."""
    own = np.take(centres_m, patch, axis=0)
    if not len(rim):
        return own
    touching = np.compress(grid.touching(patch, rim), rim)
    return np.vstack([own, np.take(centres_m, touching, axis=0)])


def _patches_by_size(centres_m: np.ndarray, flat: np.ndarray, grid: _Grid) -> list[np.ndarray]:
    """The connected groups of the flat voxels (voxel numbers, ascending), as voxel numbers,
    largest first (ties: higher first)."""
    flat_centres = np.take(centres_m, flat, axis=0)
    labels = grid.components(flat_centres, flat)
    sizes = np.bincount(labels)
    heights = np.bincount(labels, flat_centres[:, 2]) / sizes
    ranked = np.lexsort((-heights, -sizes))[:_MAX_PATCH_TRIES]
    return [np.compress(labels == label, flat) for label in ranked]


def _highest_region(surface_m: np.ndarray, grid: _Grid, band_m: float) -> np.ndarray:
    """The connected voxels within `band_m` below the top that hold the top (their mean
    points, from every voxel's mean `surface_m`)."""
    z = surface_m[:, 2]
    near = np.flatnonzero(z >= z.max() - band_m)
    near_top = np.take(surface_m, near, axis=0)
    labels = grid.components(near_top, near)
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
    points = np.ascontiguousarray(points_m, dtype=np.float64)
    # a voxel's centre lies inside it, so a partner is at most `reach` cells away
    reach = int(np.ceil(config.patch_radius_m / voxel_m))
    voxel, codes, span, slot = patch_kernels.voxel_index(points, voxel_m, reach, _DENSE_GRID_CELLS)
    grid = _Grid(codes, span, slot, reach, config.patch_radius_m)
    centres, flat, rim = _voxel_faces(points, normals, voxel, len(codes), config)
    flat_ids, rim_ids = np.flatnonzero(flat), np.flatnonzero(rim)
    patches = _patches_by_size(centres, flat_ids, grid) if len(flat_ids) else []
    for patch in patches:
        if len(patch) * voxel_m**2 < config.min_patch_area_m2:
            break
        patch_m = _with_rim(patch, rim_ids, centres, grid)
        area = len(patch_m) * voxel_m**2
        point, normal = _aim(patch_m, patch_m, config)
        # Noisy normals can chain voxels of a sloped face into a "flat" patch: the plane
        # through the patch tells.
        if normal[2] >= config.flat_normal_z_min:
            return BreakPoint(point_m=point, normal=normal, patch_area_m2=area, hard=False)
    surface = _voxel_means(points, voxel, len(codes))
    region = _highest_region(surface, grid, config.patch_radius_m)
    point, normal = _aim(region, surface, config)
    return BreakPoint(point_m=point, normal=normal, patch_area_m2=0.0, hard=True)


def _nearest(points_m: np.ndarray, query_m: np.ndarray, count: int) -> np.ndarray:
    """The `count` points nearest `query_m` (all of them when there are fewer)."""
    if len(points_m) <= count:
        return points_m
    gap = points_m - query_m
    distances = np.einsum("ij,ij->i", gap, gap)
    return np.take(points_m, np.argpartition(distances, count - 1)[:count], axis=0)
