"""Zero adjustment: put the world frame on the grate (Kern et al. 2024, 3.7.1, done without a hand).

The world frame is z up with z = 0 on the bar tops, y along the bars where
they can be found, x across them, origin at the grate centre. The bar-top
plane is found among several RANSAC planes: it must face the expected up (so
walls and rock sides are out), be large (so a flat rock top is out) and be
seen *through*: the sensors see points below it inside its own footprint
(the bars' outline with the openings closed), which no solid plane allows.
That is what tells the grate from a larger floor, bin or ore below it and
from a deck beside it at another height, whichever is higher or larger; a
station floor flush with the bars is part of the same plane. Two see-through
planes at different heights are refused unless a hint (a rough pose, or one
sensor's own view of the grate) says which is the grate. The bars' direction
is the in-plane angle at which the openings' projection profile is most
peaked (one peak per bar; a grid's cross bars make a second, weaker or equal,
direction); the plane itself is refined by least squares.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from calibration.model import CalibrationError
from edge.config import CalibrationConfig, GrateConfig

_MAX_PLANES = 10
#: the plane search runs on a sparser cloud than the final fit (RANSAC cost ~ points)
_SEARCH_VOXELS = 3
_REFITS = 5
#: footprint raster: a plane's inliers in cells of this size, closed with a disc of this
#: many openings across (fills the openings between bars, does not grow the outline)
_FOOTPRINT_CELL_M = 0.04
_CLOSING_MESHES = 1.6
#: a plane is seen through when looked-through cells cover this much of its footprint
#: (a grate's openings: 0.4-0.8 of it, less where rocks lie; a solid deck, floor: ~0)
_MIN_SEE_THROUGH = 0.08
#: a footprint part smaller than this share of min_grate_size_m squared is not the grate
_MIN_PART_SHARE = 0.25
#: local normals over this many search voxels, counted as facing up with this margin
_NORMAL_RADIUS_VOXELS = 2.5
_NORMAL_MARGIN_DEG = 15.0
#: planes closer than this (in height) are one surface
_SAME_HEIGHT_M = 0.12
#: with a rough pose, the candidate nearer its z = 0 wins when the other is this much farther
_HINT_MARGIN_M = 0.15
_RANSAC_ITERATIONS = 1000
_MIN_PLANE_FRACTION = 0.02
_EXTENT_PERCENTILES = (0.5, 99.5)
#: a profile this much more peaked than the average angle's counts as bars
_BAR_CONTRAST = 3.0
#: a point this far below the top plane was seen through an opening
_BELOW_PLANE_M = 0.1
_HOLE_VOXEL_M = 0.02
_MIN_HOLE_POINTS = 200


class ZeroAdjustError(CalibrationError):
    """The grate's top plane could not be found; the message says what to check."""


@dataclass(frozen=True)
class ZeroAdjustment:
    """`world_from_reference` maps the reference sensor's frame to the world frame."""

    world_from_reference: np.ndarray
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    top_z: float
    plane_rmse_m: float
    plane_points: int
    bars_found: bool

    @property
    def origin_in_reference_m(self) -> np.ndarray:
        """The world origin (the grate centre on the bar tops, unless `origin_m` moved
        it) in the reference frame."""
        return np.linalg.inv(self.world_from_reference)[:3, 3]

    def grate_toml(self) -> str:
        """`[site.grate]` lines ready to paste into the site config."""
        return "\n".join([
            "[site.grate]",
            f"x_range = [{self.x_range[0]:.3f}, {self.x_range[1]:.3f}]",
            f"y_range = [{self.y_range[0]:.3f}, {self.y_range[1]:.3f}]",
            f"top_z = {self.top_z:.3f}",
        ])

    def figures(self) -> dict[str, object]:
        """The quality figures kept in the calibration file's `[zero_adjust]` table."""
        return {
            "plane_rmse_m": self.plane_rmse_m,
            "plane_points": self.plane_points,
            "bars_found": self.bars_found,
            "x_range": list(self.x_range),
            "y_range": list(self.y_range),
            "top_z": self.top_z,
        }


