"""Small ONNX models the BEV tests build and export themselves (torch), no download.

`edge_model`: an `edge`-format model whose outputs are fixed planes (plus 0 x the input,
so the graph reads its input): foreground where `foreground` is set, a heatmap peak at
each of `centres`, offsets pointing every pixel at the nearest centre, and with
`boundary` the fifth, instance-boundary plane (its card then names five outputs), with
`distance` as well the sixth, interior-distance plane.
`ultralytics_seg_model`: the two outputs of an Ultralytics YOLO segmentation export
(1 x (4 + classes + M) x N boxes with class scores and mask coefficients, 1 x M x h x w
prototypes at a quarter of the input), with one candidate per given box whose mask is
prototype k = the box's region.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge.learning.card import write_card
from edge.learning.trainer import export_onnx


class _Fixed(nn.Module):
    def __init__(self, *outputs: np.ndarray) -> None:
        super().__init__()
        for index, value in enumerate(outputs):
            self.register_buffer(f"out{index}", torch.from_numpy(value.astype(np.float32)))
        self.count = len(outputs)

    def forward(self, image: torch.Tensor):  # noqa: ANN201
        touch = image.mean() * 0.0
        outs = tuple(getattr(self, f"out{i}") + touch for i in range(self.count))
        return outs if self.count > 1 else outs[0]


def edge_planes(instances: np.ndarray, centres: list[tuple[int, int]],
                offset_scale_px: float, boundary: np.ndarray | None = None,
                distance: np.ndarray | None = None) -> np.ndarray:
    """1 x 4 x H x W planes: foreground where `instances` >= 0, a peak at each centre
    (row, col), offsets from each instance pixel to its instance's centre; with
    `boundary` (H x W bool) 1 x 5 x H x W, the boundary logit high there; with `distance`
    (H x W, 0..1; needs `boundary`) 1 x 6 x H x W, its logit sixth."""
    rows, cols = instances.shape
    count = 4 if boundary is None else 5 if distance is None else 6
    planes = np.zeros((1, count, rows, cols), dtype=np.float32)
    if boundary is not None:
        planes[0, 4] = np.where(boundary, 10.0, -10.0)
    if boundary is not None and distance is not None:
        share = np.clip(distance, 1e-4, 1 - 1e-4)
        planes[0, 5] = np.log(share / (1 - share))
    planes[0, 0] = np.where(instances >= 0, 10.0, -10.0)
    planes[0, 1] = -10.0
    rr, cc = np.nonzero(instances >= 0)
    centre = np.array(centres, dtype=np.float64)[instances[rr, cc]]
    planes[0, 2, rr, cc] = (centre[:, 0] - rr) / offset_scale_px
    planes[0, 3, rr, cc] = (centre[:, 1] - cc) / offset_scale_px
    for r, c in centres:
        planes[0, 1, r, c] = 10.0
    return planes


def edge_model(path: Path, planes: np.ndarray, *, metres_per_pixel: float,
               channels: tuple[str, ...] = ("height", "intensity", "density"),
               offset_scale_px: float = 32.0, dynamic: bool = False) -> Path:
    rows, cols = planes.shape[2:]
    export_onnx(_Fixed(planes), torch.zeros(1, len(channels), rows, cols), path,
                dynamic_size=False)
    write_card(path, {
        "name": path.stem, "task": "bev-instance", "format": "edge",
        "input": {"channels": list(channels), "height": rows, "width": cols,
                  "metres_per_pixel": metres_per_pixel, "dynamic_size": dynamic,
                  "multiple": 1},
        "outputs": ["foreground", "centre", "offset_row", "offset_col",
                    "boundary", "distance"][:planes.shape[1]],
        "offset_scale_px": offset_scale_px, "classes": ["rock"],
        "trained": {"data": "none: fixed outputs for a test", "seed": 0, "epochs": 0,
                    "date": "2026-01-01"}})
    return path


def ultralytics_seg_model(path: Path, size: tuple[int, int],
                          boxes: list[tuple[int, int, int, int]], *,
                          metres_per_pixel: float, scores: list[float] | None = None,
                          candidates: int = 16) -> Path:
    """`boxes` as (x0, y0, x1, y1) input pixels, x1/y1 exclusive, multiples of 4."""
    height, width = size
    masks = len(boxes)
    classes = 1
    scores = scores or [0.9] * masks
    out0 = np.zeros((1, 4 + classes + masks, candidates), dtype=np.float32)
    protos = np.full((1, masks, height // 4, width // 4), -8.0, dtype=np.float32)
    for k, (x0, y0, x1, y1) in enumerate(boxes):
        out0[0, :4, k] = [(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0]
        out0[0, 4, k] = scores[k]
        out0[0, 5 + k, k] = 1.0
        protos[0, k, y0 // 4:y1 // 4, x0 // 4:x1 // 4] = 8.0
    export_onnx(_Fixed(out0, protos), torch.zeros(1, 3, height, width), path,
                output_names=("output0", "output1"), input_name="images", dynamic_size=False)
    write_card(path, {
        "name": path.stem, "task": "bev-instance", "format": "ultralytics-seg",
        "input": {"name": "images", "channels": ["height", "intensity", "density"],
                  "height": height, "width": width, "metres_per_pixel": metres_per_pixel},
        "classes": ["rock"],
        "trained": {"data": "none: fixed outputs for a test", "seed": 0, "epochs": 0,
                    "date": "2026-01-01"}})
    return path
