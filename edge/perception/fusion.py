"""Fusion: sensor frames -> one world-frame cloud of what lies on the grate.

Each organized frame is moved to the world frame with its calibration
transform, cropped to the grate area ([site.grate] x/y range, up to
`fusion.max_height_m` above the bars), and freed of the grate and the floor:
with `floor_removal = "grate"` (the known grizzly) everything at or below
`top_z + above_top_m` goes, which takes the bars (their tops are at `top_z`),
the openings and the floor below; with `"ransac"` (Kern et al. 2024, sites without a
known grate) the major plane found by RANSAC and everything under it go.

Normals are estimated here while the image structure still exists (see
`normals`), so the segmenter never needs a neighbour search on sensor data.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import open3d as o3d

from edge.config import Config
from edge.model import FILE_SENSORS, RECTIFIED_LEFT, Frame, FrameSet, FusedCloud, View
from edge.perception.normals import organized_normals, orient_towards
from edge.stereo.depth import edge_band

#: voxel of the thinned copy the RANSAC floor plane is fitted on
RANSAC_VOXEL_M = 0.05
#: compiled per-pixel loops (release the GIL, cached on disk)
_jit = numba.njit(cache=True, nogil=True)


@dataclass(frozen=True, slots=True)
class FrameCrop:
    """One frame's share of a fused cloud: its points on the grate in the world frame,
    their normals, flat pixel indices and (simulated frames) truth ids. A frame is
    cropped on its own, so the service crops each frame as it arrives (docs/operations.md)."""

    points_m: np.ndarray  # N x 3 float64, world frame
    normals: np.ndarray | None  # N x 3 float32, oriented towards the sensor (`image_normals`)
    pixels: np.ndarray  # N int64, flat index into the frame's image
    truth_ids: np.ndarray | None  # N int32
    intensity: np.ndarray | None = None  # N float32, where the frame has an intensity image


#: how `fuse` gets a frame's crop: `crop_frame`, or a cache of crops made earlier
Cropper = Callable[[Frame, np.ndarray, Config], FrameCrop]


def fuse(frame_set: FrameSet, transforms: dict[str, np.ndarray], config: Config, *,
         crop: Cropper | None = None) -> FusedCloud:
    """The frame set's world-frame cloud; `source` rows are (sensor index, flat pixel)."""
    names = tuple(name for name in sorted(frame_set.frames)
                  if frame_set.frames[name].xyz_m is not None)
    for name in names:
        if name not in transforms:
            raise ValueError(f"fusion: no sensor -> world transform for sensor {name!r}")
    # one fused cloud has normals for all its points or for none: a stereo frame among
    # them (its own normal window) gives every frame image normals
    stereo_station = any(frame_set.frames[name].normal_window_px is not None
                         for name in names)
    cropper = (functools.partial(crop_frame, stereo_station=stereo_station) if crop is None
               else crop)
    parts = [cropper(frame_set.frames[name], transforms[name], config) for name in names]
    with_truth = bool(parts) and all(part.truth_ids is not None for part in parts)
    with_normals = any(part.normals is not None for part in parts) or not parts
    with_intensity = bool(parts) and all(part.intensity is not None for part in parts)
    cloud = FusedCloud(
        frame_set_id=frame_set.id,
        timestamp_s=frame_set.timestamp_s if frame_set.frames else 0.0,
        points_m=_stack([part.points_m for part in parts], (0, 3), np.float64),
        sensors=names,
        source=_stack([np.column_stack([np.full(len(part.pixels), index, np.int64),
                                        part.pixels])
                       for index, part in enumerate(parts)], (0, 2), np.int64),
        normals=_stack([_or_unknown(part) for part in parts], (0, 3), np.float32)
        if with_normals else None,
        truth_ids=_stack([part.truth_ids for part in parts if part.truth_ids is not None],
                         (0,), np.int32) if with_truth else None,
        intensity=_stack([part.intensity for part in parts if part.intensity is not None],
                         (0,), np.float32) if with_intensity else None,
        views=_views(frame_set, names),
    )
    if config.fusion.floor_removal == "ransac":
        cloud = _without_major_plane(cloud, config)
    return cloud


