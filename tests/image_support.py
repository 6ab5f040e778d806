"""Small image-detector ONNX models the image pipeline's tests build themselves (torch):
fixed `edge` planes (`bev_support.edge_planes`) for given instances, with an
`image-detect` card."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from bev_support import _Fixed, edge_planes

from edge.learning.card import write_card
from edge.learning.image_data import box_targets
from edge.learning.trainer import export_onnx


def image_model(path: Path, instances: np.ndarray, *, offset_scale_px: float = 32.0,
                boxes: np.ndarray | None = None) -> Path:
    """A detector whose outputs are `instances` (h x w, -1 none, 0.. rocks) as planes,
    each instance's centre at the mean of its pixels; with `boxes` (K x 4, x0 y0 x1 y1 in
    model pixels) also box planes voting for them."""
    count = int(instances.max()) + 1
    centres = []
    for k in range(count):
        rows, cols = np.nonzero(instances == k)
        centres.append((int(round(rows.mean())), int(round(cols.mean()))))
    planes = edge_planes(instances, centres, offset_scale_px)
    outputs = ["foreground", "centre", "offset_row", "offset_col"]
    if boxes is not None:
        distances = box_targets(instances, boxes)
        planes = np.concatenate([planes, np.log(np.maximum(distances, 1e-3))[None]], axis=1)
        outputs += ["box_left", "box_top", "box_right", "box_bottom"]
    rows, cols = instances.shape
    export_onnx(_Fixed(planes), torch.zeros(1, 1, rows, cols), path, dynamic_size=False)
    write_card(path, {
        "name": path.stem, "task": "image-detect", "format": "edge",
        "input": {"channels": ["grey"], "height": rows, "width": cols},
        "outputs": outputs,
        "offset_scale_px": offset_scale_px, "classes": ["rock"],
        "trained": {"data": "none: fixed outputs for a test", "seed": 0, "epochs": 0,
                    "date": "2026-01-01"}})
    return path
