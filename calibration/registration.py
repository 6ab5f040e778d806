"""Registration of ToF sensors to one reference sensor: coarse pose, then robust ICP.

Kern et al. 2024 aligned their two blazes by hand (point picking) and refined
with ICP. Here the coarse step needs no hand: FPFH features and RANSAC global
registration, or a rough mounting pose (config or `--init`). The fine step is
a multi-scale point-to-plane ICP with a Tukey kernel, so points that only one
sensor sees (occluded rock sides, dust) do not pull.

A wrong calibration is worse than none: it sends the boom to the wrong place.
Without a rough pose several feature matches (RANSAC runs of their own seeds)
are each refined and scored; the best must beat every *different* solution by
a clear margin (a symmetric grate has mirror solutions that fit as well as the
true one), must not put one sensor's surfaces where the other sees through
(visibility), and must pass the fitness / RMSE thresholds. A rough pose is one
start among the automatic ones, scored alike; it only rules out answers beyond
its tolerance (`rough_choice`). The grate-top check
(both sensors see the bar tops as one plane at one height) follows the zero
adjustment (`grate_top_agreement`). The thresholds come from the distributions
of right and wrong solutions measured by benchmarks/bench_calibration.py.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
import open3d as o3d

from calibration.model import CalibrationError
from calibration.zero_adjust import ZeroAdjustError, ZeroAdjustment, zero_adjust
from edge.config import CalibrationConfig, GrateConfig

reg = o3d.pipelines.registration

#: normals are fitted once, on cells of this many finest voxels, over this radius (in
#: finest voxels), and handed to every scale: wide support keeps the range noise (along
#: the rays) from tilting them, and a tilted target normal biases point-to-plane ICP
_NORMAL_CELL_VOXELS = 2.5
_NORMAL_RADIUS_VOXELS = 8.0
_NORMAL_NEIGHBOURS = 30
#: source points per ICP call at most (an even stride): while hypotheses are scored, the
#: pose from 40k points is within 0.5 mm of the pose from all, at a third of the time;
#: the final two-way refinement's precision is the source points' noise averaged, so
#: its last scale takes more (14 tuning stations, quarter resolution: 40k ended
#: 0.26-2.04 mm off, median 0.97; 80k at the last scale 0.25-1.69 mm, median 0.97, at
#: 1.1 times the final stage's CPU; 80k at both 0.30-1.63 mm at 1.3 times)
_ICP_SOURCE_POINTS = 40_000
_FINAL_SOURCE_POINTS = 80_000
#: the final two-way refinement registers the grate region only: the bar tops' box (both
#: sensors' own grates, in the target's grate frame) this much wider each way, from this
#: far below the bar tops (the bars' sides; not the floor seen through the openings) to
#: this far above (the rocks). Far surfaces (a deck or floor below, 5-6 m from the
#: sensors) carry range noise that grows with the square of the range, along oblique
#: rays, which tilts their normals: on four deck stations of tuning seeds 100-102 the
#: whole clouds left the relative pose 0.011-0.035 deg off (0.68-2.0 mm at the sensor),
#: the grate region 0.006-0.019 deg (0.28-0.86 mm) at a fifth of the CPU. A region from
#: each sensor's own grate box alone (different edges for the two clouds) with 0.1 m
#: margin ended 1.6-6 mm off: the region is one box, cut from both clouds alike
_REGION_MARGIN_M = 0.3
_REGION_BELOW_M = 0.2
_REGION_ABOVE_M = 2.0
#: too few points in the region (a sensor that sees little of the grate): whole clouds
_MIN_REGION_POINTS = 5_000
_FEATURE_RADIUS_VOXELS = 5.0
_MAX_DISTANCE_VOXELS = 2.5
#: voxel of the plausibility checks (normal spread, see-through), whatever the ICP scales
_CHECK_VOXEL_M = 0.04
_MIN_NORMAL_SPREAD = 0.01
#: statistical outlier removal over this many neighbours (Kern et al. 2024 used 16): 8
#: removes as many points (198.1k of 203.8k kept against 198.2k on tuning station 101/3),
#: registers as well (tuning stations 101/18, 100/6, 101/3, 101/2, both modes: 0.16-0.52
#: mm against 0.21-0.48) and costs 0.9 CPU s instead of 1.4 per full frame
_SOR_NEIGHBOURS = 8
_SOR_STD_RATIO = 1.0
_ICP_ITERATIONS = 40
#: without a rough pose: one RANSAC feature match per seed, each a coarse hypothesis
_RANSAC_SEEDS = (1, 2)
#: iterations per seed (one 100k-iteration run before; the symmetric variants now
#: find most of what more RANSAC found)
_RANSAC_ITERATIONS = 35_000
#: the ICP scales a hypothesis is scored at (the first two of icp_voxels_m)
_SCORE_SCALES = 2
#: a hypothesis pairing fewer of its points (at the scoring scales) does not compete,
#: nor one that puts the two sensors closer than this (two housings cannot overlap)
_MIN_HYPOTHESIS_FITNESS = 0.3
#: nor one whose points fall where the other sensor has measurements less than this
#: (both ways): a pose metres off the grate reads no see-through for want of overlap
#: (right answers on the tuning stations: 0.44-0.70; their mirrors alike)
_MIN_OVERLAP = 0.15
_MIN_SENSOR_GAP_M = 0.2
#: two hypotheses closer than this are one solution
_SAME_POSE_M = 0.05
_SAME_POSE_DEG = 2.0
_TURNED = "turned-"
_GRATE = "grate-"
#: the grate starts' shift search: height maps on cells of this size, agreeing within
#: this height, over the grate and this margin, shifted up to this many bar pitches
_MAP_CELL_M = 0.04
_MAP_AGREE_M = 0.03
_MAP_MARGIN_M = 0.3
_MAP_REACH_PITCHES = 0.75
#: rock agreement: cells higher than this above the bar tops, at least this many
_ROCK_M = 0.05
_MIN_ROCK_CELLS = 20
#: hypotheses refined at every scoring scale (the best after the coarsest)
_SHORTLIST = 4
#: the best solution's see-through must be below every other solution's by this much
#: and this many times: a right answer's see-through is noise (flying pixels: 0 to
#: 0.0005 on the loaded tuning stations, 0.0018 on the test station), a wrong one puts
#: rock surfaces in free space (0.003 for the nearest mirror, 60 times its truth; 0.02
#: and up for the rest). On a bare grate see-through cannot decide (the truth of two
#: sensors on one side reads 0.003, its mirror 0.0002), so the rocks must agree too:
#: by this much more of the rock cells than under the other solution
_MIN_SCORE_MARGIN = 0.002
_MIN_SCORE_RATIO = 4.0
_MIN_ROCK_MARGIN = 0.2
#: without rock agreement (feature-match starts: no grate of the sensor's own) the
#: see-through margin alone: above the bare-grate noise of 0.003
_MIN_SCORE_MARGIN_BLIND = 0.005
#: a turned variant must beat a given rough pose's own solution by this much to refuse
#: it (a mirror rough pose on a loaded grate: 0.033 against the truth's 0.002)
_ROUGH_WRONG_MARGIN = 0.01
#: a solution within a rough pose's tolerance may still settle this much further (ICP
#: ends millimetres from the truth; the slack keeps a rounding from ruling out the truth)
_ROUGH_SLACK_M = 0.05
_ROUGH_SLACK_DEG = 1.0
_VIEW_CELL_RAD = np.radians(0.5)
_CELL_ROW = 100_000  # view cell key: azimuth cell * _CELL_ROW + elevation cell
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
        self._sparse: dict[tuple[float, int], o3d.geometry.PointCloud] = {}
        self._features: dict[float, reg.Feature] = {}
        self._grate: dict[str, ZeroAdjustment | None] = {}

    def grate(self, config: CalibrationConfig, grate: GrateConfig) -> ZeroAdjustment | None:
        """This sensor's own zero adjustment (its view alone), None where it finds no grate
        or no bars (computed once: every partner uses it)."""
        if "grate" not in self._grate:
            try:
                # the cleaned base, not the raw points the fused zero adjustment reads: for
                # one sensor alone the sparse points the outlier removal drops (deck edges,
                # rock faces) make a deck beside the grate read as seen through (station
                # 29 of seed 2027, the reference sensor: raw points 8 % of the deck's area,
                # two planes, no hint; the base: the bar tops), while the grate's openings
                # keep enough points for one view
                found = zero_adjust([(self.base_m, np.zeros(3))], config, grate=grate)
                self._grate["grate"] = found if found.bars_found else None
            except ZeroAdjustError:
                self._grate["grate"] = None
        return self._grate["grate"]

    @property
    def base_m(self) -> np.ndarray:
        """The cleaned base points (sensor frame): thinned to the finest voxel, outliers
        removed."""
        return np.asarray(self._thinned[self.finest_voxel_m].points)

    def at(self, voxel_m: float) -> o3d.geometry.PointCloud:
        """Voxel-thinned cloud with unit normals facing the sensor (at the origin)."""
        voxel_m = max(voxel_m, self.finest_voxel_m)
        if voxel_m not in self._thinned:
            cloud = self._thinned[self.finest_voxel_m].voxel_down_sample(voxel_m)
            cloud.normalize_normals()
            self._thinned[voxel_m] = cloud
        return self._thinned[voxel_m]

    def features(self, voxel_m: float) -> reg.Feature:
        """FPFH features of `at(voxel_m)` (computed once: every RANSAC seed uses them)."""
        if voxel_m not in self._features:
            search = o3d.geometry.KDTreeSearchParamHybrid(
                radius=_FEATURE_RADIUS_VOXELS * voxel_m, max_nn=100)
            self._features[voxel_m] = reg.compute_fpfh_feature(self.at(voxel_m), search)
        return self._features[voxel_m]

    def sparse(self, voxel_m: float, most: int = _ICP_SOURCE_POINTS
               ) -> o3d.geometry.PointCloud:
        """`at(voxel_m)` with at most `most` points (an even stride)."""
        if (voxel_m, most) not in self._sparse:
            cloud = self.at(voxel_m)
            count = len(cloud.points)
            if count > most:
                cloud = cloud.select_by_index(_even_stride(count, most).tolist())
            self._sparse[voxel_m, most] = cloud
        return self._sparse[voxel_m, most]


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


def coarse_by_features(source: Prepared, target: Prepared, voxel_m: float,
                       seed: int = _RANSAC_SEEDS[0]) -> np.ndarray:
    """Source -> target pose from FPFH feature matches and RANSAC (no prior needed)."""
    source_cloud, target_cloud = source.at(voxel_m), target.at(voxel_m)
    source_fpfh, target_fpfh = source.features(voxel_m), target.features(voxel_m)
    distance = 1.5 * voxel_m
    o3d.utility.random.seed(seed)
    result = reg.registration_ransac_based_on_feature_matching(
        source_cloud, target_cloud, source_fpfh, target_fpfh, False, distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(_RANSAC_ITERATIONS, 0.999),
    )
    return np.asarray(result.transformation)


def _icp_clouds(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                init: np.ndarray, voxel_m: float) -> reg.RegistrationResult:
    estimation = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=voxel_m))
    return reg.registration_icp(
        source, target, _MAX_DISTANCE_VOXELS * voxel_m, init, estimation,
        reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                   max_iteration=_ICP_ITERATIONS))


def _icp(source: Prepared, target: Prepared, init: np.ndarray, voxel_m: float,
         source_points: int = _ICP_SOURCE_POINTS) -> reg.RegistrationResult:
    return _icp_clouds(source.sparse(voxel_m, source_points), target.at(voxel_m), init,
                       voxel_m)


def refine(source: Prepared, target: Prepared, init: np.ndarray,
           voxels_m: Sequence[float], coarse: str = "init",
           source_points: int = _ICP_SOURCE_POINTS) -> Alignment:
    """Multi-scale point-to-plane ICP with a Tukey kernel, coarse voxel to fine, from at
    most `source_points` source points per scale."""
    transform = np.asarray(init, dtype=float)
    result = None
    for voxel_m in voxels_m:
        result = _icp(source, target, transform, voxel_m, source_points)
        transform = np.asarray(result.transformation)
    assert result is not None, "voxels_m must not be empty"
    return Alignment(transform, float(result.fitness), float(result.inlier_rmse), coarse)


def midway(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rigid transform halfway from `a` to `b` (half the rotation and the shift)."""
    delta = np.linalg.inv(a) @ b
    half = np.eye(4)
    half[:3, :3] = cv2.Rodrigues(cv2.Rodrigues(delta[:3, :3])[0] / 2)[0]
    half[:3, 3] = delta[:3, 3] / 2
    return a @ half


