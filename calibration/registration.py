"""Registration of ToF sensors to one reference sensor: coarse pose, then robust ICP.

Kern et al. 2024 (3.7.1) aligned their two blazes by hand (CloudCompare point picking)
and refined with ICP. Here the coarse step needs no hand: FPFH features and
RANSAC global registration, or a rough mounting pose (config or `--init`).
The fine step is a multi-scale point-to-plane ICP with a Tukey kernel, so
points that only one sensor sees (occluded rock sides, dust) do not pull.
A result below the configured fitness / above the RMSE is refused: a wrong
calibration is worse than none, it sends the boom to the wrong place.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from calibration.calfile import CalibrationError
from edge.config import CalibrationConfig

reg = o3d.pipelines.registration

#: normals are fitted once, on cells of this many finest voxels, over this radius (in
#: finest voxels), and handed to every scale: wide support keeps the range noise (along
#: the rays) from tilting them, and a tilted target normal biases point-to-plane ICP
_NORMAL_CELL_VOXELS = 2.5
_NORMAL_RADIUS_VOXELS = 8.0
_NORMAL_NEIGHBOURS = 30
#: source points per ICP call at most (an even stride): on the benchmark layouts the
#: pose from 40k points is within 0.5 mm of the pose from all, at a third of the time
_ICP_SOURCE_POINTS = 40_000
_FEATURE_RADIUS_VOXELS = 5.0
_MAX_DISTANCE_VOXELS = 2.5
#: voxel of the plausibility checks (normal spread, see-through), whatever the ICP scales
_CHECK_VOXEL_M = 0.04
_MIN_NORMAL_SPREAD = 0.01
_SOR_NEIGHBOURS = 16
_SOR_STD_RATIO = 1.0
_ICP_ITERATIONS = 40
_RANSAC_SEED = 1
_VIEW_CELL_RAD = np.radians(0.5)
_FREE_SPACE_MARGIN_M = 0.05


class RegistrationError(CalibrationError):
    """The sensors could not be registered well enough; the message says what to check."""


@dataclass(frozen=True)
class Alignment:
    """`transform` maps the source sensor's frame into the target's; quality at the
    finest ICP scale (fitness: fraction of source points with a partner)."""

    transform: np.ndarray
    fitness: float
    rmse_m: float
    coarse: str  # "features", "pose" or "init"


class Prepared:
    """One sensor's cloud (sensor frame), thinned to each voxel size from one cleaned base.

    The base is thinned to the finest ICP voxel, cleaned once (Kern et al. 2024's
    statistical outlier removal drops the flying pixels at depth edges) and
    given normals once; coarser scales are voxel averages of the base, normals
    included, so no scale repeats the outlier removal or a KD-tree normal fit.
    """

    def __init__(self, points_m: np.ndarray, finest_voxel_m: float) -> None:
        self.points_m = points_m
        self.finest_voxel_m = finest_voxel_m
        raw = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m.astype(np.float64)))
        base = raw.voxel_down_sample(finest_voxel_m)
        base, _ = base.remove_statistical_outlier(_SOR_NEIGHBOURS, _SOR_STD_RATIO)
        base.normals = o3d.utility.Vector3dVector(_cell_normals(
            np.asarray(base.points), _NORMAL_CELL_VOXELS * finest_voxel_m,
            _NORMAL_RADIUS_VOXELS * finest_voxel_m))
        self._thinned: dict[float, o3d.geometry.PointCloud] = {finest_voxel_m: base}
        self._sparse: dict[float, o3d.geometry.PointCloud] = {}

    def at(self, voxel_m: float) -> o3d.geometry.PointCloud:
        """Voxel-thinned cloud with unit normals facing the sensor (at the origin)."""
        voxel_m = max(voxel_m, self.finest_voxel_m)
        if voxel_m not in self._thinned:
            cloud = self._thinned[self.finest_voxel_m].voxel_down_sample(voxel_m)
            cloud.normalize_normals()
            self._thinned[voxel_m] = cloud
        return self._thinned[voxel_m]

    def sparse(self, voxel_m: float) -> o3d.geometry.PointCloud:
        """`at(voxel_m)` with at most _ICP_SOURCE_POINTS points (an even stride)."""
        if voxel_m not in self._sparse:
            cloud = self.at(voxel_m)
            count = len(cloud.points)
            if count > _ICP_SOURCE_POINTS:
                keep = np.arange(_ICP_SOURCE_POINTS) * count // _ICP_SOURCE_POINTS
                cloud = cloud.select_by_index(keep.tolist())
            self._sparse[voxel_m] = cloud
        return self._sparse[voxel_m]


def _cell_normals(points_m: np.ndarray, cell_m: float, radius_m: float) -> np.ndarray:
    """Per point, the normal fitted at its cell's centroid over `radius_m` (hybrid KD-tree,
    capped neighbours), flipped to face the sensor at the origin.

    Fitting on cell centroids instead of every point costs a fraction and
    averages the range noise before the fit.
    """
    cells = np.floor(points_m / cell_m).astype(np.int64)
    cells -= cells.min(axis=0)
    key = (cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]) * (cells[:, 2].max() + 1) \
        + cells[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    centroids = np.zeros((len(counts), 3))
    for axis in range(3):
        centroids[:, axis] = np.bincount(inverse, points_m[:, axis]) / counts
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centroids))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m,
                                                                max_nn=_NORMAL_NEIGHBOURS))
    normals = np.asarray(cloud.normals)[inverse]
    normals *= np.where(np.einsum("ij,ij->i", normals, points_m) > 0, -1.0, 1.0)[:, None]
    return normals


def coarse_by_features(source: Prepared, target: Prepared, voxel_m: float) -> np.ndarray:
    """Source -> target pose from FPFH feature matches and RANSAC (no prior needed)."""
    source_cloud, target_cloud = source.at(voxel_m), target.at(voxel_m)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=_FEATURE_RADIUS_VOXELS * voxel_m,
                                                  max_nn=100)
    source_fpfh = reg.compute_fpfh_feature(source_cloud, search)
    target_fpfh = reg.compute_fpfh_feature(target_cloud, search)
    distance = 1.5 * voxel_m
    o3d.utility.random.seed(_RANSAC_SEED)
    result = reg.registration_ransac_based_on_feature_matching(
        source_cloud, target_cloud, source_fpfh, target_fpfh, False, distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(100_000, 0.999),
    )
    return np.asarray(result.transformation)


def _icp(source: Prepared, target: Prepared, init: np.ndarray, voxel_m: float
         ) -> reg.RegistrationResult:
    estimation = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=voxel_m))
    return reg.registration_icp(
        source.sparse(voxel_m), target.at(voxel_m), _MAX_DISTANCE_VOXELS * voxel_m, init,
        estimation, reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                               max_iteration=_ICP_ITERATIONS))


def refine(source: Prepared, target: Prepared, init: np.ndarray,
           voxels_m: Sequence[float], coarse: str = "init") -> Alignment:
    """Multi-scale point-to-plane ICP with a Tukey kernel, coarse voxel to fine."""
    transform = np.asarray(init, dtype=float)
    result = None
    for voxel_m in voxels_m:
        result = _icp(source, target, transform, voxel_m)
        transform = np.asarray(result.transformation)
    assert result is not None, "voxels_m must not be empty"
    return Alignment(transform, float(result.fitness), float(result.inlier_rmse), coarse)


def see_through_fraction(source: Prepared, target: Prepared, transform: np.ndarray,
                         voxel_m: float) -> float:
    """Fraction of moved source points the target sensor should have seen but looked past.

    A wrong alignment puts surfaces in the target's free space (between the
    target sensor and what it measured); a right one does not. This tells a
    symmetric grate's mirror answer from the true one, which fitness cannot.
    """
    target_points = np.asarray(target.at(voxel_m).points)
    moved = np.asarray(source.at(voxel_m).points) @ transform[:3, :3].T + transform[:3, 3]

    def cells(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ahead = points[:, 2] > 0
        azimuth = np.arctan2(points[:, 0], points[:, 2])
        elevation = np.arctan2(points[:, 1], points[:, 2])
        index = (np.floor(azimuth / _VIEW_CELL_RAD).astype(np.int64) * 100_000
                 + np.floor(elevation / _VIEW_CELL_RAD).astype(np.int64))
        return np.where(ahead, index, -1), np.linalg.norm(points, axis=1)

    target_cells, target_range = cells(target_points)
    order = np.lexsort((target_range, target_cells))
    unique_cells, first = np.unique(target_cells[order], return_index=True)
    nearest_range = target_range[order][first]
    moved_cells, moved_range = cells(moved)
    slot = np.clip(np.searchsorted(unique_cells, moved_cells), 0, len(unique_cells) - 1)
    seen = (unique_cells[slot] == moved_cells) & (moved_cells >= 0)
    if not np.any(seen):
        return 1.0
    through = moved_range[seen] < nearest_range[slot[seen]] - _FREE_SPACE_MARGIN_M
    return float(np.mean(through))


def mutual_see_through(source: Prepared, target: Prepared, transform: np.ndarray,
                       voxel_m: float) -> float:
    """The larger see-through fraction of the two directions: a wrong alignment can keep
    out of one sensor's free space and still cut deep into the other's."""
    return max(see_through_fraction(source, target, transform, voxel_m),
               see_through_fraction(target, source, np.linalg.inv(transform), voxel_m))


def normal_spread(cloud: Prepared, voxel_m: float) -> float:
    """Smallest eigenvalue of the normals' second moment: ~0 when the view is one plane
    (floor only), so that point-to-plane ICP is free to slide along it."""
    normals = np.asarray(cloud.at(voxel_m).normals)
    if len(normals) == 0:
        return 0.0
    return float(np.linalg.eigvalsh(normals.T @ normals / len(normals))[0])


def register_pair(source: Prepared, target: Prepared, config: CalibrationConfig,
                  guesses: Sequence[tuple[str, np.ndarray]] = ()) -> Alignment:
    """Best alignment of source onto target from the rough guesses, or without any from
    features.

    Every start gets the coarsest ICP scale; the one that leaves the least
    surface in the target's free space (then the highest fitness) is refined
    to the finest scale. Raises RegistrationError below the quality thresholds.
    """
    coarse_voxel = config.icp_voxels_m[0]
    for role, cloud in (("source", source), ("target", target)):
        spread = normal_spread(cloud, _CHECK_VOXEL_M)
        if spread < _MIN_NORMAL_SPREAD:
            raise RegistrationError(
                f"the {role} sensor sees almost only one plane (normal spread {spread:.4f} < "
                f"{_MIN_NORMAL_SPREAD}): an alignment would slide on it; the sensor looks "
                f"elsewhere than the grate or the clouds do not overlap; check its aim")
    starts = list(guesses) or [
        ("features", coarse_by_features(source, target, config.feature_voxel_m))]
    scored = []
    for name, start in starts:
        transform = np.asarray(_icp(source, target, start, coarse_voxel).transformation)
        scored.append((mutual_see_through(source, target, transform, _CHECK_VOXEL_M),
                       name, transform))
    _, name, start = min(scored, key=lambda item: item[0])
    alignment = refine(source, target, start, config.icp_voxels_m[1:] or config.icp_voxels_m,
                       name)
    through = mutual_see_through(source, target, alignment.transform, _CHECK_VOXEL_M)
    problem = ""
    if alignment.fitness < config.min_fitness or alignment.rmse_m > config.max_rmse_m:
        problem = (
            f"best alignment has fitness {alignment.fitness:.3f} (min {config.min_fitness}) "
            f"and RMSE {alignment.rmse_m * 1000:.1f} mm (max {config.max_rmse_m * 1000:.1f} "
            f"mm): check that both sensors see the grate and overlap, that the units are "
            f"right (--units), and that no sensor looks elsewhere")
    elif through > config.max_see_through:
        problem = (
            f"best alignment puts {through:.0%} of one sensor's points where the other sees "
            f"through (max {config.max_see_through:.0%}): probably the mirror image of a "
            f"symmetric scene; give a rough pose (--init FILE, or position_m/look_at_m)")
    if not problem:
        return alignment
    if guesses:  # never swap a given rough pose for a feature match that contradicts it
        problem += " (started from the rough pose: is it right? else try --coarse features)"
    raise RegistrationError(problem)


def register_sensors(clouds_m: dict[str, np.ndarray], config: CalibrationConfig,
                     reference: str, rough: dict[str, np.ndarray] | None = None,
                     progress: Callable[[str], None] | None = None
                     ) -> dict[str, tuple[np.ndarray, Alignment | None, str]]:
    """Every sensor's pose in the reference sensor's frame.

    Each sensor is registered to the reference first, or else chained through an
    already registered sensor it overlaps. `rough` (sensor -> world poses, e.g. the
    config's mounting poses) seeds the coarse step. Returns name -> (sensor ->
    reference transform, its alignment or None for the reference, registered_to).
    """
    if reference not in clouds_m:
        raise RegistrationError(f"reference sensor {reference!r} has no cloud")
    finest_m = min(config.icp_voxels_m)
    prepared = {name: Prepared(points, finest_m) for name, points in clouds_m.items()}
    done: dict[str, tuple[np.ndarray, Alignment | None, str]] = {
        reference: (np.eye(4), None, "")}
    pending = [name for name in clouds_m if name != reference]
    failures: dict[str, str] = {}
    while pending:
        progressed = False
        for name in list(pending):
            for partner in list(done):
                if progress:
                    progress(f"{name} -> {partner}")
                guesses = []
                if rough and name in rough and partner in rough:
                    guesses.append(("pose", np.linalg.inv(rough[partner]) @ rough[name]))
                try:
                    alignment = register_pair(prepared[name], prepared[partner], config, guesses)
                except RegistrationError as exc:
                    failures[name] = f"sensor {name!r} onto {partner!r}: {exc}"
                    continue
                done[name] = (done[partner][0] @ alignment.transform, alignment, partner)
                pending.remove(name)
                progressed = True
                break
        if not progressed:
            raise RegistrationError(failures[pending[0]])
    return done
