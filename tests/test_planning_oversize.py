"""The sieve rule on synthetic rocks of known dimensions (Open3D meshes, top view only)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.planning.geometry import measure_rock
from edge.planning.oversize import is_oversize, may_be_oversize, sieve_dimensions_m

MESH_M = 0.5
HIDDEN_M = 0.1


def _visible_box(size_m, *, yaw_deg=0.0, base_z=0.0, points=20000) -> np.ndarray:
    """Surface points of a box resting on z = base_z, without its hidden bottom face."""
    mesh = o3d.geometry.TriangleMesh.create_box(*size_m)
    mesh.translate((-size_m[0] / 2, -size_m[1] / 2, base_z))
    mesh.rotate(
        o3d.geometry.get_rotation_matrix_from_xyz((0, 0, np.radians(yaw_deg))), center=(0, 0, 0)
    )
    o3d.utility.random.seed(1)
    cloud = np.asarray(mesh.sample_points_uniformly(points).points)
    return cloud[cloud[:, 2] > base_z + 0.005]


def test_long_thin_rock_that_can_pass_lengthwise_is_not_oversize():
    shape = measure_rock(_visible_box((1.2, 0.3, 0.3)), top_z=0.0, hidden_base_m=HIDDEN_M)
    major, intermediate, minor = sieve_dimensions_m(shape)
    assert major == pytest.approx(1.2, abs=0.01)
    assert intermediate == pytest.approx(0.3, abs=0.01)
    assert minor == pytest.approx(0.3, abs=0.01)
    assert not is_oversize(shape, MESH_M)


def test_cube_bigger_than_the_mesh_is_oversize():
    assert is_oversize(
        measure_rock(_visible_box((0.6, 0.6, 0.6)), top_z=0.0, hidden_base_m=HIDDEN_M), MESH_M
    )


def test_cube_smaller_than_the_mesh_passes():
    assert not is_oversize(
        measure_rock(_visible_box((0.45, 0.45, 0.45)), top_z=0.0, hidden_base_m=HIDDEN_M), MESH_M
    )


def test_thin_slab_is_oversize_by_its_width_not_its_thickness():
    shape = measure_rock(_visible_box((0.8, 0.7, 0.2)), top_z=0.0, hidden_base_m=HIDDEN_M)
    assert sieve_dimensions_m(shape)[1] == pytest.approx(0.7, abs=0.01)
    assert is_oversize(shape, MESH_M)


def test_upright_pillar_passes_because_its_cross_section_fits():
    assert not is_oversize(
        measure_rock(_visible_box((0.4, 0.4, 1.2)), top_z=0.0, hidden_base_m=HIDDEN_M), MESH_M
    )


def test_yawed_rock_is_measured_by_its_own_rectangle_not_the_axis_aligned_box():
    points = _visible_box((1.0, 0.45, 0.3), yaw_deg=35.0)
    shape = measure_rock(points, top_z=0.0, hidden_base_m=HIDDEN_M)
    assert np.ptp(points[:, 1]) > 0.8  # the axis-aligned extent would call it oversize
    assert shape.length_m == pytest.approx(1.0, abs=0.01)
    assert shape.width_m == pytest.approx(0.45, abs=0.01)
    assert not is_oversize(shape, MESH_M)


def test_height_is_measured_from_the_grate_top_not_from_zero():
    shape = measure_rock(
        _visible_box((0.7, 0.7, 0.4), base_z=0.25), top_z=0.25, hidden_base_m=HIDDEN_M
    )
    assert shape.height_m == pytest.approx(0.4, abs=0.005)
    assert shape.top_z_m == pytest.approx(0.65, abs=0.005)
    assert shape.footprint_area_m2 == pytest.approx(0.49, rel=0.03)
    np.testing.assert_allclose(shape.footprint_centroid_xy_m, (0.0, 0.0), atol=0.01)


def test_stacked_rock_height_is_measured_from_below_its_lowest_visible_point():
    # a 0.3 m high block lying on other rocks at 0.6 m; its lower 0.1 m flank is hidden
    points = _visible_box((0.7, 0.7, 0.4), base_z=0.6)
    points = points[points[:, 2] > 0.7]
    shape = measure_rock(points, top_z=0.0, hidden_base_m=HIDDEN_M)
    assert shape.height_m == pytest.approx(0.4, abs=0.01)
    assert shape.top_z_m == pytest.approx(1.0, abs=0.005)


def test_large_rock_is_measured_from_its_outline_as_from_all_its_points():
    rng = np.random.default_rng(2)
    radius = np.sqrt(rng.uniform(0, 1, 60000)) * 0.6
    angle = rng.uniform(0, 2 * np.pi, 60000)
    disc = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), 0.5 - radius / 2])
    few = measure_rock(
        disc[:1500], top_z=0.0, hidden_base_m=HIDDEN_M
    )  # below the outline threshold: every point
    many = measure_rock(disc, top_z=0.0, hidden_base_m=HIDDEN_M)
    exact_area = np.pi * 0.6**2
    assert many.footprint_area_m2 == pytest.approx(exact_area, rel=0.01)
    assert few.footprint_area_m2 == pytest.approx(exact_area, rel=0.05)
    assert many.length_m == pytest.approx(1.2, abs=0.01)
    assert many.width_m == pytest.approx(1.2, abs=0.02)


def test_rock_without_points_cannot_be_measured():
    with pytest.raises(ValueError, match="without points"):
        measure_rock(np.empty((0, 3)), top_z=0.0, hidden_base_m=HIDDEN_M)


def _bound(points: np.ndarray, top_z: float = 0.0) -> bool:
    low, high = points.min(axis=0)[None], points.max(axis=0)[None]
    return bool(may_be_oversize(low, high, top_z, HIDDEN_M, MESH_M)[0])


@settings(max_examples=60, deadline=None)
@given(
    size=st.tuples(*[st.floats(0.05, 1.2)] * 3),
    yaw_deg=st.floats(0.0, 90.0),
    base_z=st.floats(-0.2, 0.5),
    count=st.integers(3, 3000),
)
def test_a_rock_the_box_bound_clears_is_never_oversize(size, yaw_deg, base_z, count):
    """The planner measures only rocks the bound keeps: the bound must never drop one."""
    points = _visible_box(size, yaw_deg=yaw_deg, base_z=base_z, points=4 * count)
    if len(points) < 3:
        return
    if not _bound(points):
        assert not is_oversize(measure_rock(points, 0.0, HIDDEN_M), MESH_M)


def test_box_bound_keeps_a_cube_above_the_mesh_and_clears_gravel():
    assert _bound(_visible_box((0.6, 0.6, 0.6)))
    assert not _bound(_visible_box((0.3, 0.25, 0.2)))


@settings(max_examples=60, deadline=None)
@given(count=st.integers(1, 5000), seed=st.integers(0, 2**16), rounded=st.booleans())
def test_lowest_visible_point_is_the_first_percentile_of_z(count, seed, rounded):
    # one pass with a heap of the lowest 1 % replaces numpy's partition: same value, ties too
    from edge.planning.geometry import _LOWEST_FRACTION, _z_range

    points = np.random.default_rng(seed).normal(size=(count, 3))
    if rounded:
        points = np.round(points, 1)
    rank = int(count * _LOWEST_FRACTION)
    lowest, top = _z_range(points, rank)
    assert lowest == np.partition(points[:, 2], rank)[rank]
    assert top == points[:, 2].max()


@settings(max_examples=40, deadline=None)
@given(count=st.integers(3000, 8000), seed=st.integers(0, 2**16), holes=st.booleans(),
       boxy=st.booleans())
def test_outline_points_have_the_hull_of_all_points(count, seed, holes, boxy):
    # the outline drops only points strictly inside the hull of others: the hull is the same
    import cv2

    from edge.planning.geometry import _OUTLINE_MIN_POINTS, _outline_xy

    rng = np.random.default_rng(seed)
    if boxy:  # straight axis-aligned sides: many lines of cells end in the same column, and
        # one point 1 mm out of the left side halfway up: a hull vertex whose neighbouring
        # lines start in its own column
        points = rng.uniform(-1, 1, (count, 3)) * rng.uniform(0.05, 0.5, 3)
        points[0, :2] = points[:, 0].min() - 0.001, 0.0
    else:
        points = rng.normal(size=(count, 3)) * rng.uniform(0.05, 0.5, 3)
    if holes:  # an occluded patch inside the footprint and a notch in its side
        keep = np.hypot(points[:, 0], points[:, 1]) > 0.05
        keep &= ~((points[:, 0] > 0.02) & (np.abs(points[:, 1]) < 0.03))
        points = points[keep]
    outline = _outline_xy(points)
    everything = points[:, :2].astype(np.float32)
    if len(everything) >= _OUTLINE_MIN_POINTS:  # smaller rocks go to the hull whole
        assert len(outline) < len(everything)
    np.testing.assert_array_equal(cv2.convexHull(outline), cv2.convexHull(everything))
