"""The simulated blaze-101 optics and ToF measurement model against known geometry."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from drivers.sim.grate import box
from drivers.sim.optics import NoisePool, Optics, ToFModel, cast, pixels_seeing
from drivers.sim.tof import measure

SMALL = Optics(width=160, height=120)
MODEL = ToFModel()


def _scene(*boxes):
    scene = o3d.t.geometry.RaycastingScene()
    for lo, hi in boxes:
        scene.add_triangles(box(np.array(lo), np.array(hi)).to_tensor_mesh())
    return scene


def _looking_down(height_m: float) -> np.ndarray:
    """Camera at (0, 0, height) looking straight down (sensor z = world -z)."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[2, 3] = height_m
    return pose


def _view(scene, optics, pose, rock_ids=(7,), reflectivity=(0.4,), model=MODEL):
    return cast(scene, optics, pose, np.array(rock_ids, dtype=np.int32),
                np.array(reflectivity, dtype=np.float32), model)


def _frame(view, optics, seq=0, dust=0.0, model=MODEL, confidence_min=0):
    pool = NoisePool([1], "cam", optics.width * optics.height)
    return measure(view, optics, model, pool, pool.frame_rng(seq), dust, confidence_min)


def test_full_resolution_rays_span_67_by_51_degrees():
    optics = Optics()
    rays = optics.directions.reshape(480, 640, 3)
    assert rays.shape == (480, 640, 3)
    horizontal = np.degrees(2 * np.arctan2(rays[240, -1, 0], rays[240, -1, 2]))
    vertical = np.degrees(2 * np.arctan2(rays[-1, 320, 1], rays[-1, 320, 2]))
    # pixel centres sit half a pixel inside the field of view's edge
    assert horizontal == pytest.approx(67.0 * (1 - 1 / 640), abs=0.1)
    assert vertical == pytest.approx(51.0 * (1 - 1 / 480), abs=0.1)


def test_plane_at_known_distance_renders_at_that_depth_and_fills_the_fov():
    distance = 2.0
    optics = Optics()
    # a plane wide enough to fill the view from 2 m
    scene = _scene(([-5, -5, -0.1], [5, 5, 0.0]))
    frame = _frame(_view(scene, optics, _looking_down(distance)), optics)
    depth = frame.xyz_m[..., 2]
    assert frame.xyz_m.dtype == np.float32 and frame.xyz_m.shape == (480, 640, 3)
    assert np.nanmedian(depth) == pytest.approx(distance, abs=0.002)
    assert np.isfinite(depth).mean() > 0.98
    # the image corners see the plane where the FOV says they should
    half_width = distance * np.tan(np.radians(67.0 / 2))
    assert np.nanmax(np.abs(frame.xyz_m[..., 0])) == pytest.approx(half_width, rel=0.02)
    assert (frame.truth_ids[np.isfinite(depth)] == 7).all()


def test_nothing_closer_than_the_minimum_range_is_returned():
    scene = _scene(([-5, -5, -0.1], [5, 5, 0.0]))
    frame = _frame(_view(scene, SMALL, _looking_down(0.2)), SMALL)
    assert not np.isfinite(frame.xyz_m).any()
    assert (frame.truth_ids == -1).all()
    assert (frame.confidence == 0).all()


@pytest.mark.parametrize("near_m, far_m", [(1.0, 3.0), (2.0, 6.0)])
def test_range_noise_grows_with_distance(near_m, far_m):
    scene = _scene(([-20, -20, -0.1], [20, 20, 0.0]))
    spreads = []
    for height in (near_m, far_m):
        view = _view(scene, SMALL, _looking_down(height))
        depths = np.stack([_frame(view, SMALL, seq=s).xyz_m[55:65, 75:85, 2] for s in range(20)])
        spreads.append(np.nanstd(depths, axis=0).mean())
    assert spreads[1] > 2.5 * spreads[0]
    # about +-5 mm at a few metres
    assert 0.001 < spreads[0] < 0.01


def test_confidence_and_intensity_fall_with_range():
    scene = _scene(([-20, -20, -0.1], [20, 20, 0.0]))
    near = _frame(_view(scene, SMALL, _looking_down(1.5)), SMALL)
    far = _frame(_view(scene, SMALL, _looking_down(6.0)), SMALL)
    assert np.median(far.confidence) < np.median(near.confidence)
    assert np.median(far.intensity) < np.median(near.intensity)


def test_grazing_incidence_drops_returns():
    # a floor seen almost edge-on from a low camera looking along it
    scene = _scene(([-20, 0.5, -0.1], [20, 40, 0.0]))
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=float)  # looks along +y
    pose[2, 3] = 0.25
    view = _view(scene, SMALL, pose)
    frame = _frame(view, SMALL)
    rows = np.isfinite(view.range_m.reshape(120, 160)).any(axis=1)
    surface_rows = np.flatnonzero(rows)
    steep, grazing = surface_rows[-5:], surface_rows[:5]  # bottom rows look down more
    valid = np.isfinite(frame.xyz_m[..., 2])
    assert valid[steep].mean() > 0.9
    assert valid[grazing].mean() < 0.2