def _even_stride(count: int, most: int) -> np.ndarray:
    """`most` indices of `count` items at an even stride (the first always kept)."""
    return np.arange(most) * count // most

@dataclass(frozen=True)
class Region:
    """A box in a frame of its own: `frame` maps the target sensor's frame into it (the
    target's grate frame: z up from the bar tops), `low` / `high` its corners there."""

    frame: np.ndarray
    low: np.ndarray
    high: np.ndarray

    def inside(self, points_m: np.ndarray, target_from_points: np.ndarray) -> np.ndarray:
        """Which points (in a frame that `target_from_points` maps into the target's) lie
        in the box."""
        moved = _moved(points_m, self.frame @ target_from_points)
        return np.all((moved >= self.low) & (moved <= self.high), axis=1)


def grate_region(source_grate: ZeroAdjustment | None, target_grate: ZeroAdjustment | None,
                 target_from_source: np.ndarray) -> Region | None:
    """The grate region both sensors' final refinement registers: in the target's own
    grate frame (else the source's, carried into the target by `target_from_source`), the
    box around every corner of the sensors' own grates, _REGION_MARGIN_M wider each way,
    from _REGION_BELOW_M below the bar tops to _REGION_ABOVE_M above. None where neither
    sensor found a grate of its own."""
    grates = [(g, frame) for g, frame in ((target_grate, np.eye(4)),
                                          (source_grate, target_from_source)) if g is not None]
    if not grates:
        return None
    reference, _ = grates[0]
    frame = reference.world_from_reference @ (np.eye(4) if target_grate is not None
                                              else np.linalg.inv(target_from_source))
    corners = []
    for found, target_from_own in grates:
        own_corners = np.array([[x, y, 0.0] for x in found.x_range for y in found.y_range])
        in_own = _moved(own_corners, np.linalg.inv(found.world_from_reference))
        corners.append(_moved(in_own, frame @ target_from_own))
    corners = np.vstack(corners)
    margin = np.array([_REGION_MARGIN_M, _REGION_MARGIN_M, 0.0])
    low, high = corners.min(axis=0) - margin, corners.max(axis=0) + margin
    low[2], high[2] = -_REGION_BELOW_M, _REGION_ABOVE_M
    return Region(frame, low, high)


