"""The `image` pipeline (Niu et al. 2019): boxes on the left picture, lifted with depth.

    stereo sensor's rectified left picture (`FusedCloud.views`)
        -> 2D rock detector (`image_detector`, ONNX by onnxruntime): boxes
        -> each box's rock: the dominant depth cluster of the cloud's points whose
           pixels lie in the box (its depth from the stereo depth: the plane sweep of the
           paper by default, `[stereo] method`)
        -> centroid, break point and normal, rocks ordered by depth

With `[pipeline.image] lift = "mask"` a detection's points are those of its instance
mask (the detector's pixels scaled to the picture, or its picture pixels from a model
with fine planes) instead of its whole box: a neighbour's corner inside the box then
stays the neighbour's.

Boxes are lifted nearest first (by the median depth of their points), each taking the
largest run of its not yet taken points' depths without a jump over
`[pipeline.image] depth_gap_m`: a box around an occluded rock also holds the front
rock's pixels, which the front rock's box took already. The centroid (`centroid`) is
the paper's, the rock's surface point whose pixel is nearest the box centre, or
`robust`, the median of the rock's points. With `break_point = "centroid"` (the paper)
the rock is struck there, on the RANSAC plane (`[planning] ransac_distance_m`,
`ransac_iterations`) of the `normal_points` rock points nearest it, whose normal is the
strike's; `"planner"` leaves it to planning's flat-patch search. With `order = "depth"`
(the paper) targets go nearest the camera first; `"planner"`: planning's own order.

Only stereo sensors have pictures: a cloud without any gives no rocks (the service
refuses the pipeline without a stereo sensor; `edge detect` refuses such an input).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from edge.config import Config, ConfigError
from edge.learning.card import CardError
from edge.model import FusedCloud, Rock, Segmentation
from edge.perception.image_detector import FOLD, SHIPPED_MODEL, Detections, ImageDetector
from edge.planning.ransac import ransac_plane

#: a box whose rock has fewer points is no rock
MIN_ROCK_POINTS = 20
#: normals steeper than this leave the break point where the centroid is
_MIN_PLANE_NZ = 0.2


def model_path(config: Config) -> Path:
    return Path(config.pipeline.image.model) if config.pipeline.image.model else SHIPPED_MODEL


def dominant_depth_run(depths_m: np.ndarray, gap_m: float) -> np.ndarray:
    """Indices into `depths_m` of its largest run: sorted, split where consecutive depths
    differ by more than `gap_m` (the nearer run wins a tie)."""
    if len(depths_m) == 0:
        return np.empty(0, dtype=np.int64)
    order = np.argsort(depths_m, kind="stable")
    breaks = np.flatnonzero(np.diff(depths_m[order]) > gap_m) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [len(order)]])
    best = int(np.argmax(ends - starts))
    return np.sort(order[starts[best]:ends[best]])


def detection_at(found: Detections, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The detection (index into `found.boxes`, -1 none) whose mask holds each picture
    pixel (`rows`, `cols`): its picture pixels where the model has fine planes, else
    its model pixels scaled to the picture."""
    scale_x, scale_y = found.scale
    instances = found.instances
    if found.fine_instances is not None:
        instances = found.fine_instances
        scale_x, scale_y = scale_x / FOLD, scale_y / FOLD
    height, width = instances.shape
    return instances[np.minimum((rows / scale_y).astype(np.int64), height - 1),
                     np.minimum((cols / scale_x).astype(np.int64), width - 1)]


