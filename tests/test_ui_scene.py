"""The operator's view of a plan: height map, outlines, the rendered picture."""

from __future__ import annotations

import cv2
import numpy as np

from edge.config import GrateConfig
from edge.model import Plan, Rock, Target
from edge.ui.render import SCALE, png_bytes, render_view
from edge.ui.scene import build_scene, height_map, outline_xy, scene_json

GRATE = GrateConfig(x_range=(-1.0, 1.0), y_range=(-0.5, 0.5))


def _square_rock(centre_x: float, centre_y: float, half_m: float, top_m: float,
                 rock_id: int, first_index: int) -> tuple[np.ndarray, Rock]:
    xs, ys = np.meshgrid(np.linspace(centre_x - half_m, centre_x + half_m, 21),
                         np.linspace(centre_y - half_m, centre_y + half_m, 21))
    points = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, top_m)], axis=1)
    rock = Rock(id=rock_id, centroid_m=np.array([centre_x, centre_y, top_m / 2]),
                extent_m=np.array([2 * half_m, 2 * half_m, top_m]), n_points=len(points),
                point_indices=np.arange(first_index, first_index + len(points)))
    return points.astype(np.float32), rock


def _plan() -> tuple[np.ndarray, Plan]:
    big_points, big = _square_rock(-0.5, 0.0, 0.3, 0.6, 0, 0)
    small_points, small = _square_rock(0.6, 0.2, 0.1, 0.2, 1, len(big_points))
    target = Target(rock_id=0, break_point_m=np.array([-0.5, 0.0, 0.6]),
                    normal=np.array([0.0, 0.6, 0.8]), difficulty=2.5, order=0)
    plan = Plan(frame_set_id=7, timestamp_s=1.0, rocks=[big, small], oversize=[True, False],
                targets=[target], plan_id=3)
    return np.concatenate([big_points, small_points]), plan


def test_height_map_keeps_the_highest_point_of_each_cell_north_up() -> None:
    points = np.array([[-0.95, 0.45, 0.1], [-0.95, 0.45, 0.3], [0.95, -0.45, 0.2],
                       [5.0, 0.0, 9.0], [np.nan, 0.0, 1.0]])
    grid = height_map(points, (-1.0, 1.0), (-0.5, 0.5), 0.1)
    assert grid.shape == (10, 20)
    assert grid[0, 0] == np.float32(0.3)  # high y is row 0, low x column 0
    assert grid[9, 19] == np.float32(0.2)
    assert np.isnan(grid).sum() == grid.size - 2  # the point off the grate and NaN dropped


def test_outline_is_the_convex_hull_seen_from_above() -> None:
    points, _ = _square_rock(0.0, 0.0, 0.3, 0.5, 0, 0)
    outline = np.array(outline_xy(points))
    assert len(outline) == 4
    assert np.allclose(sorted(map(tuple, np.abs(outline))), [(0.3, 0.3)] * 4, atol=1e-4)


def test_scene_json_lists_every_rock_and_the_targets_in_strike_order() -> None:
    points, plan = _plan()
    body = scene_json(build_scene(points, plan, GRATE, 0.01))
    assert body["frame_id"] == 7 and body["plan_id"] == 3
    assert [rock["oversize"] for rock in body["rocks"]] == [True, False]
    assert [target["order"] for target in body["targets"]] == [0]
    assert body["targets"][0]["difficulty"] == 2.5


def test_rendered_view_marks_the_oversize_rock_in_red_and_numbers_its_target() -> None:
    points, plan = _plan()
    scene = build_scene(points, plan, GRATE, 0.01)
    image = cv2.imdecode(np.frombuffer(png_bytes(render_view(scene)), np.uint8),
                         cv2.IMREAD_COLOR)
    assert image.shape == (100 * SCALE, 200 * SCALE, 3)
    # the oversize outline's left edge at x = -0.8 m, red; the small rock's at x = 0.5 m, green
    left_edge = image[100, int(0.2 / 0.01 * SCALE)]
    small_edge = image[int(0.3 / 0.01 * SCALE), int(1.5 / 0.01 * SCALE)]
    assert left_edge[2] > 200 and left_edge[1] < 80
    assert small_edge[1] > 200 and small_edge[2] < 120
    target_px = image[100, int(0.5 / 0.01 * SCALE) + 8]  # white disc around the break point
    assert target_px.min() > 200
