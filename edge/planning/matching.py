"""Greedy nearest-first matching of points to points within a radius.

Both the target gate's tracks (`gating.py`) and the watch on rocks that stay
(`staying.py`) follow rocks from one frame set to the next by their centroids. A
rock moves little between frame sets at 30 Hz, less than two rocks' centroids lie
apart, so taking the nearest pairs first (each point used once) suffices for the
few dozen rocks of a grate.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def match_nearest(
    points_m: Sequence[np.ndarray], anchors_m: Sequence[np.ndarray], radius_m: float
) -> dict[int, int]:
    """Point index -> anchor index: pairs taken nearest first, each point and each anchor
    at most once, none further apart than `radius_m` (metres). Equal distances go to
    the lower point index, then the lower anchor index."""
    pairs = sorted(
        (float(np.linalg.norm(np.asarray(point) - np.asarray(anchor))), point_index,
         anchor_index)
        for point_index, point in enumerate(points_m)
        for anchor_index, anchor in enumerate(anchors_m)
    )
    matched: dict[int, int] = {}
    used: set[int] = set()
    for distance, point_index, anchor_index in pairs:
        if distance > radius_m:
            break
        if point_index in matched or anchor_index in used:
            continue
        matched[point_index] = anchor_index
        used.add(anchor_index)
    return matched