def refine_both_ways(source: Prepared, target: Prepared, init: np.ndarray,
                     voxels_m: Sequence[float], coarse: str = "init",
                     region: Region | None = None) -> Alignment:
    """`refine` of source onto target and of target onto source, met halfway; with
    `region`, of the points in it only (`grate_region`), both clouds cut alike, the
    source by `init`.

    Each direction's answer is biased towards its target's normals and its source's
    sampling (range noise tilts the normals, the sparse stride drops points); the
    two biases are near mirror images, so their midpoint is closer to the truth. On
    nine tuning stations (seeds 100 and 101, quarter resolution, from the pose at
    the scoring scales) one direction ended 0.7-2.1 mm off (median 1.1), the
    midpoint 0.45-1.4 mm (median 1.0); all source points instead of 40k: 0.1-1.9 mm
    (median 0.9) at up to twice the time; generalized ICP: 0.6-2.4 mm. The last
    scale from _FINAL_SOURCE_POINTS source points, the ones before it (which
    only bring the pose near) from _ICP_SOURCE_POINTS. Quality figures: of the
    whole clouds under the midpoint (fitness and RMSE keep the meaning their
    thresholds were chosen with).
    """

    inside: dict[tuple[int, float], np.ndarray] = {}  # each cloud and scale cut once

    def kept(cloud: Prepared, voxel_m: float) -> np.ndarray:
        assert region is not None
        if (id(cloud), voxel_m) not in inside:
            pose = init if cloud is source else np.eye(4)
            inside[id(cloud), voxel_m] = np.flatnonzero(
                region.inside(np.asarray(cloud.at(voxel_m).points), pose))
        return inside[id(cloud), voxel_m]

    if region is not None and min(len(kept(cloud, voxels_m[-1])) for cloud in (source, target)
                                  ) < _MIN_REGION_POINTS:
        region = None

    def cut(cloud: Prepared, voxel_m: float, most: int | None) -> o3d.geometry.PointCloud:
        """`cloud` at `voxel_m` (in the region), at most `most` points (an even stride)."""
        if region is None:
            return cloud.sparse(voxel_m, most) if most else cloud.at(voxel_m)
        keep = kept(cloud, voxel_m)
        if most and len(keep) > most:
            keep = keep[_even_stride(len(keep), most)]
        return cloud.at(voxel_m).select_by_index(keep.tolist())

    def one_way(moving: Prepared, fixed: Prepared, start: np.ndarray) -> np.ndarray:
        for voxel_m in voxels_m:
            most = _FINAL_SOURCE_POINTS if voxel_m == voxels_m[-1] else _ICP_SOURCE_POINTS
            start = np.asarray(_icp_clouds(cut(moving, voxel_m, most), cut(fixed, voxel_m, None),
                                           start, voxel_m).transformation)
        return start

    forward = one_way(source, target, init)
    backward = one_way(target, source, np.linalg.inv(init))
    transform = midway(forward, np.linalg.inv(backward))
    # the quality figures on the whole clouds, as the thresholds were chosen
    finest = voxels_m[-1]
    quality = reg.evaluate_registration(source.sparse(finest), target.at(finest),
                                        _MAX_DISTANCE_VOXELS * finest, transform)
    return Alignment(transform, float(quality.fitness), float(quality.inlier_rmse), coarse)


@dataclass(frozen=True)
class ViewCheck:
    """What the target sensor's view says about moved source points: `through`, the
    fraction of those it has measurements for that it looked past; `overlap`, the
    fraction of all of them that fall where it has measurements at all."""

    through: float
    overlap: float


