"""Break point on the largest upward flat patch (Lampinen & Mattila 2021), RANSAC normal."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from mesh_support import SLOPED_PROFILE_XZ, box, prism

from edge.config import PlanningConfig
from edge.planning.break_point import find_break_point
from edge.planning.ransac import ransac_plane

CONFIG = PlanningConfig()


def _sample(mesh: o3d.geometry.TriangleMesh, points: int = 30000) -> tuple[np.ndarray, np.ndarray]:
    """Visible surface points (no bottom face) and their exact face normals."""
    o3d.utility.random.seed(3)
    cloud = mesh.sample_points_uniformly(points, use_triangle_normal=True)
    xyz, normals = np.asarray(cloud.points), np.asarray(cloud.normals)
    keep = xyz[:, 2] > 0.005
    return xyz[keep], normals[keep]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cosine = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


@pytest.mark.parametrize("with_normals", [True, False], ids=["given-normals", "estimated"])
def test_break_point_on_a_box_top_is_the_top_face_centroid_with_vertical_normal(with_normals):
    points, normals = _sample(box((0.8, 0.6, 0.5), (0.3, -0.2)))
    spot = find_break_point(points, normals if with_normals else None, CONFIG)
    np.testing.assert_allclose(spot.point_m, (0.3, -0.2, 0.5), atol=0.005)
    assert _angle_deg(spot.normal, np.array([0.0, 0.0, 1.0])) < 1.0
    assert not spot.hard
    assert spot.patch_area_m2 == pytest.approx(0.48, rel=0.25)


def test_rock_with_a_sloped_top_gets_the_flat_patch_not_the_peak():
    # a plateau at 0.4 m for x in [0, 0.4], then a 37 degree slope up to a 0.7 m ridge
    mesh = prism(SLOPED_PROFILE_XZ, depth_m=0.8)
    points, normals = _sample(mesh)
    spot = find_break_point(points, None, CONFIG)
    np.testing.assert_allclose(spot.point_m, (0.2, 0.4, 0.4), atol=0.03)
    assert _angle_deg(spot.normal, np.array([0.0, 0.0, 1.0])) < 2.0
    assert not spot.hard


def test_pyramid_without_a_flat_patch_is_hard_and_aimed_at_its_top():
    vertices = [(0, 0, 0), (0.8, 0, 0), (0.8, 0.8, 0), (0, 0.8, 0), (0.4, 0.4, 0.6)]
    hull = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(vertices, dtype=float)))
    mesh, _ = hull.compute_convex_hull()
    points, normals = _sample(mesh)
    spot = find_break_point(points, normals, CONFIG)
    assert spot.hard
    np.testing.assert_allclose(spot.point_m[:2], (0.4, 0.4), atol=0.04)
    assert spot.point_m[2] > 0.5


def test_break_point_of_an_l_shaped_top_lies_on_the_patch_not_at_its_outside_centroid():
    arm_a = box((0.8, 0.2, 0.4), (0.4, 0.1))
    arm_b = box((0.2, 0.6, 0.4), (0.1, 0.5))
    points, normals = _sample(arm_a + arm_b)
    seam = (np.abs(points[:, 1] - 0.2) < 1e-6) & (points[:, 0] < 0.2) & (points[:, 2] < 0.4 - 1e-6)
    points, normals = points[~seam], normals[~seam]
    spot = find_break_point(points, normals, CONFIG)
    x, y, z = spot.point_m
    on_arm_a = 0.0 <= x <= 0.8 and 0.0 <= y <= 0.2
    on_arm_b = 0.0 <= x <= 0.2 and 0.0 <= y <= 0.8
    assert on_arm_a or on_arm_b
    assert z == pytest.approx(0.4, abs=0.005)


def test_unknown_normals_are_estimated_like_missing_ones():
    points, _ = _sample(box((0.7, 0.7, 0.5)))
    unknown = np.full_like(points, np.nan)
    with_nan = find_break_point(points, unknown, CONFIG)
    without = find_break_point(points, None, CONFIG)
    np.testing.assert_allclose(with_nan.point_m, without.point_m)
    np.testing.assert_allclose(with_nan.normal, without.normal)


def test_partly_unknown_normals_are_planned_from_the_known_ones_without_open3d(monkeypatch):
    # the fused cloud drops normals across depth edges; Open3D would hold the GIL per rock
    import edge.planning.break_point as break_point

    monkeypatch.setattr(break_point, "o3d", None)  # any Open3D use would raise
    points, normals = _sample(box((0.8, 0.6, 0.5), (0.3, -0.2)))
    normals = normals.copy()
    normals[np.random.default_rng(4).random(len(normals)) < 0.6] = np.nan
    spot = find_break_point(points, normals, CONFIG)
    np.testing.assert_allclose(spot.point_m, (0.3, -0.2, 0.5), atol=0.005)
    assert _angle_deg(spot.normal, np.array([0.0, 0.0, 1.0])) < 1.0
    assert not spot.hard


def test_larger_patch_radius_needs_more_area_before_a_patch_counts():
    points, normals = _sample(box((0.6, 0.6, 0.6)))
    strict = PlanningConfig(min_patch_area_m2=1.0)
    assert find_break_point(points, normals, strict).hard
    assert not find_break_point(points, normals, CONFIG).hard


def _noisy_plane(tilt_deg: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A 0.6 m square face tilted about y, 12000 points, normals with 0.2 noise per axis."""
    rng = np.random.default_rng(seed)
    tilt = np.radians(tilt_deg)
    true_normal = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    u = np.array([np.cos(tilt), 0.0, -np.sin(tilt)])
    a, b = rng.uniform(-0.3, 0.3, (2, 12000))
    points = np.outer(a, u) + np.outer(b, (0.0, 1.0, 0.0)) + (0.0, 0.0, 0.5)
    normals = true_normal + rng.normal(0.0, 0.2, (12000, 3))
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_sloped_face_with_noisy_normals_is_not_taken_for_a_flat_patch():
    points, normals = _noisy_plane(30.0, seed=8)
    assert (normals[:, 2] >= CONFIG.flat_normal_z_min).mean() > 0.2  # single normals pass
    spot = find_break_point(points, normals, CONFIG)
    assert spot.hard
    assert spot.patch_area_m2 == 0.0
    assert _angle_deg(spot.normal, np.array([0.5, 0.0, np.sqrt(0.75)])) < 1.0