def image_normals(frame: Frame, config: Config, stereo_station: bool) -> bool:
    """Whether `crop_frame` computes the frame's normals from its image: for a ToF frame
    not when the geometric pipeline estimates them on its voxel grid instead
    (`pipeline.geometric.voxel_normals`), as it does for a file cloud; always for a
    stereo frame, and for every frame of a station with a stereo pair
    (`stereo_station`, decided once by the caller: `fuse` per frame set, the service
    for its sensors, `edge.stereo.sensor.has_stereo`), since one fused cloud has normals
    for all its points or for none."""
    pipeline = config.pipeline
    return (frame.normal_window_px is not None or stereo_station
            or pipeline.name != "geometric" or not pipeline.geometric.voxel_normals)


def _or_unknown(part: FrameCrop) -> np.ndarray:
    """A crop's normals, NaN where it has none (beside a frame that has them)."""
    if part.normals is not None:
        return part.normals
    return np.full((len(part.pixels), 3), np.nan, dtype=np.float32)


def _views(frame_set: FrameSet, names: tuple[str, ...]) -> dict[str, View]:
    """The rectified left picture and depth of every stereo frame among `names`."""
    views = {}
    for name in names:
        frame = frame_set.frames[name]
        picture = frame.images.get(RECTIFIED_LEFT)
        if picture is not None and frame.xyz_m is not None:
            views[name] = View(picture, np.asarray(frame.xyz_m)[..., 2])
    return views


def crop_frame(frame: Frame, transform: np.ndarray, config: Config, *,
               stereo_station: bool = False) -> FrameCrop:
    """One sensor frame moved to the world frame and cropped, with its normals
    (`image_normals`; `stereo_station`: a stereo pair is among the frame's station).

    Only the pixels whose row + column is a multiple of `fusion.pixel_stride` become
    points (a checkerboard at 2): at 3-4 m a blaze pixel is about 7 mm, and the 20 mm
    voxels the segmenter and the planner work on are as well filled by half the pixels,
    at half the per-point work (docs/perception.md has the accuracy at 1 and 2). Every
    row and column keeps points, so no extent shrinks by more than a pixel, and the
    normals' windows still see every pixel."""
    low, high = _roi_bounds(config)
    matrix = np.asarray(transform, dtype=np.float32)[:3]
    # OpenCV applies the 3 x 4 transform per pixel, 30x faster than a numpy matmul.
    xyz = np.ascontiguousarray(frame.xyz_m, dtype=np.float32)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"fusion: sensor {frame.sensor!r} frame {frame.seq}: xyz has shape "
                         f"{xyz.shape}, expected H x W x 3")
    if frame.normal_window_px is not None:  # a stereo frame's: without its depth edges' band
        band = edge_band(xyz[..., 2], config.stereo.edge_step_m, config.stereo.edge_band_px,
                         config.stereo.edge_gap_px)
        xyz = xyz.copy()
        np.copyto(xyz[..., 2], np.float32(np.nan), where=band)  # NaN z: no world point
    world = cv2.transform(xyz, matrix)
    pixels, points, bounds = _pixels_in_box(world, low, high, config.fusion.pixel_stride)
    window_px, max_step_m = config.fusion.normal_window_px, config.fusion.normal_max_step_m
    if frame.normal_window_px is not None:  # a stereo frame's: its differences span more
        window_px = frame.normal_window_px
        max_step_m *= window_px / config.fusion.normal_window_px
    # Normals of the world image (differences do not see the translation), worked out on
    # the rectangle around the pixels on the grate: about 2/3 of a blaze image.
    normals = None
    if image_normals(frame, config, stereo_station):
        normals = orient_towards(organized_normals(world, pixels, window_px, max_step_m,
                                                   config.fusion.normal_speckle_m,
                                                   pixel_bounds=bounds),
                                 points, np.asarray(transform, dtype=np.float64)[:3, 3])
    truth = (None if frame.truth_ids is None
             else np.asarray(frame.truth_ids).reshape(-1)[pixels].astype(np.int32))
    intensity = (None if frame.intensity is None
                 else np.asarray(frame.intensity).reshape(-1)[pixels].astype(np.float32))
    return FrameCrop(points, normals, pixels, truth, intensity)


