"""Drift check: how well the sensors' world clouds still agree where they overlap.

A knocked camera shows as a growing residual between its world-frame points
and its neighbour's. The residual of a point is its distance to the tangent
plane of its nearest neighbour in the other cloud (point-to-plane), so the
sample spacing of the two clouds does not count as error; only pairs closer
than `radius_m` count as overlap. Both `edge calibrate --check` and the
service's `rockbreaker_registration_rmse_meters` metric use it.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
import open3d as o3d

from edge.model import FrameSet

#: voxel the clouds are thinned to first, then at most this many points each: keeps the
#: service's metric cheap
CHECK_VOXEL_M = 0.02
MAX_POINTS = 20_000
#: a point farther than this from the other cloud is outside the overlap
OVERLAP_RADIUS_M = 0.05
#: fewer overlapping points than this is "no overlap" (a residual of a handful means nothing)
MIN_OVERLAP_POINTS = 50
_NORMAL_NEIGHBOURS = 20


@dataclass(frozen=True)
class PairResidual:
    """Agreement of one sensor pair in the world frame."""

    rmse_m: float
    overlap_points: int
    overlap_fraction: float  # of the smaller cloud's thinned points


def _thinned(points_m: np.ndarray, voxel_m: float) -> o3d.geometry.PointCloud:
    """The finite points' voxel means (as Open3D's voxel_down_sample, in numpy: the
    Open3D call holds the GIL for ~0.15 s per full frame, which stalls the service's
    perception threads while its residual thread runs), at most MAX_POINTS of them."""
    finite = points_m[np.all(np.isfinite(points_m), axis=1)].astype(np.float64)
    if not len(finite):
        return o3d.geometry.PointCloud()
    origin = finite.min(axis=0) - voxel_m / 2
    cell = np.floor((finite - origin) / voxel_m).astype(np.int64)
    span = cell.max(axis=0) + 1
    key = (cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2]
    _, voxel, size = np.unique(key, return_inverse=True, return_counts=True)
    means = np.stack([np.bincount(voxel, weights=finite[:, axis]) for axis in range(3)],
                     axis=1) / size[:, None]
    if len(means) > MAX_POINTS:  # far floor makes many voxels; an even sample suffices
        means = means[::int(np.ceil(len(means) / MAX_POINTS))]
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(means))


def nearest(target_m: np.ndarray, query_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of and squared distance to each query point's nearest target point."""
    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(target_m))
    search.knn_index()
    index, dist2 = search.knn_search(o3d.core.Tensor(query_m), 1)
    return index.numpy()[:, 0].astype(np.int64), dist2.numpy()[:, 0]


def _one_way(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
             radius_m: float) -> np.ndarray:
    """Point-to-plane residuals of `source` points that have a `target` neighbour."""
    source_points = np.asarray(source.points)
    target_points = np.asarray(target.points)
    index, dist2 = nearest(target_points, source_points)
    near = dist2 <= radius_m * radius_m
    offsets = source_points[near] - target_points[index[near]]
    return np.einsum("ij,ij->i", offsets, np.asarray(target.normals)[index[near]])


def pair_residual(points_a_m: np.ndarray, points_b_m: np.ndarray, *,
                  voxel_m: float = CHECK_VOXEL_M,
                  radius_m: float = OVERLAP_RADIUS_M) -> PairResidual | None:
    """Symmetric point-to-plane RMSE of two world-frame clouds; None without overlap."""
    clouds = [_thinned(points_a_m, voxel_m), _thinned(points_b_m, voxel_m)]
    if min(len(cloud.points) for cloud in clouds) < MIN_OVERLAP_POINTS:
        return None
    for cloud in clouds:
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(_NORMAL_NEIGHBOURS))
    residuals = np.concatenate([_one_way(clouds[0], clouds[1], radius_m),
                                _one_way(clouds[1], clouds[0], radius_m)])
    if len(residuals) < MIN_OVERLAP_POINTS:
        return None
    smaller = min(len(cloud.points) for cloud in clouds)
    return PairResidual(
        rmse_m=float(np.sqrt(np.mean(residuals**2))),
        overlap_points=len(residuals),
        overlap_fraction=min(1.0, len(residuals) / 2 / smaller),
    )


def world_points(xyz_m: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Finite points of an organized or flat sensor-frame cloud, in the world frame."""
    flat = np.asarray(xyz_m, dtype=np.float64).reshape(-1, 3)
    flat = flat[np.all(np.isfinite(flat), axis=1)]
    return flat @ transform[:3, :3].T + transform[:3, 3]


def pair_residuals(clouds_world_m: dict[str, np.ndarray]
                   ) -> dict[tuple[str, str], PairResidual | None]:
    """The residual of every sensor pair (None where a pair does not overlap)."""
    return {(a, b): pair_residual(clouds_world_m[a], clouds_world_m[b])
            for a, b in combinations(sorted(clouds_world_m), 2)}


def combined_rmse_m(residuals: dict[tuple[str, str], PairResidual | None]) -> float | None:
    """One figure for all pairs: RMSE over every overlapping point of every pair."""
    found = [r for r in residuals.values() if r is not None]
    if not found:
        return None
    total = sum(r.overlap_points for r in found)
    return float(np.sqrt(sum(r.rmse_m**2 * r.overlap_points for r in found) / total))


def registration_rmse_m(frame_set: FrameSet, transforms: dict[str, np.ndarray]) -> float | None:
    """Residual between the sensors' overlapping world-frame points of one frame set.

    None with fewer than two ToF frames that have a transform, or no overlap.
    """
    return clouds_rmse_m(sensor_clouds(frame_set, transforms), transforms)


def sensor_clouds(frame_set: FrameSet, transforms: dict[str, np.ndarray]
                  ) -> dict[str, np.ndarray]:
    """The sensor-frame points of the frame set's ToF frames that have a transform."""
    return {name: frame.xyz_m for name, frame in frame_set.frames.items()
            if frame.xyz_m is not None and name in transforms}


def clouds_rmse_m(xyz_by_sensor_m: dict[str, np.ndarray],
                  transforms: dict[str, np.ndarray]) -> float | None:
    """`registration_rmse_m` of sensor-frame clouds (what the service's residual worker
    process is sent: the points, not the whole frames)."""
    if len(xyz_by_sensor_m) < 2:
        return None
    return combined_rmse_m(pair_residuals({
        name: world_points(xyz_m, transforms[name]) for name, xyz_m in xyz_by_sensor_m.items()}))