def test_flat_face_with_noisy_normals_is_still_a_flat_patch():
    points, normals = _noisy_plane(0.0, seed=9)
    assert (normals[:, 2] < CONFIG.flat_normal_z_min).mean() > 0.05  # some single normals fail
    spot = find_break_point(points, normals, CONFIG)
    assert not spot.hard
    assert spot.patch_area_m2 == pytest.approx(0.36, rel=0.1)
    np.testing.assert_allclose(spot.point_m, (0.0, 0.0, 0.5), atol=0.01)


def test_ransac_recovers_the_normal_of_a_tilted_plane_despite_outliers():
    rng = np.random.default_rng(5)
    tilt = np.radians(25.0)
    true_normal = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    u = np.array([np.cos(tilt), 0.0, -np.sin(tilt)])
    v = np.array([0.0, 1.0, 0.0])
    a, b = rng.uniform(-0.1, 0.1, (2, 60))
    plane = np.outer(a, u) + np.outer(b, v) + np.outer(rng.normal(0, 0.002, 60), true_normal)
    outliers = rng.uniform(-0.1, 0.1, (15, 3)) + (0.0, 0.0, 0.08)
    points = np.vstack([plane, outliers]) + (1.0, 2.0, 0.3)
    normal, offset, inliers = ransac_plane(points, distance_m=0.01, iterations=64)
    assert _angle_deg(normal, true_normal) < 1.5
    assert normal[2] > 0
    assert inliers[:60].mean() > 0.95 and inliers[60:].mean() < 0.3
    assert abs(normal @ np.array([1.0, 2.0, 0.3]) + offset) < 0.005


def test_ransac_normal_points_up_whatever_the_point_order():
    rng = np.random.default_rng(6)
    points = np.column_stack([rng.uniform(0, 1, 30), rng.uniform(0, 1, 30), np.full(30, 0.2)])
    normal, _, _ = ransac_plane(points[::-1], distance_m=0.01, iterations=8)
    np.testing.assert_allclose(normal, (0.0, 0.0, 1.0), atol=1e-9)


def test_ransac_needs_three_points():
    with pytest.raises(ValueError, match="at least 3"):
        ransac_plane(np.zeros((2, 3)), distance_m=0.01, iterations=8)


def test_sparse_voxel_grid_gives_the_dense_grids_break_point(monkeypatch):
    # A rock spread over a span too large for a dense cell table is looked up by binary
    # search in its sorted cell codes instead; the answer must not depend on which.
    import edge.planning.break_point as break_point

    points, normals = _sample(prism(SLOPED_PROFILE_XZ, depth_m=0.8))
    dense = find_break_point(points, normals, CONFIG)
    monkeypatch.setattr(break_point, "_DENSE_GRID_CELLS", 0)
    sparse = find_break_point(points, normals, CONFIG)
    np.testing.assert_array_equal(sparse.point_m, dense.point_m)
    np.testing.assert_array_equal(sparse.normal, dense.normal)
    assert (sparse.patch_area_m2, sparse.hard) == (dense.patch_area_m2, dense.hard)


@pytest.mark.parametrize("dense_cells", [4_000_000, 0], ids=["dense", "sparse"])
def test_patch_components_are_single_linkage_groups_within_the_radius(dense_cells):
    from edge.planning import patch_kernels

    rng = np.random.default_rng(8)
    voxel_m, radius_m, reach = 0.02, 0.04, 2
    # clumps of points: some voxels chain into groups, some stand alone
    points = np.concatenate([rng.normal(centre, 0.03, (40, 3))
                             for centre in rng.uniform(-0.3, 0.3, (12, 3))])
    voxel, codes, span, slot = patch_kernels.voxel_index(points, voxel_m, reach, dense_cells)
    centres = np.array([points[voxel == v].mean(axis=0) for v in range(len(codes))])
    members = np.arange(0, len(codes), 2)  # every other voxel, as the flat ones are a subset
    labels = patch_kernels.components(centres[members], members, codes, span, slot, reach,
                                      radius_m**2)
    # brute force: all pairs within the radius, components by repeated relabelling
    close = np.linalg.norm(centres[members][:, None] - centres[members][None], axis=2) <= radius_m
    expected = np.arange(len(members))
    while True:
        lowest = np.where(close, expected[None, :], len(members)).min(axis=1)
        if np.array_equal(lowest, expected):
            break
        expected = np.minimum(expected, lowest)
    _, expected = np.unique(expected, return_inverse=True)
    np.testing.assert_array_equal(labels, expected)
    assert labels.max() > 0  # more than one group: the test can tell groups apart