@_jit
def _pixels_in_box(world: np.ndarray, low: np.ndarray, high: np.ndarray, stride: int
                   ) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """(flat indices, float64 points) of the pixels whose row + column is a multiple of
    `stride` and whose point lies within [low, high] on every axis (NaN never does), and
    the first and last row and column among them (height, -1, width, -1 for none). One
    pass over the sampled pixels only, where a mask, its sampling and its indices took
    four over the whole image."""
    height, width = world.shape[:2]
    pixels = np.empty(height * ((width + stride - 1) // stride), dtype=np.int64)
    count = 0
    top, bottom, left, right = height, -1, width, -1
    for row in range(height):
        for col in range((stride - row % stride) % stride, width, stride):
            x, y, z = world[row, col, 0], world[row, col, 1], world[row, col, 2]
            if (low[0] <= x <= high[0] and low[1] <= y <= high[1]
                    and low[2] <= z <= high[2]):
                pixels[count] = row * width + col
                count += 1
                top, bottom = min(top, row), max(bottom, row)
                left, right = min(left, col), max(right, col)
    points = np.empty((count, 3))
    for at in range(count):
        row, col = pixels[at] // width, pixels[at] % width
        for axis in range(3):
            points[at, axis] = world[row, col, axis]
    return pixels[:count].copy(), points, (top, bottom, left, right)


def label_pixels(frame: Frame, transform: np.ndarray, config: Config, pixels: np.ndarray,
                 labels: np.ndarray) -> np.ndarray:
    """Labels for every pixel of `frame` (flat, int32, -1 none) from those of its fused
    pixels (`pixels`, flat indices, with their `labels`).

    With `fusion.pixel_stride` > 1 only some pixels became points; every other pixel of
    the crop takes the label of the sampled pixel nearest to it in space among those
    within `pixel_stride` rows and columns, when that one is at most LABEL_REACH_M away
    (else -1: a pixel across a depth edge from every sampled neighbour). So a rock's
    labels cover its pixels, not a checkerboard of them."""
    height, width = frame.xyz_m.shape[:2]
    image = np.full(height * width, -1, dtype=np.int32)
    image[np.asarray(pixels, dtype=np.int64)] = labels
    stride = config.fusion.pixel_stride
    if stride == 1:
        return image
    low, high = _roi_bounds(config)
    world = cv2.transform(np.ascontiguousarray(frame.xyz_m, dtype=np.float32),
                          np.asarray(transform, dtype=np.float32)[:3])
    _fill_unsampled(world, image.reshape(height, width), low, high, stride,
                    np.float32(LABEL_REACH_M ** 2))
    return image


#: an unsampled pixel takes a sampled neighbour's label only this close in space
LABEL_REACH_M = 0.05


@_jit
def _fill_unsampled(world: np.ndarray, image: np.ndarray, low: np.ndarray, high: np.ndarray,
                    stride: int, reach2: np.float32) -> None:
    """`image` (labels of the sampled pixels, -1 elsewhere) given, at every unsampled
    pixel inside [low, high], the label of its nearest sampled neighbour within `stride`
    rows and columns and `reach2` squared metres."""
    height, width = image.shape
    for row in range(height):
        for col in range(width):
            if (row + col) % stride == 0:
                continue
            x, y, z = world[row, col, 0], world[row, col, 1], world[row, col, 2]
            if not (low[0] <= x <= high[0] and low[1] <= y <= high[1]
                    and low[2] <= z <= high[2]):
                continue
            best, label = reach2, -1
            for r in range(max(row - stride + 1, 0), min(row + stride, height)):
                for c in range(max(col - stride + 1, 0), min(col + stride, width)):
                    if (r + c) % stride != 0 or image[r, c] < 0:
                        continue
                    dx = world[r, c, 0] - x
                    dy = world[r, c, 1] - y
                    dz = world[r, c, 2] - z
                    distance = dx * dx + dy * dy + dz * dz
                    if distance <= best:
                        best, label = distance, image[r, c]
            image[row, col] = label


def prepare_points(points_m: np.ndarray, config: Config, *, frame_id: int = 0,
                   timestamp_s: float = 0.0) -> FusedCloud:
    """`fuse` for a world-frame cloud read from a file: crop and grate/floor removal;
    `source` rows are (0, index of the point in the file). Normals are left to the
    segmenter, which estimates them on its voxel grid (a file has no image structure,
    and a KD-tree search per point cost more than the whole segmentation)."""
    points = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
    low, high = _roi_bounds(config)
    index = _points_in_box(points, low.astype(np.float64), high.astype(np.float64))
    cloud = FusedCloud(
        frame_set_id=frame_id,
        timestamp_s=timestamp_s,
        points_m=points[index],
        sensors=FILE_SENSORS,
        source=np.column_stack([np.zeros(len(index), np.int64), index]),
    )
    if config.fusion.floor_removal == "ransac":
        cloud = _without_major_plane(cloud, config)
    return cloud


@_jit
def _points_in_box(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Indices of the rows within [low, high] on every axis (NaN never is): one pass,
    where numpy's comparisons, `all` and `flatnonzero` took 50 ms on 600 000 points."""
    index = np.empty(points.shape[0], dtype=np.int64)
    count = 0
    for row in range(points.shape[0]):
        x, y, z = points[row, 0], points[row, 1], points[row, 2]
        if low[0] <= x <= high[0] and low[1] <= y <= high[1] and low[2] <= z <= high[2]:
            index[count] = row
            count += 1
    return index[:count].copy()


def _roi_bounds(config: Config) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive per-axis bounds of the crop (x/y of the grate, the band above the bars)."""
    grate = config.site.grate
    low_z = grate.top_z + config.fusion.above_top_m
    if config.fusion.floor_removal == "ransac":
        low_z = grate.floor_z  # the plane fit decides what is floor
    low = np.array([grate.x_range[0], grate.y_range[0], np.nextafter(low_z, np.inf)])
    high = np.array([grate.x_range[1], grate.y_range[1], grate.top_z + config.fusion.max_height_m])
    return low.astype(np.float32), high.astype(np.float32)


def _without_major_plane(cloud: FusedCloud, config: Config) -> FusedCloud:
    """Kern et al. 2024: drop the largest plane (RANSAC) and everything below it."""
    points = cloud.points_m
    if len(points) < 3:
        return cloud
    fusion = config.fusion
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    # The fit runs on a thinned cloud: the plane is the same, the cost a fraction. Open3D
    # holds the GIL for a whole call, which stalls the service's other threads: at 2 cm
    # voxels segment_plane took ~150 ms on a two-sensor frame set, at 5 cm ~17 ms.
    sample = pcd.voxel_down_sample(max(fusion.ransac_distance_m, RANSAC_VOXEL_M))
    if len(sample.points) < 3:
        return cloud
    plane, _ = sample.segment_plane(distance_threshold=fusion.ransac_distance_m,
                                    ransac_n=3, num_iterations=fusion.ransac_iterations)
    a, b, c, d = plane
    if c < 0:  # orient the plane normal up so "below" means negative distance
        a, b, c, d = -a, -b, -c, -d
    distance = points @ np.array([a, b, c]) + d
    keep = distance > fusion.ransac_distance_m
    return FusedCloud(
        frame_set_id=cloud.frame_set_id,
        timestamp_s=cloud.timestamp_s,
        points_m=points[keep],
        sensors=cloud.sensors,
        source=None if cloud.source is None else cloud.source[keep],
        normals=None if cloud.normals is None else cloud.normals[keep],
        truth_ids=None if cloud.truth_ids is None else cloud.truth_ids[keep],
        intensity=None if cloud.intensity is None else cloud.intensity[keep],
        views=cloud.views,
    )


def _stack(parts: list[np.ndarray], empty: tuple[int, ...], dtype: type) -> np.ndarray:
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.empty(empty, dtype)