@dataclass(frozen=True)
class _Plane:
    normal: np.ndarray  # unit, facing the reference sensor
    height_m: float  # normal . x on the plane: larger is nearer the sensor
    points: np.ndarray


def _facing(points_m: np.ndarray, up: np.ndarray, voxel_m: float, max_tilt_deg: float
            ) -> np.ndarray:
    """Which points' local surface normal is within `max_tilt_deg` (plus the normals'
    noise margin) of `up`."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=_NORMAL_RADIUS_VOXELS
                                                                * voxel_m, max_nn=20))
    cosine = np.abs(np.asarray(cloud.normals) @ up)
    return cosine >= np.cos(np.radians(min(89.0, max_tilt_deg + _NORMAL_MARGIN_DEG)))


def _planes(points_m: np.ndarray, distance_m: float, most: int = _MAX_PLANES
            ) -> list[_Plane]:
    """Up to `most` RANSAC planes, largest first, each from the points the earlier left."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m))
    minimum = max(3, int(_MIN_PLANE_FRACTION * len(points_m)))
    found: list[_Plane] = []
    o3d.utility.random.seed(0)
    for _ in range(most):
        if len(cloud.points) < minimum:
            break
        model, inliers = cloud.segment_plane(distance_m, 3, _RANSAC_ITERATIONS)
        if len(inliers) < minimum:
            break
        points = np.asarray(cloud.points)[inliers]
        normal, offset = np.asarray(model[:3]), float(model[3])
        scale = np.linalg.norm(normal)
        normal, offset = normal / scale, offset / scale
        if offset < 0:  # face the sensor at the origin: normal . (0 - p) > 0
            normal, offset = -normal, -offset
        found.append(_Plane(normal, -offset, points))
        cloud = cloud.select_by_index(inliers, invert=True)
    return found