def mask_rock_box(found: Detections, detection: int, depth_m: np.ndarray,
                  depth_range_m: tuple[float, float], *, grow_px: int = 0,
                  step_m: float = 0.0) -> np.ndarray | None:
    """The picture box (x0, y0, x1, y1, edges exclusive) of a `lift = "mask"` rock: the
    pixels of its detection's mask whose depth (`depth_m`, the H x W map, NaN invalid)
    lies in `depth_range_m` (its points' run), grown by `depth_grown` (`grow_px`,
    `step_m`), None where there are none.

    The rock's own points cannot give it: the cloud leaves out the pixels within
    `[stereo] edge_band_px` of a depth edge (`fusion.crop_frame`), and a rock's outline
    is one, so the box of its points falls that band (3-4 pixels) short on every side,
    enough to fail IoU 0.75 on a rock 50 pixels across. The depth map keeps them. The
    mask itself stops short of the rock's outline as often as it runs over it; the
    depth takes back what runs over, the growth what stops short."""
    rows, cols = np.indices(depth_m.shape)
    low, high = depth_range_m
    with np.errstate(invalid="ignore"):
        mine = ((detection_at(found, rows, cols) == detection) & (depth_m >= low)
                & (depth_m <= high))
    if not mine.any():
        return None
    mine = depth_grown(mine, depth_m, (low - step_m, high + step_m), grow_px, step_m)
    ys, xs = np.nonzero(mine)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)


_SQUARE = np.ones((3, 3), dtype=np.uint8)


def depth_grown(mask: np.ndarray, depth_m: np.ndarray, depth_range_m: tuple[float, float],
                steps: int, step_m: float) -> np.ndarray:
    """`mask` (H x W bool) grown `steps` times by each pixel beside it (8-neighbours)
    whose depth (`depth_m`, NaN invalid) lies in `depth_range_m` and within `step_m` of
    the depths of the mask's pixels around it: the surface the mask lies on, carried on
    across no depth edge (`[stereo] edge_step_m` defines one), so onto the rest of its
    rock but not onto the grate below it or a rock in front of or behind it."""
    low, high = depth_range_m
    finite = np.isfinite(depth_m)
    with np.errstate(invalid="ignore"):
        allowed = finite & (depth_m >= low) & (depth_m <= high)
    depth = np.where(finite, depth_m, 0.0).astype(np.float32)
    for _ in range(steps):
        beside = cv2.dilate(mask.astype(np.uint8), _SQUARE).astype(bool) & ~mask & allowed
        if not beside.any():
            break
        deepest = cv2.dilate(np.where(mask, depth, -np.inf).astype(np.float32), _SQUARE)
        nearest = -cv2.dilate(np.where(mask, -depth, -np.inf).astype(np.float32), _SQUARE)
        mask = mask | (beside & (depth >= nearest - step_m) & (depth <= deepest + step_m))
    return mask


@dataclass(frozen=True)
class _Lifted:
    indices: np.ndarray  # cloud point indices
    depth_m: float  # median depth from the camera
    centre_index: int  # the cloud point whose pixel is nearest the box centre


