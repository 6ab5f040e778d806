"""The break difficulty (typical < 10 < challenging) and the highest-first order."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from edge.config import PlanningConfig
from edge.planning.break_point import find_break_point
from edge.planning.difficulty import break_difficulty
from edge.planning.geometry import RockShape, measure_rock
from edge.planning.order import breaking_order

CONFIG = PlanningConfig()


def _mesh_points(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    o3d.utility.random.seed(4)
    cloud = mesh.sample_points_uniformly(30000, use_triangle_normal=True)
    xyz, normals = np.asarray(cloud.points), np.asarray(cloud.normals)
    keep = xyz[:, 2] > 0.005
    return xyz[keep], normals[keep]


def _box(size_m) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh.create_box(*size_m)


def _hull(vertices) -> o3d.geometry.TriangleMesh:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(vertices, dtype=float)))
    return cloud.compute_convex_hull()[0]


def _difficulty(mesh: o3d.geometry.TriangleMesh) -> float:
    points, normals = _mesh_points(mesh)
    spot = find_break_point(points, normals, CONFIG)
    return break_difficulty(
        measure_rock(points, 0.0, CONFIG.hidden_base_m), spot.patch_area_m2, spot.point_m, CONFIG
    )


def _shape(area_m2: float = 0.36, height_m: float = 0.6) -> RockShape:
    return RockShape(
        length_m=0.6,
        width_m=0.6,
        height_m=height_m,
        footprint_area_m2=area_m2,
        footprint_centroid_xy_m=np.zeros(2),
        top_z_m=height_m,
    )


def test_blocky_boulders_score_typical_and_tall_or_sharp_ones_challenging():
    slab = _difficulty(_box((0.9, 0.8, 0.3)))
    cube = _difficulty(_box((0.7, 0.7, 0.7)))
    pillar = _difficulty(_box((0.6, 0.6, 1.4)))
    pyramid = _difficulty(
        _hull([(0, 0, 0), (0.8, 0, 0), (0.8, 0.8, 0), (0, 0.8, 0), (0.4, 0.4, 0.6)])
    )
    assert slab < cube < 10 < pillar
    assert pyramid > 10
    assert cube == pytest.approx(6.0, abs=0.3)


def test_a_flat_patch_only_at_the_rocks_edge_is_challenging():
    # a wedge rising from a narrow low shelf at x = 0.65..0.8 to a 0.7 m edge at x = 0
    profile = [(0, 0), (0.8, 0), (0.8, 0.15), (0.65, 0.15), (0, 0.7)]
    front = [(x, 0.0, z) for x, z in profile]
    back = [(x, 0.8, z) for x, z in profile]
    n = len(profile)
    triangles = [
        t
        for i in range(n)
        for t in ((i, n + (i + 1) % n, (i + 1) % n), (i, n + i, n + (i + 1) % n))
    ]
    triangles += [t for i in range(1, n - 1) for t in ((0, i, i + 1), (n, n + i + 1, n + i))]
    wedge = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array(front + back, dtype=float)),
        o3d.utility.Vector3iVector(np.array(triangles)),
    )
    assert _difficulty(wedge) > 10


def test_smaller_flat_patch_is_harder():
    centre = np.array([0.0, 0.0, 0.6])
    large = break_difficulty(_shape(), 0.2, centre, CONFIG)
    small = break_difficulty(_shape(), 0.02, centre, CONFIG)
    none = break_difficulty(_shape(), 0.0, centre, CONFIG)
    assert large < small < none


def test_taller_rock_on_the_same_footprint_is_harder():
    centre = np.array([0.0, 0.0, 0.6])
    assert break_difficulty(_shape(height_m=0.4), 0.2, centre, CONFIG) < break_difficulty(
        _shape(height_m=0.9), 0.2, centre, CONFIG
    )


def test_break_point_off_the_centroid_is_harder_in_proportion_to_the_footprint():
    centred = break_difficulty(_shape(), 0.2, np.array([0.0, 0.0, 0.6]), CONFIG)
    off = break_difficulty(_shape(), 0.2, np.array([0.24, 0.18, 0.6]), CONFIG)
    # 0.3 m off a 0.6 m footprint: half the length scale, times the offset weight
    assert off - centred == pytest.approx(CONFIG.difficulty_offset_weight * 0.5)


def test_difficulty_weights_come_from_the_config():
    heavy = PlanningConfig(difficulty_slender_weight=40.0)
    centre = np.array([0.0, 0.0, 0.6])
    assert break_difficulty(_shape(), 0.36, centre, heavy) == pytest.approx(2.0 + 40.0)


def test_highest_rock_goes_first():
    assert breaking_order([0.4, 0.9, 0.6], [1.0, 9.0, 5.0], tie_m=0.05) == [1, 2, 0]


def test_rocks_about_as_high_as_the_highest_go_easiest_first():
    assert breaking_order([0.90, 0.88, 0.60], [9.0, 3.0, 1.0], tie_m=0.05) == [1, 0, 2]


def test_tie_is_measured_from_the_highest_remaining_rock_not_chained():
    # 0.86 is within 0.05 of 0.90 but 0.82 is not, although it is within 0.05 of 0.86
    assert breaking_order([0.90, 0.86, 0.82], [5.0, 4.0, 1.0], tie_m=0.05) == [1, 0, 2]


def test_order_needs_one_difficulty_per_rock():
    with pytest.raises(ValueError, match="one difficulty per rock"):
        breaking_order([0.5, 0.6], [1.0], tie_m=0.05)