def _fit_plane(points: np.ndarray, facing: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares plane: (unit normal facing `facing`, centroid, RMS distance)."""
    centroid = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[2] if vt[2] @ facing > 0 else -vt[2]
    return normal, centroid, float(singular[2] / np.sqrt(len(points)))


def _in_plane_basis(normal: np.ndarray, x_hint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x_axis = x_hint - (x_hint @ normal) * normal
    if np.linalg.norm(x_axis) < 1e-6:
        x_axis = np.cross(normal, [0.0, 1.0, 0.0]) if abs(normal[1]) < 0.9 else np.cross(
            normal, [1.0, 0.0, 0.0])
    x_axis /= np.linalg.norm(x_axis)
    return x_axis, np.cross(normal, x_axis)


def _bar_contrast(uv: np.ndarray, angles_rad: np.ndarray, bin_m: float, pitch_m: float
                  ) -> np.ndarray:
    """For each angle, the bar-scale structure of the points' profile across that direction.

    The profile's envelope (the region's shape) is removed with a moving average
    over two bar pitches, so only the bar/opening rhythm scores.
    """
    window = np.ones(max(3, int(2 * pitch_m / bin_m)))
    scores = np.empty(len(angles_rad))
    for i, angle in enumerate(angles_rad):
        across = uv @ np.array([-np.sin(angle), np.cos(angle)])
        # at least a window long: np.convolve's "same" returns the longer of the two
        # (a patch of openings narrower than two pitches crashed the single-view fit)
        counts = np.bincount(np.floor((across - across.min()) / bin_m).astype(np.int64),
                             minlength=len(window)).astype(float)
        detail = counts - np.convolve(counts, window / len(window), mode="same")
        scores[i] = float(detail @ detail) / len(uv) ** 2
    return scores


def bar_angle(uv: np.ndarray, bar_width_m: float, pitch_m: float) -> float | None:
    """In-plane angle of the bars (radians from the u axis), None when no bars show."""
    bin_m = bar_width_m / 4
    coarse = np.radians(np.arange(0.0, 180.0, 1.0))
    scores = _bar_contrast(uv, coarse, bin_m, pitch_m)
    if scores.max() < _BAR_CONTRAST * np.median(scores):
        return None
    best = coarse[int(np.argmax(scores))]
    fine = best + np.radians(np.arange(-1.0, 1.0001, 0.05))
    return float(fine[int(np.argmax(_bar_contrast(uv, fine, bin_m, pitch_m)))])


def _openings(views: Sequence[tuple[np.ndarray, np.ndarray]], centroid: np.ndarray,
              normal: np.ndarray, basis: np.ndarray, below_m: float = _BELOW_PLANE_M
              ) -> np.ndarray:
    """Where the sensors looked through the plane (in-plane u, v): the grate's openings.

    A point well below the plane was seen through a hole; the hole is where its
    ray from the sensor crosses the plane.
    """
    found = []
    for points, camera in views:
        camera_height = float((camera - centroid) @ normal)
        depth = (points - centroid) @ normal
        below = depth < -below_m
        if camera_height <= 0 or not np.any(below):
            continue
        fraction = camera_height / (camera_height - depth[below])
        crossing = camera + fraction[:, None] * (points[below] - camera)
        found.append((crossing - centroid) @ basis)
    return np.vstack(found) if found else np.empty((0, 2))


class _Footprint:
    """Where a plane is, in its own (u, v): its inliers' cells with the openings closed."""

    def __init__(self, uv: np.ndarray, grate: GrateConfig, min_size_m: float) -> None:
        self.origin = uv.min(axis=0) - 2 * grate.mesh_m
        cells = self._cells(uv)
        shape = cells.max(axis=0) + int(np.ceil(2 * grate.mesh_m / _FOOTPRINT_CELL_M)) + 1
        solid = np.zeros(tuple(shape), dtype=np.uint8)
        solid[cells[:, 0], cells[:, 1]] = 1
        size = 2 * int(np.ceil(_CLOSING_MESHES * grate.mesh_m / _FOOTPRINT_CELL_M / 2)) + 1
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        closed = cv2.morphologyEx(solid, cv2.MORPH_CLOSE, disc)
        # scattered inliers (rock faces at that height) close into small parts: not a plane
        count, labels, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
        least = _MIN_PART_SHARE * (min_size_m / _FOOTPRINT_CELL_M) ** 2
        keep = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= least)
        keep = keep[keep > 0]
        self.closed = np.isin(labels, keep).astype(np.uint8)
        self.solid = solid & self.closed

    def _cells(self, uv: np.ndarray) -> np.ndarray:
        return np.floor((uv - self.origin) / _FOOTPRINT_CELL_M).astype(np.int64)

    def in_openings(self, uv: np.ndarray) -> np.ndarray:
        """Which (u, v) lie in the closed footprint but not on the plane's own cells."""
        cells = self._cells(uv)
        ok = np.all((cells >= 0) & (cells < self.closed.shape), axis=1)
        hit = np.zeros(len(uv), dtype=bool)
        open_cells = self.closed & (1 - self.solid)
        hit[ok] = open_cells[cells[ok, 0], cells[ok, 1]] > 0
        return hit

    def see_through(self, uv_through: np.ndarray) -> float:
        """Fraction of the closed footprint's cells that points below were seen through."""
        cells = self._cells(uv_through[self.in_openings(uv_through)])
        looked = np.zeros_like(self.closed)
        looked[cells[:, 0], cells[:, 1]] = 1
        return float(looked.sum()) / max(1, int(self.closed.sum()))