class ImageSegmenter:
    """Niu et al.'s detector-driven segmentation of a stereo sensor's cloud."""

    name = "image"
    #: `edge detect` refuses inputs without a stereo sensor's pictures
    needs_views = True

    def __init__(self, config: Config) -> None:
        self._params = params = config.pipeline.image
        self._planning = config.planning
        path = model_path(config)
        try:
            self.detector = ImageDetector(path, threads=params.threads,
                                          foreground_min=params.foreground_min,
                                          centre_min=params.centre_min,
                                          min_pixels=params.min_mask_pixels,
                                          boxes=params.boxes,
                                          peak_window_px=params.peak_window)
        except CardError as exc:
            raise ConfigError(f"config key pipeline.image.model: {exc}") from None
        self.model_path = path

    @property
    def model_info(self) -> dict[str, str]:
        card = self.detector.card
        return {"name": card.name, "sha256": card.sha256, "format": card.format,
                "path": str(self.model_path)}

    def segment(self, cloud: FusedCloud) -> Segmentation:
        """Labels per cloud point, rocks nearest the camera first, their aims and order."""
        started = time.perf_counter()
        points = np.asarray(cloud.points_m, dtype=np.float64).reshape(-1, 3)
        labels = np.full(len(points), -1, dtype=np.int32)
        lifted: list[_Lifted] = []
        inference_ms = 0.0
        for index, name in enumerate(cloud.sensors):
            view = cloud.views.get(name)
            if view is None or cloud.source is None:
                continue
            before = time.perf_counter()
            found = self.detector.detect(view.picture)
            inference_ms += (time.perf_counter() - before) * 1e3
            mine = np.flatnonzero(cloud.source[:, 0] == index)
            lifted.extend(self._lift(found, mine, cloud.source[mine, 1],
                                     view.picture.shape[1], view.depth_m.reshape(-1)))
        lifted.sort(key=lambda rock: rock.depth_m)
        rocks, aims, keys = [], {}, {}
        for rock_id, rock in enumerate(lifted):
            labels[rock.indices] = rock_id
            members = points[rock.indices]
            if self._params.centroid == "robust":
                centroid = np.median(members, axis=0)
            else:
                centroid = points[rock.centre_index].copy()
            rocks.append(Rock(id=rock_id, centroid_m=centroid, extent_m=np.ptp(members, axis=0),
                              n_points=len(rock.indices), point_indices=rock.indices))
            keys[rock_id] = rock.depth_m
            if self._params.break_point == "centroid":
                aims[rock_id] = self._aim(members, centroid)
        now = time.perf_counter()
        timing = {"inference": inference_ms,
                  "lifting": (now - started) * 1e3 - inference_ms,
                  "total": (now - started) * 1e3}
        return Segmentation(labels, rocks, cloud.normals, timing,
                            aims=aims if self._params.break_point == "centroid" else None,
                            order_keys=keys if self._params.order == "depth" else None)

    def _lift(self, found: Detections, mine: np.ndarray, pixels: np.ndarray, width: int,
              depth_m: np.ndarray) -> list[_Lifted]:
        """Each box's rock among one sensor's cloud points (`mine`, at `pixels`)."""
        rows, cols = pixels // width, pixels % width
        depth = depth_m[pixels]
        finite = np.isfinite(depth)
        if self._params.lift == "mask":
            instance = detection_at(found, rows, cols)
            inside = [np.flatnonzero(finite & (instance == k)) for k in range(len(found.boxes))]
        else:
            inside = [np.flatnonzero(finite & (cols >= x0) & (cols < x1) & (rows >= y0)
                                     & (rows < y1)) for x0, y0, x1, y1 in found.boxes]
        nearest_first = sorted(range(len(inside)), key=lambda k: (
            float(np.median(depth[inside[k]])) if len(inside[k]) else np.inf, k))
        taken = np.zeros(len(mine), dtype=bool)
        out = []
        for k in nearest_first:
            free = inside[k][~taken[inside[k]]]
            run = free[dominant_depth_run(depth[free], self._params.depth_gap_m)]
            if len(run) < MIN_ROCK_POINTS:
                continue
            taken[run] = True
            x0, y0, x1, y1 = found.boxes[k]
            centre = np.argmin((cols[run] + 0.5 - (x0 + x1) / 2) ** 2
                               + (rows[run] + 0.5 - (y0 + y1) / 2) ** 2)
            out.append(_Lifted(mine[run], float(np.median(depth[run])),
                               int(mine[run[centre]])))
        return out

    def _aim(self, members: np.ndarray, centroid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The break point and normal at `centroid`: the RANSAC plane of the rock's
        `normal_points` points nearest it (Niu et al. 2019: a k-d tree's 1000)."""
        count = min(self._params.normal_points, len(members))
        distance = ((members - centroid) ** 2).sum(axis=1)
        nearest = members[np.argpartition(distance, count - 1)[:count]]
        normal, offset, _ = ransac_plane(nearest, self._planning.ransac_distance_m,
                                         self._planning.ransac_iterations)
        point = np.asarray(centroid, dtype=np.float64).copy()
        if normal[2] >= _MIN_PLANE_NZ:
            point[2] = -(normal[0] * point[0] + normal[1] * point[1] + offset) / normal[2]
        return point, normal
