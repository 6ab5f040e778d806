"""The `bev` pipeline (Kern et al. 2024): BEV image -> instance masks -> rocks.

    fused cloud -> `bev.project` (height, intensity, density; the inverse point map)
                -> ONNX model (onnxruntime, one session for the process's life)
                -> instance map (`instance_decode`, by the card's `format`; an `edge`
                   model's by centres and offsets, or by its boundary plane or its
                   interior-distance plane when `[pipeline.bev] grouping` says so;
                   "auto", the default: by the distance plane when the model has one)
                -> each point takes its pixel's instance, or below the pixel's top
                   layer and on a mask's edge pixels the nearest placed point's, or
                   none when it lies alone in 3-D (`mask_refine`)
                -> rocks (`centroids`: the mean, V2 or V1)

The model is the shipped one (`edge/models/bev.onnx`) unless `[pipeline.bev] model`
names another; its card (`NAME.card.json`) must match the file's SHA-256 and fit what
the projection makes (channels, pixel size, image size, classes), else the pipeline
refuses to start with one line naming the file. The image covers
`[pipeline.bev] fwd_range_m` x `side_range_m` (default the grate) at the card's pixel
size; a fully convolutional model gets it zero-padded to its size multiple.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from edge.config import Config, ConfigError
from edge.learning.card import CardError, ModelCard, check_input, cpu_session, read_card
from edge.model import FusedCloud, Rock, Segmentation
from edge.perception.bev import CHANNELS, grid_from_config, project
from edge.perception.centroids import rocks_mean, rocks_v1, rocks_v2
from edge.perception.instance_decode import (
    BOUNDARY_OUTPUTS,
    DISTANCE_OUTPUTS,
    EDGE_OUTPUTS,
    decode_edge,
    decode_edge_boundaries,
    decode_edge_distance,
    decode_ultralytics_seg,
)
from edge.perception.mask_refine import refine_labels
from edge.perception.mask_split import split_masks

SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "models" / "bev.onnx"
CLASSES = ("rock",)
#: the output planes an `edge`-format card may name
EDGE_FORMATS = (EDGE_OUTPUTS, BOUNDARY_OUTPUTS, DISTANCE_OUTPUTS)


def model_path(config: Config) -> Path:
    return Path(config.pipeline.bev.model) if config.pipeline.bev.model else SHIPPED_MODEL


class BevSegmenter:
    """Kern et al.'s BEV instance segmentation with a model run by onnxruntime."""

    name = "bev"

    def __init__(self, config: Config) -> None:
        self._params = params = config.pipeline.bev
        path = model_path(config)
        try:
            card = read_card(path)
            resolution = params.resolution_m or card.input.metres_per_pixel
            if resolution is None:
                raise CardError(f"{path}: card gives no metres_per_pixel; set "
                                f"pipeline.bev.resolution_m")
            self.grid = grid_from_config(config, resolution)
            rows, cols = self.grid.shape
            multiple = card.input.multiple if card.input.dynamic_size else 1
            self._padded = ((rows + multiple - 1) // multiple * multiple,
                            (cols + multiple - 1) // multiple * multiple)
            check_input(card, path, task="bev-instance", channels=CHANNELS,
                        size=self._padded, metres_per_pixel=params.resolution_m,
                        classes=CLASSES)
            if card.format not in ("edge", "ultralytics-seg"):
                raise CardError(f"{path}: format {card.format!r} is not an instance "
                                f"segmentation (edge, ultralytics-seg)")
            if card.format == "edge" and card.offset_scale_px is None:
                raise CardError(f"{path}: an edge-format card needs offset_scale_px")
            if card.format == "edge" and card.outputs not in ((), *EDGE_FORMATS):
                raise CardError(f"{path}: an edge-format card's outputs are "
                                f"{' or '.join(str(list(o)) for o in EDGE_FORMATS)}, not "
                                f"{list(card.outputs)}")
            if (card.format == "edge" and params.grouping == "boundary"
                    and "boundary" not in card.outputs):
                raise CardError(f"{path}: pipeline.bev.grouping = 'boundary' needs a model "
                                f"with the boundary plane (outputs {list(BOUNDARY_OUTPUTS)})")
            if (card.format == "edge" and params.grouping == "distance"
                    and card.outputs != DISTANCE_OUTPUTS):
                raise CardError(f"{path}: pipeline.bev.grouping = 'distance' needs a model "
                                f"with the interior-distance plane (outputs "
                                f"{list(DISTANCE_OUTPUTS)})")
        except CardError as exc:
            raise ConfigError(f"config key pipeline.bev.model: {exc}") from None
        self.card: ModelCard = card
        #: how an `edge` model's pixels group: "auto" is "distance" for a model with
        #: that plane, else "centres"
        self.grouping = params.grouping
        if params.grouping == "auto":
            self.grouping = "distance" if card.outputs == DISTANCE_OUTPUTS else "centres"
        self.model_path = path
        try:
            self._session = cpu_session(path, params.threads)
        except CardError as exc:
            raise ConfigError(f"config key pipeline.bev.model: {exc}") from None
        self._input = self._session.get_inputs()[0].name

    @property
    def model_info(self) -> dict[str, str]:
        """What the metrics and the detect JSON say about the model."""
        return {"name": self.card.name, "sha256": self.card.sha256,
                "format": self.card.format, "path": str(self.model_path)}

    def points_labels(self, points_m: np.ndarray, instances: np.ndarray,
                      pixel_of_point: np.ndarray, top_point: np.ndarray) -> np.ndarray:
        """Per point the instance of its pixel in `instances` (H x W, -1 none), refined in
        3-D as `[pipeline.bev] refine_*` say (`mask_refine`)."""
        params = self._params
        labels = np.full(len(points_m), -1, dtype=np.int32)
        inside = pixel_of_point >= 0
        labels[inside] = instances.reshape(-1)[pixel_of_point[inside]]
        return refine_labels(points_m, labels, pixel_of_point, top_point,
                             depth_m=params.refine_depth_m, cell_m=params.refine_cell_m,
                             instances=instances if params.refine_edges else None,
                             min_neighbours=params.min_neighbours)

    def rocks(self, points_m: np.ndarray, labels: np.ndarray) -> list[Rock]:
        """Rocks of per-point `labels` (renumbered in place) by `[pipeline.bev] centroids`."""
        params = self._params
        if params.centroids == "v1":
            labelled = labels >= 0
            labels[labelled] = np.unique(labels[labelled], return_inverse=True)[1]
            return rocks_v1(points_m, labels)
        if params.centroids == "v2":
            return rocks_v2(points_m, labels, neighbors=params.sor_neighbors,
                            std_ratio=params.sor_std_ratio, max_points=params.sor_max_points)
        return rocks_mean(points_m, labels)

    def segment(self, cloud: FusedCloud) -> Segmentation:
        """Labels per cloud point, rocks (largest first), the cloud's normals, timings."""
        timing: dict[str, float] = {}
        started = last = time.perf_counter()
        points = np.asarray(cloud.points_m, dtype=np.float64).reshape(-1, 3)
        bev = project(points, self.grid, intensity=cloud.intensity,
                      channels=self.card.input.channels)
        now = time.perf_counter()
        timing["bev_projection"], last = (now - last) * 1e3, now
        rows, cols = self.grid.shape
        batch = np.zeros((1, len(bev.channels), *self._padded), dtype=np.float32)
        batch[0, :, :rows, :cols] = bev.image
        outputs = self._session.run(None, {self._input: batch})
        now = time.perf_counter()
        timing["inference"], last = (now - last) * 1e3, now
        occupied = bev.counts > 0
        params = self._params
        if self.card.format == "edge" and self.grouping == "boundary":
            instances = decode_edge_boundaries(outputs[0][0], occupied,
                                               foreground_min=params.foreground_min,
                                               boundary_max=params.boundary_max,
                                               min_pixels=params.min_mask_pixels)
        elif self.card.format == "edge" and self.grouping == "distance":
            instances = decode_edge_distance(outputs[0][0], occupied,
                                             foreground_min=params.foreground_min,
                                             distance_min=params.distance_min,
                                             min_pixels=params.min_mask_pixels)
        elif self.card.format == "edge":
            instances = decode_edge(outputs[0][0], occupied,
                                    foreground_min=params.foreground_min,
                                    centre_min=params.centre_min,
                                    offset_scale_px=float(self.card.offset_scale_px or 1.0),
                                    min_pixels=params.min_mask_pixels)
            if "boundary" in self.card.outputs and math.isfinite(params.split_min_fit_ratio):
                boundary = outputs[0][0][self.card.outputs.index("boundary"), :rows, :cols]
                instances = split_masks(instances, boundary, bev.xyz_maps(points)[2],
                                        boundary_max=params.boundary_max,
                                        min_fit_ratio=params.split_min_fit_ratio)
        else:
            instances = decode_ultralytics_seg(
                outputs[0], outputs[1], self._padded, score_min=params.score_min,
                classes=len(self.card.classes), min_pixels=params.min_mask_pixels)
            instances = instances[:rows, :cols].copy()
            instances[~occupied] = -1
        labels = self.points_labels(points, instances, bev.pixel_of_point, bev.top_point)
        rocks = self.rocks(points, labels)
        now = time.perf_counter()
        timing["mapping"] = (now - last) * 1e3
        timing["total"] = (now - started) * 1e3
        return Segmentation(labels, rocks, cloud.normals, timing)