def _shows_bars(openings_uv: np.ndarray, grate: GrateConfig) -> bool:
    """Whether looked-through points lie in rows at the bar pitch (at most 20k used)."""
    if len(openings_uv) < _MIN_HOLE_POINTS:
        return False
    step = max(1, len(openings_uv) // 20_000)
    return bar_angle(openings_uv[::step], grate.bar_width_m,
                     grate.mesh_m + grate.bar_width_m) is not None


def _layers(candidates: list[_Plane]) -> list[list[_Plane]]:
    """The candidates grouped by height, highest first: a far, noisy floor leaves several
    RANSAC bands a few centimetres apart, which are one surface."""
    layers: list[list[_Plane]] = []
    for plane in sorted(candidates, key=lambda p: -p.height_m):
        if layers and layers[-1][0].height_m - plane.height_m <= _SAME_HEIGHT_M:
            layers[-1].append(plane)
        else:
            layers.append([plane])
    return layers


def _grate_top(candidates: list[_Plane], views: Sequence[tuple[np.ndarray, np.ndarray]],
               grate: GrateConfig, min_size_m: float, x_hint: np.ndarray,
               top_hint_m: np.ndarray | None) -> _Plane:
    """The largest plane of the layer the sensors see through (the grate), or
    ZeroAdjustError when none or two are."""
    scored = []
    for layer in _layers(candidates):
        top = layer[0]
        points = np.vstack([plane.points for plane in layer])
        centroid = top.points.mean(axis=0)
        basis = np.stack(_in_plane_basis(top.normal, x_hint), axis=1)
        footprint = _Footprint((points - centroid) @ basis, grate, min_size_m)
        depth = top.height_m - layer[-1].height_m
        crossings = _openings(views, centroid, top.normal, basis, _BELOW_PLANE_M + depth)
        through = footprint.see_through(crossings)
        scored.append((through, max(layer, key=lambda plane: len(plane.points)),
                       crossings[footprint.in_openings(crossings)]))
    open_layers = [item[:2] for item in scored if item[0] >= _MIN_SEE_THROUGH]
    if len(open_layers) > 1:  # the grate's openings lie in rows at the bar pitch
        barred = [item[:2] for item in scored if item[0] >= _MIN_SEE_THROUGH
                  and _shows_bars(item[2], grate)]
        open_layers = barred or open_layers
    if not open_layers:
        best = max(item[0] for item in scored)
        raise ZeroAdjustError(
            f"none of the {len(candidates)} large horizontal planes is seen through (best: "
            f"{best:.0%} of its area, need {_MIN_SEE_THROUGH:.0%}): the grate's openings are "
            f"not visible; clear the grate of ore, check that the sensors see it and "
            f"[site.grate] mesh_m")
    if len(open_layers) == 1:
        return open_layers[0][1]
    if top_hint_m is not None:
        offsets = sorted((abs(plane.normal @ np.asarray(top_hint_m) - plane.height_m), i)
                         for i, (_, plane) in enumerate(open_layers))
        if offsets[1][0] - offsets[0][0] >= _HINT_MARGIN_M:
            return open_layers[offsets[0][1]][1]
    (first_through, first), (second_through, second) = open_layers[:2]
    raise ZeroAdjustError(
        f"two planes {first.height_m - second.height_m:.2f} m apart are both seen through "
        f"like a grate top ({first_through:.0%} and {second_through:.0%} of their area): "
        f"give a rough pose (--init FILE, or position_m/look_at_m) that puts z = 0 on the "
        f"bar tops within {_HINT_MARGIN_M / 2:.2f} m, or clear the grate")


def _thin(points_m: np.ndarray, voxel_m: float) -> np.ndarray:
    finite = np.asarray(points_m, dtype=np.float64)
    finite = finite[np.all(np.isfinite(finite), axis=1)]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(finite))
    return np.asarray(cloud.voxel_down_sample(voxel_m).points)


