"""make_plan on synthetic scenes: the Plan contract, and invariance under rigid motion."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mesh_support import SLOPED_PROFILE_XZ, box, prism

from edge.config import load_config
from edge.model import FusedCloud, Plan, Rock, Segmentation
from edge.planning import make_plan

CONFIG = load_config()  # mesh_m = 0.5, top_z = 0


def _sloped(corner_xy) -> o3d.geometry.TriangleMesh:
    """0.8 x 0.8 m: a plateau at 0.4 m on its low-x half, a slope up to 0.7 m on the other."""
    return prism(SLOPED_PROFILE_XZ, depth_m=0.8).translate((corner_xy[0], corner_xy[1], 0.0))


def _scene(meshes, points_per_rock: int = 12000):
    """A fused cloud and its ideal segmentation: one rock per mesh, bottoms hidden."""
    o3d.utility.random.seed(11)
    points, normals, rocks = [], [], []
    start = 0
    for index, mesh in enumerate(meshes):
        cloud = mesh.sample_points_uniformly(points_per_rock, use_triangle_normal=True)
        xyz, nrm = np.asarray(cloud.points), np.asarray(cloud.normals)
        keep = (xyz[:, 2] > 0.005) & (nrm[:, 2] > -0.5)  # the cameras cannot see undersides
        xyz, nrm = xyz[keep], nrm[keep]
        indices = np.arange(start, start + len(xyz))
        start += len(xyz)
        rocks.append(Rock(index, xyz.mean(axis=0), np.ptp(xyz, axis=0), len(xyz), indices))
        points.append(xyz)
        normals.append(nrm)
    all_points, all_normals = np.concatenate(points), np.concatenate(normals)
    labels = np.concatenate([np.full(len(p), i, dtype=np.int32) for i, p in enumerate(points)])
    return all_points, all_normals, rocks, labels


def _plan(points, normals, rocks, labels, **segmentation) -> Plan:
    cloud = FusedCloud(frame_set_id=42, timestamp_s=12.5, points_m=points)
    return make_plan(cloud, Segmentation(labels, rocks, normals, **segmentation), CONFIG)


SCENE = [
    box((0.7, 0.7, 0.6), (-0.8, -0.6)),  # oversize, top at 0.6
    box((1.2, 0.3, 0.3), (0.5, -0.9)),  # long and thin: passes lengthwise
    box((0.6, 0.6, 0.5), (0.6, 0.6), base_z=0.3),  # oversize, resting high: top at 0.8
    box((0.3, 0.3, 0.25), (-0.7, 0.8)),  # gravel
    _sloped((-0.4, 0.0)),  # oversize, top at 0.7
]


def test_plan_keeps_the_rocks_flags_oversize_and_targets_each_oversize_rock_highest_first():
    points, normals, rocks, labels = _scene(SCENE)
    plan = _plan(points, normals, rocks, labels, timing_ms={"segment": 3.0, "total": 5.0})
    assert plan.rocks == rocks
    assert plan.oversize == [True, False, True, False, True]
    assert [t.rock_id for t in plan.targets] == [2, 4, 0]
    assert [t.order for t in plan.targets] == [0, 1, 2]
    assert plan.frame_set_id == 42 and plan.timestamp_s == 12.5
    assert plan.timing_ms["segment"] == 3.0
    assert plan.timing_ms["total"] == 5.0 + plan.timing_ms["planning"]
    stages = ("planning_points", "planning_measure", "planning_break_points")
    assert sum(plan.timing_ms[stage] for stage in stages) <= plan.timing_ms["planning"]
    np.testing.assert_allclose(plan.targets[0].break_point_m, (0.6, 0.6, 0.8), atol=0.01)
    np.testing.assert_allclose(plan.targets[1].break_point_m, (-0.2, 0.4, 0.4), atol=0.03)
    for target in plan.targets:
        assert abs(np.linalg.norm(target.normal) - 1.0) < 1e-9
        assert target.normal[2] > 0.99
        assert target.difficulty < 10 and not target.hard


def test_a_plan_without_aim_flags_the_same_oversize_rocks_and_has_no_targets():
    points, normals, rocks, labels = _scene(SCENE)
    cloud = FusedCloud(frame_set_id=42, timestamp_s=12.5, points_m=points)
    plan = make_plan(cloud, Segmentation(labels, rocks, normals), CONFIG, aim=False)
    assert plan.oversize == [True, False, True, False, True]
    assert plan.targets == [] and not plan.aimed
    assert plan.timing_ms["planning_break_points"] < 0.1 * plan.timing_ms["planning"] + 0.05


def test_rock_with_only_invalid_points_is_not_oversize_and_gets_no_target():
    points, normals, rocks, labels = _scene(SCENE[:1])
    points[:] = np.nan
    plan = _plan(points, None, rocks, labels)
    assert plan.oversize == [False]
    assert plan.targets == []


def test_empty_segmentation_gives_an_empty_plan():
    cloud = FusedCloud(frame_set_id=1, timestamp_s=0.0, points_m=np.empty((0, 3)))
    plan = make_plan(cloud, Segmentation(np.empty(0, dtype=np.int32), []), CONFIG)
    assert plan.rocks == [] and plan.oversize == [] and plan.targets == []


def test_large_rock_planned_on_a_subset_gets_about_the_same_answer():
    points, normals, rocks, labels = _scene(SCENE[:1], points_per_rock=60000)
    full = _plan(points, normals, rocks, labels)
    thin_config = CONFIG.model_copy(
        update={"planning": CONFIG.planning.model_copy(update={"max_rock_points": 12000})}
    )
    cloud = FusedCloud(frame_set_id=42, timestamp_s=12.5, points_m=points)
    thin = make_plan(cloud, Segmentation(labels, rocks, normals), thin_config)
    assert thin.oversize == full.oversize == [True]
    np.testing.assert_allclose(
        thin.targets[0].break_point_m, full.targets[0].break_point_m, atol=0.015
    )
    assert abs(thin.targets[0].difficulty - full.targets[0].difficulty) < 0.5


def test_cloud_normals_are_used_when_the_segmentation_has_none():
    points, normals, rocks, labels = _scene(SCENE[4:])
    flipped = normals.copy()
    flipped[:, :2] = 0.0  # every point "upward": the slope would join the plateau
    flipped[:, 2] = 1.0
    cloud = FusedCloud(frame_set_id=1, timestamp_s=0.0, points_m=points, normals=flipped)
    plan = make_plan(cloud, Segmentation(labels, rocks), CONFIG)
    honest = _plan(points, normals, rocks, labels)
    assert plan.targets[0].break_point_m[0] > honest.targets[0].break_point_m[0] + 0.1


def _yaw(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


BASE = _scene([SCENE[0], SCENE[4]])
BASE_PLAN = _plan(*BASE)


@settings(max_examples=12, deadline=None)
@given(
    angle=st.floats(0.0, 2 * np.pi),
    dx=st.floats(-1.0, 1.0),
    dy=st.floats(-1.0, 1.0),
)
def test_rigid_xy_motion_and_yaw_move_break_points_and_normals_with_the_rocks(angle, dx, dy):
    points, normals, rocks, labels = BASE
    rotation, shift = _yaw(angle), np.array([dx, dy, 0.0])
    moved_rocks = [
        Rock(r.id, rotation @ r.centroid_m + shift, r.extent_m, r.n_points, r.point_indices)
        for r in rocks
    ]
    moved = _plan(points @ rotation.T + shift, normals @ rotation.T, moved_rocks, labels)
    assert moved.oversize == BASE_PLAN.oversize
    assert [t.rock_id for t in moved.targets] == [t.rock_id for t in BASE_PLAN.targets]
    for before, after in zip(BASE_PLAN.targets, moved.targets, strict=True):
        expected = rotation @ before.break_point_m + shift
        assert np.linalg.norm(after.break_point_m - expected) < 0.02
        cosine = float(after.normal @ (rotation @ before.normal))
        assert cosine > np.cos(np.radians(2.0))
        assert abs(after.difficulty - before.difficulty) < 0.5


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    count=st.integers(1, 40),
    scale_m=st.sampled_from([1e-4, 0.3, 2.0]),
    shape=st.sampled_from(["blob", "flat", "identical", "vertical-plane"]),
    normals=st.sampled_from(["none", "random", "half-nan"]),
)
def test_degenerate_rocks_never_break_planning_and_give_finite_targets(
    seed, count, scale_m, shape, normals
):
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, scale_m, (count, 3)) + (0.0, 0.0, 0.5)
    if shape == "flat":
        points[:, 2] = 0.4
    elif shape == "identical":
        points[:] = points[0]
    elif shape == "vertical-plane":
        points[:, 0] = 0.0
    given_normals = None if normals == "none" else rng.normal(0.0, 1.0, (count, 3))
    if normals == "half-nan":
        given_normals[::2] = np.nan
    rock = Rock(0, points.mean(axis=0), np.ptp(points, axis=0), count, np.arange(count))
    labels = np.zeros(count, dtype=np.int32)
    plan = make_plan(
        FusedCloud(0, 0.0, points), Segmentation(labels, [rock], given_normals), CONFIG
    )
    assert len(plan.oversize) == 1
    assert len(plan.targets) == int(plan.oversize[0])
    for target in plan.targets:
        assert np.isfinite(target.break_point_m).all() and np.isfinite(target.normal).all()
        assert np.isfinite(target.difficulty) and target.normal[2] >= 0


def test_rock_index_outside_the_cloud_is_one_clear_error():
    points, normals, rocks, labels = _scene(SCENE[:1])
    rocks = [Rock(7, rocks[0].centroid_m, rocks[0].extent_m, 1, np.array([0, len(points)]))]
    with pytest.raises(IndexError, match=f"outside the cloud of {len(points)} points"):
        _plan(points, normals, rocks, labels)


def test_points_that_are_not_finite_are_left_out_of_the_rock():
    points, normals, rocks, labels = _scene(SCENE[:1])
    clean = _plan(points, normals, rocks, labels)
    dirty = points.copy()
    dirty[::5] = np.nan
    # the same rock without those points, as a reference
    kept = np.flatnonzero(np.isfinite(dirty[:, 0]))
    reference = _plan(points[kept], normals[kept],
                      [Rock(0, rocks[0].centroid_m, rocks[0].extent_m, len(kept),
                            np.arange(len(kept)))], labels[kept])
    with_nan = _plan(dirty, normals, rocks, labels)
    assert clean.oversize == with_nan.oversize == reference.oversize == [True]
    np.testing.assert_array_equal(with_nan.targets[0].break_point_m,
                                  reference.targets[0].break_point_m)