def test_depth_edges_produce_flying_pixels_between_foreground_and_background():
    # a block 1 m above a floor: its outline straddles 2 m and 3 m
    scene = _scene(([-20, -20, -0.1], [20, 20, 0.0]), ([-0.3, -0.3, 0.0], [0.3, 0.3, 1.0]))
    view = _view(scene, SMALL, _looking_down(3.0), rock_ids=(-1, 3), reflectivity=(0.3, 0.4))
    assert len(view.edge_pixels) > 0
    frame = _frame(view, SMALL)
    ranges = np.linalg.norm(frame.xyz_m.reshape(-1, 3), axis=1)[view.edge_pixels]
    clean_near, clean_far = view.edge_near_m, view.edge_far_m
    between = (ranges > clean_near + 0.05) & (ranges < clean_far - 0.05)
    assert between.sum() > 0.1 * len(ranges)
    assert (frame.truth_ids.reshape(-1)[view.edge_pixels][between] == -1).all()


def test_confidence_threshold_invalidates_weak_pixels():
    scene = _scene(([-20, -20, -0.1], [20, 20, 0.0]))
    view = _view(scene, SMALL, _looking_down(3.0))
    plain = _frame(view, SMALL)
    median = int(np.median(plain.confidence[plain.confidence > 0]))
    thresholded = _frame(view, SMALL, confidence_min=median)
    assert np.isfinite(thresholded.xyz_m[..., 2]).mean() < 0.6 * np.isfinite(
        plain.xyz_m[..., 2]).mean()
    assert (thresholded.confidence[np.isfinite(thresholded.xyz_m[..., 2])] >= median).all()


def test_same_frame_number_renders_identically_and_the_next_differs():
    scene = _scene(([-20, -20, -0.1], [20, 20, 0.0]))
    view = _view(scene, SMALL, _looking_down(3.0))
    a, b, c = _frame(view, SMALL, seq=4), _frame(view, SMALL, seq=4), _frame(view, SMALL, seq=5)
    np.testing.assert_array_equal(a.xyz_m, b.xyz_m)
    assert not np.array_equal(a.xyz_m, c.xyz_m, equal_nan=True)


def test_pixels_seeing_a_box_cover_every_pixel_that_renders_it():
    pose = _looking_down(3.0)
    small_box = ([0.2, -0.3, 0.0], [0.5, 0.1, 0.4])
    floor = ([-5.0, -5.0, -0.2], [5.0, 5.0, -0.1])
    view = _view(_scene(floor, small_box), SMALL, pose, rock_ids=(-1, 7), reflectivity=(0.3, 0.4))
    seeing = pixels_seeing(SMALL, pose, np.array([small_box]))
    assert seeing is not None
    rendered = np.flatnonzero(view.truth_ids == 7)
    assert rendered.size > 0 and np.isin(rendered, seeing).all()
    assert seeing.size < 0.1 * SMALL.width * SMALL.height


def test_pixels_seeing_a_box_behind_the_camera_is_every_pixel():
    assert pixels_seeing(SMALL, _looking_down(3.0), np.array([([0, 0, 2.0], [1, 1, 4.0])])) is None


def test_recasting_only_the_changed_pixels_gives_the_full_cast():
    pose = _looking_down(3.0)
    floor = ([-5.0, -5.0, -0.2], [5.0, 5.0, -0.1])
    before_box = ([0.2, -0.3, 0.0], [0.5, 0.1, 0.4])
    after_box = ([-0.6, 0.2, 0.0], [-0.2, 0.5, 0.7])
    ids, reflectivity = (-1, 7), (0.3, 0.4)
    before = _view(_scene(floor, before_box), SMALL, pose, ids, reflectivity)
    scene = _scene(floor, after_box)
    changed = pixels_seeing(SMALL, pose, np.array([before_box, after_box]))
    partial = cast(scene, SMALL, pose, np.array(ids, dtype=np.int32),
                   np.array(reflectivity, dtype=np.float32), MODEL, previous=before, pixels=changed)
    full = _view(scene, SMALL, pose, ids, reflectivity)
    for name in ("range_m", "truth_ids", "sigma_m", "confidence", "intensity",
                 "drop_probability", "edge_pixels", "edge_near_m", "edge_far_m"):
        assert np.array_equal(getattr(partial, name), getattr(full, name), equal_nan=True), name
    assert not np.array_equal(before.truth_ids, full.truth_ids)