def zero_adjust(views: Sequence[tuple[np.ndarray, np.ndarray]], config: CalibrationConfig, *,
                grate: GrateConfig, up_hint: np.ndarray | None = None,
                x_hint: np.ndarray | None = None,
                origin_m: np.ndarray | None = None,
                top_hint_m: np.ndarray | None = None) -> ZeroAdjustment:
    """The world frame on the grate, from every sensor's points in the reference frame.

    `views` holds (points, sensor position), both in the reference frame.
    `up_hint` / `x_hint` are the expected world z / x in the reference frame
    (from a rough mounting pose); without them up is the largest plane's normal
    and x the reference camera's x. `origin_m` (x, y, z in the grate-centred
    frame) moves the origin away from the grate centre. `top_hint_m` (a point on
    the bar tops by the rough pose or by one sensor's own zero adjustment,
    reference frame) decides between two see-through planes. The grate's extent
    is that of its openings (the station floor around it is often flush with the
    bars).
    """
    thinned = _thin(np.vstack([points for points, _ in views]), config.plane_distance_m)
    search_voxel_m = _SEARCH_VOXELS * config.plane_distance_m
    sparse = _thin(thinned, search_voxel_m)
    if up_hint is None:
        largest = _planes(sparse, config.plane_distance_m, 1)
        if not largest:
            raise ZeroAdjustError(
                "no plane found in the clouds: check that the sensors see the grate")
        up = largest[0].normal
    else:
        up = np.asarray(up_hint, dtype=float) / np.linalg.norm(up_hint)
    # only surfaces that face up: a horizontal band through the bars' (or a pile's)
    # sides is no plane, however large and however much is seen below it
    planes = _planes(sparse[_facing(sparse, up, search_voxel_m, config.max_tilt_deg)],
                     config.plane_distance_m)
    x_hint = np.array([1.0, 0.0, 0.0]) if x_hint is None else np.asarray(x_hint, dtype=float)
    candidates = []
    for plane in planes:
        if plane.normal @ up < np.cos(np.radians(config.max_tilt_deg)):
            continue
        u, v = _in_plane_basis(plane.normal, x_hint)
        spans = np.ptp(np.percentile(plane.points @ np.stack([u, v], axis=1),
                                     _EXTENT_PERCENTILES, axis=0), axis=0)
        if min(spans) >= config.min_grate_size_m:
            candidates.append(plane)
    if not candidates:
        raise ZeroAdjustError(
            f"no near-horizontal plane at least {config.min_grate_size_m} m across (of "
            f"{len(planes)} planes found): check that the sensors see the grate, the units, "
            f"and [calibration] max_tilt_deg")
    top = _grate_top(candidates, [(_thin(points, _FOOTPRINT_CELL_M), camera)
                                  for points, camera in views],
                     grate, config.min_grate_size_m, x_hint, top_hint_m)
    z_axis, centroid, rmse = _fit_plane(top.points, up)
    near = np.abs((thinned - centroid) @ z_axis) <= config.plane_distance_m
    for _ in range(_REFITS):  # refit on all points near the plane until the band settles
        near = np.abs((thinned - centroid) @ z_axis) <= config.plane_distance_m
        z_axis, centroid, rmse = _fit_plane(thinned[near], up)
    inliers = thinned[near]
    u, v = _in_plane_basis(z_axis, x_hint)
    basis = np.stack([u, v], axis=1)
    footprint = _Footprint((inliers - centroid) @ basis, grate, config.min_grate_size_m)
    holes = _openings([(_thin(points, _HOLE_VOXEL_M), camera) for points, camera in views],
                      centroid, z_axis, basis)
    holes = holes[footprint.in_openings(holes)]
    region = holes if len(holes) >= _MIN_HOLE_POINTS else (inliers - centroid) @ basis
    angle = bar_angle(region, grate.bar_width_m, grate.mesh_m + grate.bar_width_m)
    if angle is None:
        x_axis = u
    else:
        y_axis = np.cos(angle) * u + np.sin(angle) * v  # along the bars
        y_axis = y_axis if y_axis @ v >= 0 else -y_axis
        x_axis = np.cross(y_axis, z_axis)
    y_axis = np.cross(z_axis, x_axis)
    rotation = np.stack([x_axis, y_axis, z_axis])  # rows: world axes in the reference frame
    in_world_axes = region @ (rotation[:2] @ basis).T
    low, high = np.percentile(in_world_axes, _EXTENT_PERCENTILES, axis=0)
    centre = centroid + rotation[:2].T @ ((low + high) / 2)
    shift = np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=float)
    world = np.eye(4)
    world[:3, :3] = rotation
    world[:3, 3] = -rotation @ centre - shift
    half = (high - low) / 2
    return ZeroAdjustment(
        world_from_reference=world,
        x_range=(float(-half[0] - shift[0]), float(half[0] - shift[0])),
        y_range=(float(-half[1] - shift[1]), float(half[1] - shift[1])),
        top_z=float(-shift[2]) + 0.0,  # + 0.0: no "-0.000" in the pasted TOML
        plane_rmse_m=rmse,
        plane_points=len(inliers),
        bars_found=angle is not None,
    )
