"""BEV training samples: the projected image and its instance map, and the targets the
`edge` model format learns (foreground, instance-centre heatmap, offsets to the centre).

The instance of a pixel is the simulator's truth id of its highest point (what a view
from above sees); pixels whose top is dust, a flying pixel or nothing are background.
An instance's centre is the mean of its pixels' centres. The heatmap is a Gaussian of
`CENTRE_SIGMA_M` around each centre (the peak 1 exactly at the centre pixel); offsets
are (row, col) from a pixel to its instance's centre, in pixels over `OFFSET_SCALE_PX`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.config import Config
from edge.learning.scenes import SceneSpec, make_scene
from edge.perception.bev import BevGrid, project

CENTRE_SIGMA_M = 0.045
OFFSET_SCALE_PX = 32.0
#: output planes of an `edge`-format BEV model, in order
EDGE_OUTPUTS = ("foreground", "centre", "offset_row", "offset_col")


@dataclass(frozen=True)
class BevSample:
    image: np.ndarray  # C x H x W float32
    instances: np.ndarray  # H x W int32, -1 background, 0.. instance


def instance_map(top_point: np.ndarray, truth_ids: np.ndarray) -> np.ndarray:
    """H x W instance indices 0..K-1 (by first appearance of their truth id), -1 none."""
    occupied = top_point >= 0
    ids = np.full(top_point.shape, -1, dtype=np.int64)
    ids[occupied] = truth_ids[top_point[occupied]]
    out = np.full(top_point.shape, -1, dtype=np.int32)
    valid = ids >= 0
    _, inverse = np.unique(ids[valid], return_inverse=True)
    out[valid] = inverse.astype(np.int32)
    return out


def targets(instances: np.ndarray, resolution_m: float) -> np.ndarray:
    """4 x H x W float32: foreground, heatmap, offset row, offset col (EDGE_OUTPUTS)."""
    rows, cols = instances.shape
    out = np.zeros((4, rows, cols), dtype=np.float32)
    out[0] = instances >= 0
    sigma = max(CENTRE_SIGMA_M / resolution_m, 1.0)
    reach = int(np.ceil(3 * sigma))
    count = int(instances.max()) + 1 if instances.size else 0
    rr, cc = np.nonzero(instances >= 0)
    labels = instances[rr, cc]
    if count == 0:
        return out
    sizes = np.bincount(labels, minlength=count)
    centre_r = np.bincount(labels, weights=rr, minlength=count) / np.maximum(sizes, 1)
    centre_c = np.bincount(labels, weights=cc, minlength=count) / np.maximum(sizes, 1)
    out[2, rr, cc] = (centre_r[labels] - rr) / OFFSET_SCALE_PX
    out[3, rr, cc] = (centre_c[labels] - cc) / OFFSET_SCALE_PX
    for k in range(count):
        if sizes[k] == 0:
            continue
        r0, c0 = int(round(centre_r[k])), int(round(centre_c[k]))
        top, bottom = max(r0 - reach, 0), min(r0 + reach + 1, rows)
        left, right = max(c0 - reach, 0), min(c0 + reach + 1, cols)
        if top >= bottom or left >= right:
            continue
        yy, xx = np.mgrid[top:bottom, left:right]
        blob = np.exp(-((yy - r0) ** 2 + (xx - c0) ** 2) / (2 * sigma * sigma))
        out[1, top:bottom, left:right] = np.maximum(out[1, top:bottom, left:right], blob)
    return out


def simulated_samples(config: Config, grid: BevGrid, channels: tuple[str, ...],
                      spec: SceneSpec, seed: int, indices: range,
                      progress: bool = False) -> list[BevSample]:
    """One sample per scene index, rendered, fused and projected."""
    from tqdm import tqdm

    samples = []
    for index in tqdm(indices, desc="scenes", unit="scene", disable=not progress,
                      mininterval=2.0):
        scene = make_scene(config, spec, seed, index)
        cloud = scene.cloud
        bev = project(cloud.points_m, grid, intensity=cloud.intensity, channels=channels)
        truth = (cloud.truth_ids if cloud.truth_ids is not None
                 else np.full(len(cloud.points_m), -1, dtype=np.int32))
        samples.append(BevSample(bev.image, instance_map(bev.top_point, truth)))
    return samples