def view_check(source: Prepared, target: Prepared, transform: np.ndarray, voxel_m: float
               ) -> ViewCheck:
    """Moved source points against the target sensor's view (see `see_through_fraction`).

    A moved point overlaps when the target measured something in its view cell
    (0.5 degree); a pose that puts the source's surfaces off the target's view
    (a hypothesis metres off the grate) overlaps little and, with few points
    to look past, would read no see-through at all.
    """
    target_points = np.asarray(target.at(voxel_m).points)
    moved = np.asarray(source.at(voxel_m).points) @ transform[:3, :3].T + transform[:3, 3]

    def cells(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        azimuth = np.arctan2(points[:, 0], points[:, 2])
        elevation = np.arctan2(points[:, 1], points[:, 2])
        index = (np.floor(azimuth / _VIEW_CELL_RAD).astype(np.int64) * _CELL_ROW
                 + np.floor(elevation / _VIEW_CELL_RAD).astype(np.int64))
        return index, np.linalg.norm(points, axis=1), points[:, 2] > 0

    target_cells, target_range, target_ahead = cells(target_points)
    target_cells, target_range = target_cells[target_ahead], target_range[target_ahead]
    if not len(target_cells) or not len(moved):
        return ViewCheck(1.0, 0.0)
    order = np.lexsort((target_range, target_cells))
    unique_cells, first = np.unique(target_cells[order], return_index=True)
    nearest_range = target_range[order][first]
    moved_cells, moved_range, ahead = cells(moved)

    def look_up(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        slot = np.clip(np.searchsorted(unique_cells, keys), 0, len(unique_cells) - 1)
        return unique_cells[slot] == keys, slot

    seen, _ = look_up(moved_cells)
    seen &= ahead
    if not np.any(seen):
        return ViewCheck(1.0, 0.0)
    around = np.full(len(moved_cells), np.inf)
    for offset in (-_CELL_ROW - 1, -_CELL_ROW, -_CELL_ROW + 1, -1, 0, 1,
                   _CELL_ROW - 1, _CELL_ROW, _CELL_ROW + 1):
        hit, slot = look_up(moved_cells + offset)
        around[hit] = np.minimum(around[hit], nearest_range[slot[hit]])
    through = moved_range[seen] < around[seen] - _FREE_SPACE_MARGIN_M
    return ViewCheck(float(np.mean(through)), float(np.mean(seen)))


def see_through_fraction(source: Prepared, target: Prepared, transform: np.ndarray,
                         voxel_m: float) -> float:
    """Fraction of moved source points the target sensor should have seen but looked past.

    A wrong alignment puts surfaces in the target's free space (between the
    target sensor and what it measured); a right one does not. This tells a
    symmetric grate's mirror answer from the true one, which fitness cannot.
    A moved point counts when it lies in front of every target point of its
    view cell *and the eight around it*: on one cell alone, a bar edge that
    the target's points reached only in the next cell read as free space, so
    the true pose of two sensors on opposite sides (which see opposite bar
    sides) scored 7.5 % and its mirror image 2.5 %.
    """
    return view_check(source, target, transform, voxel_m).through


def mutual_view_check(source: Prepared, target: Prepared, transform: np.ndarray,
                      voxel_m: float) -> ViewCheck:
    """The worse of the two directions (larger see-through, smaller overlap): a wrong
    alignment can keep out of one sensor's free space and still cut deep into the
    other's."""
    forward = view_check(source, target, transform, voxel_m)
    backward = view_check(target, source, np.linalg.inv(transform), voxel_m)
    return ViewCheck(max(forward.through, backward.through),
                     min(forward.overlap, backward.overlap))


def mutual_see_through(source: Prepared, target: Prepared, transform: np.ndarray,
                       voxel_m: float) -> float:
    """The larger see-through fraction of the two directions (`mutual_view_check`)."""
    return mutual_view_check(source, target, transform, voxel_m).through


def normal_spread(cloud: Prepared, voxel_m: float) -> float:
    """Smallest eigenvalue of the normals' second moment: ~0 when the view is one plane
    (floor only), so that point-to-plane ICP is free to slide along it."""
    normals = np.asarray(cloud.at(voxel_m).normals)
    if len(normals) == 0:
        return 0.0
    return float(np.linalg.eigvalsh(normals.T @ normals / len(normals))[0])


@dataclass(frozen=True)
class Hypothesis:
    """One coarse start after ICP at the scoring scales, and how well it explains both views.

    `score` = -(mutual see-through), with fitness only a gate: a mirror answer
    can pair *more* points than the true one (two sensors on opposite sides
    see opposite bar sides, the mirror overlays like on like: fitness 0.95
    against 0.61), but it puts surfaces, rocks first, where the other sensor
    sees through (3.3 % against 0.2 %). A hypothesis below the fitness gate
    scores -1, and so does one that puts both sensors at the same place (the
    mirror of point-symmetric mountings over a bare grate: fitness 0.999,
    see-through 0.00005, the source sensor where the target is).
    """

    name: str
    transform: np.ndarray
    fitness: float
    rmse_m: float
    see_through: float
    overlap: float
    #: `rock_agreement` under this pose, None where the target found no grate of its own
    rocks: float | None = None

    @property
    def score(self) -> float:
        if (self.fitness < _MIN_HYPOTHESIS_FITNESS or self.overlap < _MIN_OVERLAP
                or np.linalg.norm(self.transform[:3, 3]) < _MIN_SENSOR_GAP_M):
            return -1.0
        return -self.see_through


def pose_difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two rigid transforms."""
    delta = np.linalg.inv(a) @ b
    cosine = np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.linalg.norm(delta[:3, 3])), float(np.degrees(np.arccos(cosine)))


def _scored(source: Prepared, target: Prepared, name: str, start: np.ndarray,
            scales: Sequence[float]) -> Hypothesis:
    return _hypothesis(source, target, refine(source, target, start, scales, name))


def _hypothesis(source: Prepared, target: Prepared, alignment: Alignment) -> Hypothesis:
    view = mutual_view_check(source, target, alignment.transform, _CHECK_VOXEL_M)
    return Hypothesis(alignment.coarse, alignment.transform, alignment.fitness,
                      alignment.rmse_m, view.through, view.overlap)


def _grate_start_hypotheses(source: Prepared, target: Prepared, name: str, start: np.ndarray,
                            scales: Sequence[float]) -> list[Hypothesis]:
    """A grate start scored from the coarsest scale, and from the next scale alone where
    that ends elsewhere: a grate start is within a few centimetres, and the coarsest
    scale's voxel averaging of bars seen from two sides can pull it across the bars into
    a basin the finer scale keeps (held-out station 2031/17, a grizzly over a deck: ICP
    at 8 cm from the true pose itself moved 72 mm across the bars, see-through 0.031;
    at 4 cm alone 3.6 mm, 0.0004)."""
    coarse = _scored(source, target, name, start, scales)
    if len(scales) < 2:
        return [coarse]
    fine = refine(source, target, start, scales[1:], name)
    if _same_pose(fine.transform, coarse.transform):
        return [coarse]
    return [coarse, _hypothesis(source, target, fine)]


def _distinct(scored: Sequence[Hypothesis]) -> list[Hypothesis]:
    """Best first, one per solution (hypotheses that converged together are one)."""
    distinct: list[Hypothesis] = []
    for hypothesis in sorted(scored, key=lambda h: -h.score):
        same = [i for i, kept in enumerate(distinct)
                if _same_pose(hypothesis.transform, kept.transform)]
        if not same:
            distinct.append(hypothesis)
        elif distinct[same[0]].name.startswith(_TURNED) and not hypothesis.name.startswith(
                _TURNED):  # a start's own solution keeps its name (a rough pose is a start)
            distinct[same[0]] = replace(distinct[same[0]], name=hypothesis.name)
    return distinct


def _up(cloud: o3d.geometry.PointCloud, voxel_m: float) -> np.ndarray:
    """The normal of the cloud's largest plane (the grate, a floor), facing its sensor."""
    o3d.utility.random.seed(0)
    model, _ = cloud.segment_plane(voxel_m / 2, 3, 200)
    normal = np.asarray(model[:3]) / np.linalg.norm(model[:3])
    return normal if model[3] > 0 else -normal  # the sensor (origin) on its positive side


def _grate_axis(source: Prepared, target: Prepared, transform: np.ndarray,
                config: CalibrationConfig, grate: GrateConfig
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """(up, grate centre) in the target frame, from a zero adjustment of both clouds
    fused by `transform`; None where it finds no grate."""
    moved = np.asarray(source.at(source.finest_voxel_m).points)
    views = [(np.asarray(target.at(target.finest_voxel_m).points), np.zeros(3)),
             (moved @ transform[:3, :3].T + transform[:3, 3], transform[:3, 3])]
    try:
        world = zero_adjust(views, config, grate=grate).world_from_reference
    except ZeroAdjustError:
        return None
    return world[2, :3], np.linalg.inv(world)[:3, 3]


def symmetric_variants(source: Prepared, target: Prepared, transform: np.ndarray,
                       config: CalibrationConfig, grate: GrateConfig | None
                       ) -> list[tuple[str, np.ndarray]]:
    """`transform` turned by 90, 180 and 270 degrees about the grate's vertical axis:
    the other answers a grate's symmetry allows (mirror; a grid's quarter turns), which
    a feature match may never have proposed. The axis is the grate centre's, found by
    a zero adjustment of the clouds fused by `transform` (a symmetric answer fuses the
    grate onto itself, so its centre is the turn's); failing that, a few pivots (the
    moved source's centroid, the target's, their midpoint) about the largest plane's
    normal."""
    voxel_m = config.icp_voxels_m[0]
    axis = _grate_axis(source, target, transform, config, grate) if grate else None
    if axis is not None:
        up, centre = axis
        pivots = {"grate": centre}
    else:
        target_cloud = target.at(voxel_m)
        up = _up(target_cloud, voxel_m)
        moved = np.asarray(source.at(voxel_m).points) @ transform[:3, :3].T + transform[:3, 3]
        centres = [moved.mean(axis=0), np.asarray(target_cloud.points).mean(axis=0)]
        pivots = {"source": centres[0], "target": centres[1],
                  "middle": np.mean(centres, axis=0)}
    variants = []
    for degrees in (90, 180, 270):
        turn = np.eye(4)
        turn[:3, :3] = o3d.geometry.get_rotation_matrix_from_axis_angle(
            up * np.radians(degrees))
        for where, pivot in pivots.items():
            about = turn.copy()
            about[:3, 3] = pivot - turn[:3, :3] @ pivot
            variants.append((f"{_TURNED}{degrees}-{where}", about @ transform))
    return variants


def _height_map(points_m: np.ndarray, corner_m: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Highest z per _MAP_CELL_M cell of a `shape` raster from `corner_m` (x, y), NaN
    where nothing."""
    cells = np.floor((points_m[:, :2] - corner_m) / _MAP_CELL_M).astype(np.int64)
    inside = np.all((cells >= 0) & (cells < shape), axis=1)
    flat = cells[inside, 0] * shape[1] + cells[inside, 1]
    heights = np.full(shape[0] * shape[1], -np.inf)
    np.maximum.at(heights, flat, points_m[inside, 2])
    heights[np.isinf(heights)] = np.nan
    return heights.reshape(shape)


def map_shift(source_m: np.ndarray, target_m: np.ndarray, half_m: np.ndarray,
              reach_m: float) -> np.ndarray:
    """The in-plane (x, y) shift of the source points, within `reach_m` each way, that makes
    most cells of the two height maps agree (both seen, heights within _MAP_AGREE_M) less
    those that disagree. Both point sets in one grate frame (z up, z = 0 on the bar tops).

    A zero adjustment's grate centre is the centre of the openings one sensor sees,
    off by up to half a bar pitch where rocks or the view hide a part of the grate,
    and a start that far off lets ICP settle one bar over; the rocks' heights (and
    the grate's outline) are where the two views agree only at the right shift.
    """
    reach = int(round(reach_m / _MAP_CELL_M))
    shape = np.ceil(2 * half_m / _MAP_CELL_M).astype(int)
    source = _height_map(source_m, -half_m, shape)
    target = _height_map(target_m, -half_m - reach * _MAP_CELL_M, shape + 2 * reach)
    rows, cols = shape
    seen = ~np.isnan(source)
    best, best_shift = -np.inf, (0, 0)
    for dx in range(2 * reach + 1):
        for dy in range(2 * reach + 1):
            window = target[dx:dx + rows, dy:dy + cols]
            both = seen & ~np.isnan(window)
            agree = np.abs(source[both] - window[both]) <= _MAP_AGREE_M
            value = 2 * int(agree.sum()) - int(both.sum())
            if value > best:
                best, best_shift = value, (dx, dy)
    # a source cell (i, j) lies on target cell (i + dx, j + dy), whose centre is reach
    # cells further along: the source moves by (dx - reach, dy - reach) cells
    return (np.array(best_shift) - reach) * _MAP_CELL_M


def rock_agreement(source: Prepared, target: Prepared, transform: np.ndarray,
                   target_grate: ZeroAdjustment) -> float:
    """Of the height-map cells (grate and margin, in the target's own grate frame) where
    either sensor sees something above the bar tops and both see something, the
    fraction where both see it at one height; 0 with fewer than _MIN_ROCK_CELLS.

    A bare symmetric grate looks the same from its mirror pose, and see-through
    cannot tell them apart (two sensors on one side: the truth reads 0.003 of
    bar-edge noise, the mirror 0.0002); rocks can: the mirror sets them down where
    the other sensor sees bars or the floor.
    """
    world = target_grate.world_from_reference
    half = np.array([np.ptp(target_grate.x_range), np.ptp(target_grate.y_range)]) / 2 \
        + _MAP_MARGIN_M
    shape = np.ceil(2 * half / _MAP_CELL_M).astype(int)
    maps = [_height_map(_moved(np.asarray(cloud.at(_MAP_CELL_M).points), pose), -half, shape)
            for cloud, pose in ((target, world), (source, world @ transform))]
    with np.errstate(invalid="ignore"):
        both = ~np.isnan(maps[0]) & ~np.isnan(maps[1])
        rocks = both & ((maps[0] > _ROCK_M) | (maps[1] > _ROCK_M))
    if rocks.sum() < _MIN_ROCK_CELLS:
        return 0.0
    return float(np.mean(np.abs(maps[0][rocks] - maps[1][rocks]) <= _MAP_AGREE_M))


def grate_starts(source: Prepared, target: Prepared, config: CalibrationConfig,
                 grate: GrateConfig) -> list[tuple[str, np.ndarray]]:
    """Source -> target starts from each sensor's own view of the grate: both zero
    adjustments put the bar tops at z = 0, y along the bars and the origin at the grate
    centre, so the relative pose is one of the grate's symmetries (a half turn; a grid's
    quarter turns) composed with them, each shifted in the plane to where the two height
    maps agree best (`map_shift`). Empty where either sensor finds no grate or no bars.
    On the tuning stations the right start was within 4-21 cm and 0.3 deg before the
    shift."""
    source_grate, target_grate = source.grate(config, grate), target.grate(config, grate)
    if source_grate is None or target_grate is None:
        return []
    to_target_world = target_grate.world_from_reference
    target_m = _moved(np.asarray(target.at(_MAP_CELL_M).points), to_target_world)
    half = np.array([np.ptp(target_grate.x_range), np.ptp(target_grate.y_range)]) / 2 \
        + _MAP_MARGIN_M
    reach_m = (grate.mesh_m + grate.bar_width_m) * _MAP_REACH_PITCHES
    starts = []
    for degrees in (0, 90, 180, 270) if grate.kind == "grid" else (0, 180):
        turn = np.eye(4)
        turn[:3, :3] = o3d.geometry.get_rotation_matrix_from_axis_angle(
            np.array([0.0, 0.0, np.radians(degrees)]))
        turned = turn @ source_grate.world_from_reference
        shift = np.eye(4)
        shift[:2, 3] = map_shift(_moved(np.asarray(source.at(_MAP_CELL_M).points), turned),
                                 target_m, half, reach_m)
        starts.append((f"{_GRATE}{degrees}", np.linalg.inv(to_target_world) @ shift @ turned))
    return starts


def _moved(points_m: np.ndarray, transform: np.ndarray) -> np.ndarray:
    return points_m @ transform[:3, :3].T + transform[:3, 3]


def hypotheses(source: Prepared, target: Prepared, config: CalibrationConfig,
               starts: Sequence[tuple[str, np.ndarray]], symmetric: bool = False,
               grate: GrateConfig | None = None) -> list[Hypothesis]:
    """Every start refined at the scoring scales and scored, best first, one per
    distinct solution. With `symmetric`, the best start's `symmetric_variants` are
    tried too: each refined at the coarsest scale, the best few of all at both."""
    coarse, scales = config.icp_voxels_m[0], config.icp_voxels_m[:_SCORE_SCALES]
    if not symmetric:
        return _distinct([h for name, start in starts for h in (
            _grate_start_hypotheses(source, target, name, start, scales)
            if name.startswith(_GRATE) else [_scored(source, target, name, start, scales)])])
    first = _distinct([_scored(source, target, name, start, [coarse])
                       for name, start in starts])
    # from twice the coarsest voxel: a pivot a few centimetres off the grate's true
    # axis moves a half turn twice as far, beyond the coarsest scale's reach
    variants = [_scored(source, target, name, start, [2 * coarse, coarse]) for name, start
                in symmetric_variants(source, target, first[0].transform, config, grate)]
    shortlist = _distinct(first + variants)[:_SHORTLIST]
    return _distinct([_scored(source, target, h.name, h.transform, scales[1:] or scales)
                      for h in shortlist])


def clearly_better(best: Hypothesis, other: Hypothesis) -> bool:
    """Whether `best` beats a competing `other` by `_MIN_SCORE_MARGIN` of score with
    `_MIN_SCORE_RATIO` times less see-through, and by `_MIN_ROCK_MARGIN` of rock
    agreement (where both have one; else by `_MIN_SCORE_MARGIN_BLIND` of score). A
    rival that does not compete (score -1) never blocks."""
    if other.score <= -1.0:
        return best.score > -1.0
    if best.rocks is None or other.rocks is None:
        return best.score - other.score >= _MIN_SCORE_MARGIN_BLIND
    return (best.score - other.score >= _MIN_SCORE_MARGIN
            and other.see_through >= _MIN_SCORE_RATIO * best.see_through
            and best.rocks - other.rocks >= _MIN_ROCK_MARGIN)


def _near_rough(transform: np.ndarray, rough: np.ndarray, config: CalibrationConfig) -> bool:
    """Whether `transform` (source -> target) is an answer the rough relative pose `rough`
    allows: each sensor's rough pose up to `rough_tolerance_m` / `rough_tolerance_deg`
    off its true one puts the relative pose up to twice the turn off, and the source's
    position up to both offsets plus the target's turn swinging it about the target
    (the distance between them times that turn), each with a little slack. The
    benchmark's rough poses (5-10 cm and 2.5-5 deg per sensor) put the relative pose up
    to 0.32 m / 9.2 deg off on tuning seeds 100 and 101; a symmetric grate's next answer
    is a quarter turn away, one a bar over 0.4-0.5 m."""
    metres, degrees = pose_difference(transform, rough)
    turn_rad = np.radians(config.rough_tolerance_deg)
    reach_m = (2 * config.rough_tolerance_m + float(np.linalg.norm(rough[:3, 3])) * turn_rad
               + _ROUGH_SLACK_M)
    return metres <= reach_m and degrees <= 2 * config.rough_tolerance_deg + _ROUGH_SLACK_DEG


def _away(best: Hypothesis, guesses: Sequence[tuple[str, np.ndarray]]) -> str:
    metres, degrees = min(pose_difference(best.transform, start) for _, start in guesses)
    return f"{metres:.2f} m / {degrees:.0f} deg"


def _ambiguous(best: Hypothesis, other: Hypothesis, advice: str) -> RegistrationError:
    metres, degrees = pose_difference(best.transform, other.transform)
    return RegistrationError(
        f"ambiguous: two alignments {metres:.2f} m / {degrees:.0f} deg apart explain the "
        f"clouds almost equally well (see-through {best.see_through:.4f} and "
        f"{other.see_through:.4f}, rocks agreeing {_share(best.rocks)} and "
        f"{_share(other.rocks)}): {advice}")


def _share(value: float | None) -> str:
    return "unknown" if value is None else f"{value:.0%}"


def _same_pose(a: np.ndarray, b: np.ndarray) -> bool:
    metres, degrees = pose_difference(a, b)
    return metres <= _SAME_POSE_M and degrees <= _SAME_POSE_DEG


def rough_choice(ranked: Sequence[Hypothesis], guesses: Sequence[tuple[str, np.ndarray]],
                 config: CalibrationConfig) -> Hypothesis:
    """The solution a rough pose picks from `ranked` (best first, one per solution): the
    best within its tolerance (`_near_rough`), which must be `clearly_better` than any
    other solution within it and must not be beaten by `_ROUGH_WRONG_MARGIN` by one
    beyond it. The rough pose only rules out what lies beyond its tolerance: it is one
    start among the others, not the answer. Raises RegistrationError otherwise."""
    best = ranked[0]
    near = [h for h in ranked if h.score > -1.0 and any(
        _near_rough(h.transform, start, config) for _, start in guesses)]
    if not near:
        raise RegistrationError(
            f"no alignment within the rough pose's tolerance ({config.rough_tolerance_m} m"
            f" and {config.rough_tolerance_deg} deg per sensor) explains the clouds; the "
            f"best found is {_away(best, guesses)} from it: check --init FILE or "
            f"position_m/look_at_m (a sensor on the other side? a camera turned?), or "
            f"widen [calibration] rough_tolerance_m / rough_tolerance_deg")
    own = near[0]
    if best.score - own.score >= _ROUGH_WRONG_MARGIN:
        metres, degrees = pose_difference(best.transform, own.transform)
        raise RegistrationError(
            f"the rough pose looks wrong: the same clouds turned {degrees:.0f} deg about "
            f"the grate ({metres:.2f} m away) fit clearly better (score {best.score:.3f} "
            f"against {own.score:.3f}); check --init FILE or position_m/look_at_m (a "
            f"sensor on the other side? a camera turned?)")
    if len(near) > 1 and not clearly_better(own, near[1]):
        raise _ambiguous(own, near[1], "both within the rough pose's tolerance; give a "
                         "closer rough pose, or put rocks on the grate")
    return own


def register_pair(source: Prepared, target: Prepared, config: CalibrationConfig,
                  guesses: Sequence[tuple[str, np.ndarray]] = (),
                  record: list[Hypothesis] | None = None,
                  grate: GrateConfig | None = None) -> Alignment:
    """Best alignment of source onto target from the rough guesses, or without any from
    the grate each sensor sees on its own (`grate_starts`), or where either finds no
    grate from several feature matches.

    Every start (the rough pose and the grate starts; where there are no
    grate starts, the rough pose and feature matches and the best one's
    `symmetric_variants`) is refined at the first two ICP scales and scored
    (Hypothesis). Without a rough pose the best must be `clearly_better` than
    every other distinct solution; with one, `rough_choice` picks among those
    within its tolerance (ICP from a rough start can settle a bar over, where a
    grate start or a feature match does not). The kept one is refined to the finest scales
    both ways (`refine_both_ways`) and checked against the quality thresholds.
    Raises RegistrationError saying what to give instead. `record`, when given,
    receives the scored hypotheses (the benchmark measures their distributions).
    """
    for role, cloud in (("source", source), ("target", target)):
        spread = normal_spread(cloud, _CHECK_VOXEL_M)
        if spread < _MIN_NORMAL_SPREAD:
            raise RegistrationError(
                f"the {role} sensor sees almost only one plane (normal spread {spread:.4f} < "
                f"{_MIN_NORMAL_SPREAD}): an alignment would slide on it; the sensor looks "
                f"elsewhere than the grate or the clouds do not overlap; check its aim")
    from_grate = grate_starts(source, target, config, grate) if grate else []
    if from_grate:
        target_grate = target.grate(config, grate) if grate else None
        assert target_grate is not None, "grate starts come from both sensors' grates"
        ranked = [replace(h, rocks=rock_agreement(source, target, h.transform, target_grate))
                  for h in hypotheses(source, target, config, list(guesses) + from_grate)]
    else:  # a rough pose is one start among the feature matches: ICP from a rough pose
        # 7-8.5 degrees off settles in a wrong basin where a feature match does not
        # (held-out stations 2031/13 and 2031/22, one sensor finding no grate of its own)
        starts = list(guesses) + [
            (f"features-{seed}", coarse_by_features(source, target, config.feature_voxel_m,
                                                    seed)) for seed in _RANSAC_SEEDS]
        ranked = hypotheses(source, target, config, starts, symmetric=True, grate=grate)
    if record is not None:
        record.extend(ranked)
    best = ranked[0]
    if best.score <= -1.0:
        raise RegistrationError(
            f"no alignment pairs enough points (fitness {best.fitness:.2f}, need "
            f"{_MIN_HYPOTHESIS_FITNESS}) with the sensors apart: check that both sensors see "
            f"the grate and overlap; give a rough pose (--init FILE, or position_m/look_at_m)")
    if guesses:
        best = rough_choice(ranked, guesses, config)
    elif len(ranked) > 1 and not clearly_better(best, ranked[1]):
        raise _ambiguous(best, ranked[1], "a symmetric grate has mirror solutions; give a "
                         "rough pose (--init FILE, or [sensors.NAME] position_m/look_at_m), "
                         "or put rocks on the grate")
    finer = config.icp_voxels_m[_SCORE_SCALES:] or config.icp_voxels_m[-1:]
    region = grate_region(source.grate(config, grate), target.grate(config, grate),
                          best.transform) if grate else None
    alignment = refine_both_ways(source, target, best.transform, finer, best.name, region)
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
            f"best alignment puts {through:.2%} of one sensor's points where the other sees "
            f"through (max {config.max_see_through:.2%}): probably the mirror image of a "
            f"symmetric scene; give a rough pose (--init FILE, or position_m/look_at_m)")
    if not problem:
        return alignment
    if guesses:  # the answer lay within the rough pose's tolerance: say so
        problem += " (the answer within the rough pose's tolerance: is the rough pose right?)"
    raise RegistrationError(problem)


@dataclass(frozen=True)
class TopAgreement:
    """How far apart the sensors' own fits of the bar-top plane are (world frame)."""

    step_m: float  # largest height difference at the grate centre
    tilt_deg: float  # largest angle between two sensors' plane normals
    points: dict[str, int]  # bar-top points each sensor's fit used

    def problem(self) -> str:
        """"" when the sensors agree, else what is wrong and what to give instead."""
        if self.step_m <= MAX_TOP_STEP_M and self.tilt_deg <= MAX_TOP_TILT_DEG:
            return ""
        return (f"the sensors do not see the grate top as one plane: their bar tops are "
                f"{self.step_m * 1000:.1f} mm apart in height (max {MAX_TOP_STEP_M * 1000:.0f}"
                f" mm) and {self.tilt_deg:.2f} deg apart in tilt (max {MAX_TOP_TILT_DEG} "
                f"deg): the alignment is wrong; give a rough pose (--init FILE, or "
                f"position_m/look_at_m)")


#: the grate-top check's limits (see TopAgreement; measured by bench_calibration)
MAX_TOP_STEP_M = 0.003
MAX_TOP_TILT_DEG = 0.15
_TOP_BANDS_M = (0.03, 0.01)
_MIN_TOP_POINTS = 500


def grate_top_agreement(world_m: dict[str, np.ndarray], x_range: tuple[float, float],
                        y_range: tuple[float, float]) -> TopAgreement | None:
    """Each sensor's own least-squares plane of its points near z = 0 over the grate
    area (bands of 3 then 1 cm about the fit), compared pairwise. None when fewer than
    two sensors see enough of the bar tops to fit one."""
    centre = np.array([np.mean(x_range), np.mean(y_range)])
    fits = {}
    for name, points in world_m.items():
        inside = ((points[:, 0] >= x_range[0]) & (points[:, 0] <= x_range[1])
                  & (points[:, 1] >= y_range[0]) & (points[:, 1] <= y_range[1]))
        points = points[inside]
        coefficients = np.zeros(3)  # z = a (x - cx) + b (y - cy) + c
        near = np.zeros(len(points), dtype=bool)
        for band in _TOP_BANDS_M:
            design = np.column_stack([points[:, :2] - centre, np.ones(len(points))])
            near = np.abs(points[:, 2] - design @ coefficients) <= band
            if near.sum() < _MIN_TOP_POINTS:
                break
            coefficients = np.linalg.lstsq(design[near], points[near, 2], rcond=None)[0]
        if near.sum() >= _MIN_TOP_POINTS:
            normal = np.array([-coefficients[0], -coefficients[1], 1.0])
            fits[name] = (coefficients[2], normal / np.linalg.norm(normal), int(near.sum()))
    if len(fits) < 2:
        return None
    names = list(fits)
    steps, tilts = [], []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            steps.append(abs(fits[a][0] - fits[b][0]))
            tilts.append(float(np.degrees(np.arccos(np.clip(fits[a][1] @ fits[b][1], -1, 1)))))
    return TopAgreement(max(steps), max(tilts), {name: fit[2] for name, fit in fits.items()})


def prepare_clouds(clouds_m: dict[str, np.ndarray], config: CalibrationConfig
                   ) -> dict[str, Prepared]:
    """Every sensor's cloud thinned, cleaned and given normals once (`Prepared`), at the
    finest ICP voxel: what `register_sensors` registers and the zero adjustment reads."""
    finest_m = min(config.icp_voxels_m)
    return {name: Prepared(points, finest_m) for name, points in clouds_m.items()}


def register_sensors(prepared: dict[str, Prepared], config: CalibrationConfig,
                     reference: str, rough: dict[str, np.ndarray] | None = None,
                     progress: Callable[[str], None] | None = None,
                     record: list[tuple[str, str, Hypothesis]] | None = None,
                     grate: GrateConfig | None = None
                     ) -> dict[str, tuple[np.ndarray, Alignment | None, str]]:
    """Every sensor's pose in the reference sensor's frame.

    Each sensor is registered to the reference first, or else chained through an
    already registered sensor it overlaps. `rough` (sensor -> world poses, e.g. the
    config's mounting poses) seeds the coarse step. `record` receives every scored
    hypothesis as (sensor, partner, hypothesis). `grate` ([site.grate]) gives the
    grate starts and lets the symmetric hypotheses turn about the grate's own axis.
    `prepared` comes from `prepare_clouds`. Returns name -> (sensor ->
    reference transform, its alignment or None for the reference, registered_to).
    """
    if reference not in prepared:
        raise RegistrationError(f"reference sensor {reference!r} has no cloud")
    done: dict[str, tuple[np.ndarray, Alignment | None, str]] = {
        reference: (np.eye(4), None, "")}
    pending = [name for name in prepared if name != reference]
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
                scored: list[Hypothesis] = []
                try:
                    alignment = register_pair(prepared[name], prepared[partner], config, guesses,
                                              scored, grate)
                except RegistrationError as exc:
                    failures[name] = f"sensor {name!r} onto {partner!r}: {exc}"
                    continue
                finally:
                    if record is not None:
                        record.extend((name, partner, hypothesis) for hypothesis in scored)
                done[name] = (done[partner][0] @ alignment.transform, alignment, partner)
                pending.remove(name)
                progressed = True
                break
        if not progressed:
            raise RegistrationError(failures[pending[0]])
    return done
