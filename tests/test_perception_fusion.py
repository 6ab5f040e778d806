"""Fusion: sensor frames to one world-frame cloud on the grate; normals."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from perception_support import cloud_points, overhead_frame

from edge.config import load_config
from edge.geometry import look_at_transform
from edge.model import Frame, FrameSet
from edge.perception.fusion import fuse, prepare_points
from edge.perception.normals import organized_normals, orient_towards


def _config(voxel_normals: bool = False, **fusion):
    """The default config with `fusion` keys; the frames' image normals on unless asked
    (`voxel_normals`: the geometric pipeline estimates them on its voxel grid instead)."""
    config = load_config()
    pipeline = config.pipeline.model_copy(update={"geometric": config.pipeline.geometric
                                                  .model_copy(update={"voxel_normals":
                                                                      voxel_normals})})
    return config.model_copy(update={"fusion": config.fusion.model_copy(update=fusion),
                                     "pipeline": pipeline})


def test_fused_points_are_world_points_of_their_source_pixels():
    config = _config()
    frame, transform = overhead_frame()
    cloud = fuse(FrameSet(3, {"top": frame}), {"top": transform}, config)
    assert cloud.frame_set_id == 3 and cloud.timestamp_s == 1.0 and cloud.sensors == ("top",)
    sensor = frame.xyz_m.reshape(-1, 3)[cloud.source[:, 1]].astype(np.float64)
    world = sensor @ transform[:3, :3].T + transform[:3, 3]
    np.testing.assert_allclose(cloud.points_m, world, atol=1e-5)
    assert (cloud.source[:, 0] == 0).all()
    np.testing.assert_array_equal(cloud.truth_ids, frame.truth_ids.reshape(-1)[cloud.source[:, 1]])


@pytest.mark.parametrize("pixel_stride", [1, 2, 3])
def test_only_the_sampled_pixels_become_points_with_normals_from_every_pixel(pixel_stride):
    frame, transform = overhead_frame()
    every = fuse(FrameSet(0, {"top": frame}), {"top": transform}, _config(pixel_stride=1))
    cloud = fuse(FrameSet(0, {"top": frame}), {"top": transform},
                 _config(pixel_stride=pixel_stride))
    row, col = np.divmod(every.source[:, 1], frame.xyz_m.shape[1])
    kept = (row + col) % pixel_stride == 0
    assert 0 < kept.sum() < len(kept) or pixel_stride == 1
    np.testing.assert_array_equal(cloud.source, every.source[kept])
    np.testing.assert_array_equal(cloud.points_m, every.points_m[kept])
    np.testing.assert_array_equal(cloud.normals, every.normals[kept])


def test_tof_frames_get_no_image_normals_where_the_pipeline_fits_them_on_its_voxels():
    frame, transform = overhead_frame()
    fitted = fuse(FrameSet(0, {"top": frame}), {"top": transform}, _config(voxel_normals=True))
    image = fuse(FrameSet(0, {"top": frame}), {"top": transform}, _config())
    assert fitted.normals is None and np.isfinite(image.normals).any()
    np.testing.assert_array_equal(fitted.points_m, image.points_m)
    stereo = replace(frame, normal_window_px=9)  # a stereo frame keeps its own
    cloud = fuse(FrameSet(0, {"top": stereo}), {"top": transform}, _config(voxel_normals=True))
    assert cloud.normals is not None and np.isfinite(cloud.normals).any()


def test_a_tof_frame_beside_a_stereo_frame_gets_image_normals_too():
    frame, transform = overhead_frame()
    stereo = replace(frame, sensor="pair", normal_window_px=9)
    cloud = fuse(FrameSet(0, {"top": frame, "pair": stereo}),
                 {"top": transform, "pair": transform}, _config(voxel_normals=True))
    tof = cloud.source[:, 0] == cloud.sensors.index("top")
    assert tof.any() and np.isfinite(cloud.normals[tof]).any()


def test_bars_floor_and_everything_outside_the_grate_are_cropped():
    config = _config()
    grate = config.site.grate
    frame, transform = overhead_frame()
    cloud = fuse(FrameSet(0, {"top": frame}), {"top": transform}, config)
    points = cloud.points_m
    assert (points[:, 2] > grate.top_z + config.fusion.above_top_m).all()
    assert (points[:, 0] >= grate.x_range[0]).all() and (points[:, 0] <= grate.x_range[1]).all()
    assert (points[:, 1] >= grate.y_range[0]).all() and (points[:, 1] <= grate.y_range[1]).all()
    # The bars (z = top_z) are in the frame but not in the cloud; every dome is.
    assert (cloud.truth_ids >= 0).all()
    assert set(np.unique(cloud.truth_ids)) == {0, 1, 2}


def test_points_above_the_roi_height_are_dropped():
    config = _config(max_height_m=0.3)
    frame, transform = overhead_frame()
    cloud = fuse(FrameSet(0, {"top": frame}), {"top": transform}, config)
    assert cloud.points_m[:, 2].max() <= 0.3 + 1e-6


def test_nan_only_frame_gives_an_empty_cloud():
    config = _config()
    frame = Frame("top", "", 0, 0.0, np.full((48, 64, 3), np.nan, np.float32))
    cloud = fuse(FrameSet(0, {"top": frame}), {"top": np.eye(4)}, config)
    assert cloud.points_m.shape == (0, 3) and cloud.normals.shape == (0, 3)
    assert cloud.source.shape == (0, 2)


def test_a_frame_without_transform_is_a_clear_error():
    frame, _ = overhead_frame()
    with pytest.raises(ValueError, match="'top'"):
        fuse(FrameSet(0, {"top": frame}), {}, _config())


def test_a_frame_that_is_not_an_xyz_image_is_a_clear_error():
    frame = Frame("top", "", 7, 0.0, np.zeros((48, 64), np.float32))
    with pytest.raises(ValueError, match="'top' frame 7: xyz has shape"):
        fuse(FrameSet(0, {"top": frame}), {"top": np.eye(4)}, _config())


def test_ransac_removes_the_major_plane_and_keeps_what_lies_on_it():
    config = _config(floor_removal="ransac")
    rng = np.random.default_rng(0)
    # A floor tilted by 5 degrees 0.4 m below the configured grate top, and a box on it.
    xy = rng.uniform(-1.4, 1.4, (20000, 2))
    floor = np.column_stack([xy, -0.4 + np.tan(np.radians(5)) * xy[:, 0]])
    box = np.column_stack([rng.uniform(-0.2, 0.2, (2000, 2)), rng.uniform(0.0, 0.3, 2000)])
    cloud = prepare_points(np.vstack([floor, box]), config)
    kept = cloud.source[:, 1]
    assert (kept >= len(floor)).mean() > 0.99  # floor gone
    assert (kept >= len(floor)).sum() > 0.95 * len(box)  # box kept


def test_prepare_points_names_each_point_by_its_index_in_the_file():
    points, _ = cloud_points()
    cloud = prepare_points(points, _config())
    np.testing.assert_array_equal(cloud.points_m, points[cloud.source[:, 1]])
    assert (cloud.source[:, 0] == 0).all()
    assert cloud.normals is None  # the segmenter estimates them on its voxel grid


def _plane_frame(normal: np.ndarray, centre: np.ndarray, camera: np.ndarray
                 ) -> tuple[Frame, np.ndarray, np.ndarray]:
    """(organized frame of a 0.6 x 0.4 m plane patch with `normal` through `centre`, seen
    from `camera`, in that camera's frame; its sensor -> world transform; the world
    points)."""
    transform = look_at_transform(camera, centre)
    along = np.cross(normal, [0.0, 1.0, 0.0])
    along /= np.linalg.norm(along)
    across = np.cross(along, normal)
    u, v = np.meshgrid(np.linspace(-0.3, 0.3, 64), np.linspace(-0.2, 0.2, 48))
    world = centre + u[..., None] * across + v[..., None] * along
    inverse = np.linalg.inv(transform)
    sensor = world.reshape(-1, 3) @ inverse[:3, :3].T + inverse[:3, 3]
    frame = Frame("side", "", 0, 0.0, sensor.reshape(48, 64, 3).astype(np.float32))
    return frame, transform, world.reshape(-1, 3)


def test_organized_normals_of_a_tilted_plane_are_its_normal_facing_the_sensor():
    normal = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    camera = np.array([0.2, 0.1, 3.0])
    frame, transform, world = _plane_frame(normal, np.zeros(3), camera)
    pixels = np.arange(48 * 64)
    estimated = orient_towards(organized_normals(frame.xyz_m, pixels, 5) @ transform[:3, :3].T,
                               world, camera)
    np.testing.assert_allclose(estimated, np.broadcast_to(normal, estimated.shape), atol=1e-3)


def test_fused_normals_of_an_overhanging_face_point_out_of_it_towards_the_sensor():
    # A face tilted 17 deg past vertical, seen from a camera beside and above it: its
    # outside faces down and towards the camera. Oriented "up" it pointed into the rock.
    normal = np.array([np.cos(np.radians(17)), 0.0, -np.sin(np.radians(17))])
    frame, transform, _ = _plane_frame(normal, np.array([0.0, 0.0, 0.4]),
                                       np.array([2.5, 0.0, 2.5]))
    cloud = fuse(FrameSet(0, {"side": frame}), {"side": transform}, _config(pixel_stride=1))
    known = np.isfinite(cloud.normals[:, 2])
    assert known.mean() > 0.8
    np.testing.assert_allclose(cloud.normals[known], np.broadcast_to(
        normal, (known.sum(), 3)), atol=1e-3)


def test_organized_normals_are_nan_where_a_window_side_has_no_valid_pixel():
    image = np.full((20, 20, 3), np.nan, np.float32)
    image[5:15, 5:15] = np.random.default_rng(1).normal(size=(10, 10, 3))
    normals = organized_normals(image, np.array([0, 10 * 20 + 10]), 3)
    assert np.isnan(normals[0]).all() and np.isfinite(normals[1]).all()


def test_organized_normals_are_nan_across_a_depth_edge_when_asked():
    image = np.zeros((20, 20, 3), np.float32)
    rows, cols = np.mgrid[0:20, 0:20]
    image[..., 0], image[..., 1] = cols * 0.005, rows * 0.005
    image[:, 10:, 2] = 0.3  # a 30 cm step between columns 9 and 10
    edge, inside = np.array([5 * 20 + 9]), np.array([5 * 20 + 3])
    assert np.isfinite(organized_normals(image, edge, 3)).all()
    assert np.isnan(organized_normals(image, edge, 3, max_step_m=0.06)).all()
    np.testing.assert_allclose(np.abs(organized_normals(image, inside, 3, max_step_m=0.06)),
                               [[0, 0, 1]], atol=1e-6)


def test_a_dust_speckle_loses_its_normal_and_leaves_its_neighbours_theirs():
    image = np.zeros((20, 20, 3), np.float32)
    rows, cols = np.mgrid[0:20, 0:20]
    image[..., 0], image[..., 1] = cols * 0.005, rows * 0.005
    image[10, 10, 2] = 2.0  # one return from a dust particle in the air, 2 m above the plane
    speck, beside = np.array([10 * 20 + 10]), np.array([10 * 20 + 11, 9 * 20 + 10])
    # The depth-edge test alone drops every normal whose window sees the speckle.
    assert np.isnan(organized_normals(image, beside, 5, max_step_m=0.06)).all()
    cleaned = organized_normals(image, np.concatenate([speck, beside]), 5, max_step_m=0.06,
                                speckle_m=0.06)
    assert np.isnan(cleaned[0]).all()
    np.testing.assert_allclose(np.abs(cleaned[1:]), [[0, 0, 1], [0, 0, 1]], atol=1e-6)


@pytest.mark.parametrize("window_px", [3, 5, 7])
def test_normals_worked_out_around_their_pixels_are_those_of_the_whole_image(window_px):
    rng = np.random.default_rng(4)
    rows, cols = np.mgrid[0:40, 0:50]
    image = np.stack([cols * 0.007, rows * 0.007, 0.02 * np.sin(cols / 3.0)], axis=-1)
    image = (image + rng.normal(0, 0.002, image.shape)).astype(np.float32)
    image[rng.random((40, 50)) < 0.05] = np.nan  # lost returns
    image[rng.random((40, 50)) < 0.03, 2] += 0.5  # dust speckles
    image[12:30, 20:24, 2] += 0.2  # a depth edge
    # Pixels inside the image, and pixels at its top-left corner (the image's own edges).
    for first_row, last_row, first_col, last_col in [(14, 27, 12, 39), (0, 19, 0, 24)]:
        r, c = np.mgrid[first_row:last_row + 1, first_col:last_col + 1]
        pixels = (r * 50 + c).ravel()
        whole = organized_normals(image, pixels, window_px, 0.06, 0.06)
        part = organized_normals(image, pixels, window_px, 0.06, 0.06,
                                 pixel_bounds=(first_row, last_row, first_col, last_col))
        np.testing.assert_array_equal(part, whole)
        assert np.isnan(whole).any(axis=1).mean() < 0.6  # the test sees real normals
