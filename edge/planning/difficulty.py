"""A dimensionless break difficulty; below 10 typical, above 10 challenging.

Lampinen & Mattila 2021 name three cues and leave the formula open:
- the size of the flat patch at the break point: a small patch means a sharp
  rock and an exact aim;
- the height over the horizontal cross-section: a tall, narrow rock topples
  rather than breaks;
- the horizontal distance from the break point to the rock's centroid: a blow
  far off the centre tips a rock that is poorly supported under it.

Each cue is made dimensionless with the footprint's length scale
s = sqrt(footprint area A):

    difficulty = w_patch  * clip(sqrt(A / patch_area), 1, cap)
               + w_slender * height / s
               + w_offset  * |break_xy - centroid_xy| / s

A rock without a flat patch scores the cap. With the default weights (2, 4,
8, cap 5) a flat-topped cube scores 2 + 4 = 6, a slab 0.9 x 0.8 x 0.3 m 3.4,
a pillar 0.6 x 0.6 x 1.4 m 11.4, a pyramid 0.8 m wide and 0.6 m high 13.1,
and a wedge whose only flat patch is a shelf at its low edge 11.3. On the
simulator's blasted rocks, single rocks score 5.6 to 12 (median about 8.5).
"""

from __future__ import annotations

import math

import numpy as np

from edge.config import PlanningConfig
from edge.planning.geometry import RockShape


def break_difficulty(
    shape: RockShape, patch_area_m2: float, break_point_m: np.ndarray, config: PlanningConfig
) -> float:
    """The difficulty of striking `shape` at `break_point_m` on a flat patch of that area."""
    area = shape.footprint_area_m2
    scale = math.sqrt(area)
    if patch_area_m2 > 0:
        patch_term = min(max(math.sqrt(area / patch_area_m2), 1.0), config.difficulty_patch_cap)
    else:
        patch_term = config.difficulty_patch_cap
    slender = shape.height_m / scale
    offset = float(np.linalg.norm(break_point_m[:2] - shape.footprint_centroid_xy_m)) / scale
    return (
        config.difficulty_patch_weight * patch_term
        + config.difficulty_slender_weight * slender
        + config.difficulty_offset_weight * offset
    )
