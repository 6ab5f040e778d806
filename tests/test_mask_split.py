"""Parting the `bev` model's masks along the boundary plane where the heights say two
rocks (`edge.perception.mask_split`)."""

from __future__ import annotations

import numpy as np

from edge.perception.mask_split import split_masks

ROWS, COLS = 20, 40


def _dome(centre_col: float, radius_px: float, top_m: float) -> np.ndarray:
    rows, cols = np.mgrid[0:ROWS, 0:COLS]
    distance = np.hypot(rows - 10.0, cols - centre_col) / radius_px
    return top_m * (1.0 - np.minimum(distance, 1.0) ** 2)


def _ridge(col: int) -> np.ndarray:
    """Boundary logits: high on columns `col` and `col` + 1, low elsewhere."""
    logit = np.full((ROWS, COLS), -5.0)
    logit[:, col:col + 2] = 5.0
    return logit


def _split(instances: np.ndarray, boundary: np.ndarray, heights: np.ndarray) -> np.ndarray:
    return split_masks(instances, boundary, heights, boundary_max=0.5, min_fit_ratio=1.3)


def test_a_mask_over_two_domes_parts_along_the_boundary_between_them() -> None:
    instances = np.full((ROWS, COLS), -1, dtype=np.int32)
    instances[2:18, 2:38] = 0
    heights = np.maximum(_dome(10.0, 9.0, 0.4), _dome(29.0, 9.0, 0.3))
    out = _split(instances, _ridge(19), heights)
    assert sorted(np.unique(out[instances >= 0]).tolist()) == [0, 1]
    left, right = out[10, 5], out[10, 34]
    assert left != right
    assert (out[2:18, 2:19] == left).all() and (out[2:18, 21:38] == right).all()
    assert (out[instances < 0] == -1).all()


def test_one_smooth_dome_stays_one_mask_across_a_boundary_ridge() -> None:
    instances = np.full((ROWS, COLS), -1, dtype=np.int32)
    instances[2:18, 2:38] = 0
    rows, cols = np.mgrid[0:ROWS, 0:COLS]
    heights = 0.5 - 0.0004 * (cols - 20.0) ** 2 - 0.001 * (rows - 10.0) ** 2
    assert np.array_equal(_split(instances, _ridge(19), heights), instances)


def test_pieces_of_a_mask_that_do_not_touch_stay_together() -> None:
    instances = np.full((ROWS, COLS), -1, dtype=np.int32)
    instances[2:18, 2:16] = 0
    instances[2:18, 24:38] = 0  # the same mask, cut off by pixels without points
    heights = np.maximum(_dome(9.0, 8.0, 0.4), _dome(31.0, 8.0, 0.2))
    assert np.array_equal(_split(instances, np.full((ROWS, COLS), -5.0), heights), instances)


def test_other_masks_keep_their_numbers_and_new_parts_come_after_them() -> None:
    instances = np.full((ROWS, COLS), -1, dtype=np.int32)
    instances[0:2, 0:40] = 0  # a flat strip across the ridge: one surface
    instances[2:18, 2:38] = 1
    instances[18:20, 0:40] = 2
    heights = np.maximum(_dome(10.0, 9.0, 0.4), _dome(29.0, 9.0, 0.3))
    out = _split(instances, _ridge(19), heights)
    assert (out[0:2] == 0).all() and (out[18:20] == 2).all()
    assert {int(out[10, 5]), int(out[10, 34])} == {1, 3}
