"""What the operator sees of one plan: the grate's height map and each rock's outline,
oversize flag and break target, in world XY (metres).

Built from a fused cloud and the plan made from it, on demand (the page and
`/api/view.png` ask at most a few times a second; the perception loop never
pays for it). Pure: no clock, no service state.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from edge.config import GrateConfig
from edge.model import Plan

#: outlines are simplified to this tolerance (metres) to keep the JSON small
OUTLINE_TOLERANCE_M = 0.01


@dataclass(frozen=True, slots=True)
class RockView:
    id: int
    centroid_m: tuple[float, float, float]
    extent_m: tuple[float, float, float]
    n_points: int
    oversize: bool
    outline_xy_m: list[tuple[float, float]]
    oversize_reason: str | None = None  # "size" (the sieve rule), "stayed" (Plan.stayed)


@dataclass(frozen=True, slots=True)
class TargetView:
    rock_id: int
    order: int
    break_point_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    difficulty: float
    hard: bool


@dataclass(frozen=True, slots=True)
class SceneView:
    """One plan as the operator sees it. `height_m` is a (rows, cols) float32 image of the
    highest point per cell, NaN where no point fell; row 0 is the grate's high-y edge
    (north up), column 0 its low-x edge."""

    frame_set_id: int
    plan_id: int
    timestamp_s: float
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    resolution_m: float
    height_m: np.ndarray
    rocks: list[RockView]
    targets: list[TargetView]


def height_map(points_m: np.ndarray, x_range: tuple[float, float],
               y_range: tuple[float, float], resolution_m: float) -> np.ndarray:
    """The highest z per cell of a grid over `x_range` x `y_range` (NaN: no point)."""
    cols = max(1, int(np.ceil((x_range[1] - x_range[0]) / resolution_m)))
    rows = max(1, int(np.ceil((y_range[1] - y_range[0]) / resolution_m)))
    grid = np.full(rows * cols, -np.inf, dtype=np.float32)
    points = np.asarray(points_m, dtype=np.float32).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    col = np.floor((points[:, 0] - x_range[0]) / resolution_m).astype(np.int64)
    row = np.floor((y_range[1] - points[:, 1]) / resolution_m).astype(np.int64)
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    np.maximum.at(grid, row[inside] * cols + col[inside], points[inside, 2])
    grid[np.isneginf(grid)] = np.nan
    return grid.reshape(rows, cols)


def outline_xy(points_m: np.ndarray) -> list[tuple[float, float]]:
    """The convex outline of a rock seen from above, counter-clockwise, simplified."""
    xy = np.asarray(points_m, dtype=np.float32).reshape(-1, 3)[:, :2]
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) < 3:
        return [(float(x), float(y)) for x, y in xy]
    hull = cv2.convexHull(xy.reshape(-1, 1, 2))
    hull = cv2.approxPolyDP(hull, OUTLINE_TOLERANCE_M, closed=True).reshape(-1, 2)
    return [(round(float(x), 4), round(float(y), 4)) for x, y in hull]


def build_scene(points_m: np.ndarray, plan: Plan, grate: GrateConfig,
                resolution_m: float) -> SceneView:
    """The scene of `plan`, made from the fused cloud `points_m` (world frame) it came from;
    rock point indices index `points_m`."""
    rocks = [
        RockView(
            id=int(rock.id),
            centroid_m=_triple(rock.centroid_m),
            extent_m=_triple(rock.extent_m),
            n_points=int(rock.n_points),
            oversize=bool(oversize),
            outline_xy_m=outline_xy(points_m[rock.point_indices]),
            oversize_reason=plan.oversize_reason(index),
        )
        for index, (rock, oversize) in enumerate(zip(plan.rocks, plan.oversize, strict=True))
    ]
    targets = [
        TargetView(rock_id=int(t.rock_id), order=int(t.order),
                   break_point_m=_triple(t.break_point_m), normal=_triple(t.normal),
                   difficulty=round(float(t.difficulty), 3), hard=bool(t.hard))
        for t in sorted(plan.targets, key=lambda t: t.order)
    ]
    return SceneView(
        frame_set_id=int(plan.frame_set_id), plan_id=int(plan.plan_id),
        timestamp_s=float(plan.timestamp_s), x_range=tuple(grate.x_range),
        y_range=tuple(grate.y_range), resolution_m=resolution_m,
        height_m=height_map(points_m, grate.x_range, grate.y_range, resolution_m),
        rocks=rocks, targets=targets)


def scene_json(scene: SceneView) -> dict[str, object]:
    """The scene's rocks and targets as JSON-ready values (the `/api/plan` body's core)."""
    return {
        "frame_id": scene.frame_set_id,
        "plan_id": scene.plan_id,
        "grate": {"x_range": list(scene.x_range), "y_range": list(scene.y_range)},
        "rocks": [
            {"id": r.id, "centroid": list(r.centroid_m), "extent": list(r.extent_m),
             "n_points": r.n_points, "oversize": r.oversize,
             "oversize_reason": r.oversize_reason,
             "outline_xy": [list(p) for p in r.outline_xy_m]}
            for r in scene.rocks
        ],
        "targets": [
            {"rock_id": t.rock_id, "order": t.order, "break_point": list(t.break_point_m),
             "normal": list(t.normal), "difficulty": t.difficulty, "hard": t.hard}
            for t in scene.targets
        ],
    }


def _triple(values: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (round(float(v), 4) for v in np.asarray(values).reshape(3))
    return x, y, z
