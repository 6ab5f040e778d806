"""Synthetic scenes for the perception tests: boulder-like domes on the grate.

A dome is the upper half of an ellipsoid resting on the bars; the scene is a
height field sampled on a regular grid (the view of a camera straight above),
so it can be handed out as a world-frame cloud or as an organized sensor frame.
"""

from __future__ import annotations

import numpy as np

from edge.geometry import look_at_transform
from edge.model import Frame

#: (centre x, centre y, radius x, radius y, height) of well separated domes, metres
SEPARATE_DOMES = ((-0.8, -0.6, 0.3, 0.25, 0.35), (0.6, -0.5, 0.35, 0.3, 0.4),
                  (0.0, 0.7, 0.4, 0.3, 0.5))


def height_field(domes=SEPARATE_DOMES, spacing_m: float = 0.008, half_m: float = 1.5
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(points H x W x 3, dome id H x W, -1 on the bars) of the scene on a regular grid."""
    axis = np.arange(-half_m, half_m, spacing_m)
    x, y = np.meshgrid(axis, axis)
    z = np.zeros_like(x)
    ids = np.full(x.shape, -1, dtype=np.int32)
    for index, (cx, cy, rx, ry, height) in enumerate(domes):
        inside = 1.0 - ((x - cx) / rx) ** 2 - ((y - cy) / ry) ** 2
        cap = height * np.sqrt(np.clip(inside, 0.0, None))
        higher = (inside > 0) & (cap > z)
        z[higher] = cap[higher]
        ids[higher] = index
    return np.stack([x, y, z], axis=-1), ids


def cloud_points(domes=SEPARATE_DOMES, spacing_m: float = 0.008) -> tuple[np.ndarray, np.ndarray]:
    """World-frame points (N x 3) and their dome ids."""
    points, ids = height_field(domes, spacing_m)
    return points.reshape(-1, 3), ids.reshape(-1)


def overhead_frame(name: str = "top", domes=SEPARATE_DOMES, spacing_m: float = 0.008,
                   height_m: float = 3.0) -> tuple[Frame, np.ndarray]:
    """An organized frame of the scene from a camera at `height_m` looking straight down,
    in that camera's frame, and its sensor -> world transform."""
    transform = look_at_transform(np.array([0.0, 0.0, height_m]), np.zeros(3))
    world, ids = height_field(domes, spacing_m)
    inverse = np.linalg.inv(transform)
    sensor = world.reshape(-1, 3) @ inverse[:3, :3].T + inverse[:3, 3]
    frame = Frame(sensor=name, serial="TEST", seq=0, timestamp_s=1.0,
                  xyz_m=sensor.reshape(world.shape).astype(np.float32),
                  truth_ids=ids)
    return frame, transform
