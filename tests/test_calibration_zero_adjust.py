"""Zero adjustment on synthetic grates: plane choice, bar direction, extent, refusal."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.zero_adjust import ZeroAdjustError, zero_adjust
from edge.config import CalibrationConfig, GrateConfig

GRATE = GrateConfig()  # bars 0.12 m, openings 0.5 m, over [-1.5, 1.5] x [-1.5, 1.5]
CAMERA_WORLD = np.array([0.3, -0.5, 3.0])


def _world_scene(rng: np.random.Generator, rock_top: bool) -> np.ndarray:
    """Bar tops, a flush station floor around the grate, the pit floor seen through the
    openings (placed along the camera's rays), optionally a large flat rock top."""
    xy = rng.uniform(-4.0, 4.0, (120_000, 2))
    pitch = GRATE.mesh_m + GRATE.bar_width_m
    in_grate = np.all(np.abs(xy) < 1.5, axis=1)
    first_bar_x = -2 * pitch  # five bars centred on x = 0, as the simulator lays them
    on_bar = np.abs(((xy[:, 0] - first_bar_x + pitch / 2) % pitch) - pitch / 2) < (
        GRATE.bar_width_m / 2)
    top = xy[~in_grate | on_bar]
    holes = xy[in_grate & ~on_bar]
    top_points = np.column_stack([top, np.zeros(len(top))])
    crossing = np.column_stack([holes, np.zeros(len(holes))])
    stretch = (CAMERA_WORLD[2] - GRATE.floor_z) / CAMERA_WORLD[2]
    floor_points = CAMERA_WORLD + (crossing - CAMERA_WORLD) * stretch
    parts = [top_points, floor_points]
    if rock_top:
        square = rng.uniform(-0.45, 0.45, (15_000, 2)) + [0.2, 0.3]
        parts.append(np.column_stack([square, np.full(len(square), 0.5)]))
    points = np.vstack(parts)
    return points + rng.normal(0.0, 0.005, points.shape)


def _reference_pose(yaw_deg: float) -> np.ndarray:
    """Reference sensor -> true world: the camera at CAMERA_WORLD, tilted, turned by yaw."""
    pose = np.eye(4)
    pose[:3, :3] = (cv2.Rodrigues(np.radians(np.array([0.0, 0.0, yaw_deg])))[0]
                    @ cv2.Rodrigues(np.radians(np.array([170.0, 12.0, 0.0])))[0])
    pose[:3, 3] = CAMERA_WORLD
    return pose


@pytest.mark.parametrize(("rock_top", "camera_yaw_deg"), [(False, 0.0), (True, 33.0)])
def test_bar_top_plane_is_found_and_the_frame_follows_the_bars(rock_top, camera_yaw_deg):
    rng = np.random.default_rng(5)
    pose = _reference_pose(camera_yaw_deg)  # the camera's x is not along the bars
    world = _world_scene(rng, rock_top)
    in_reference = (world - pose[:3, 3]) @ pose[:3, :3]
    adjustment = zero_adjust([(in_reference, np.zeros(3))], CalibrationConfig(), grate=GRATE)
    true_to_found = adjustment.world_from_reference @ np.linalg.inv(pose)
    assert adjustment.bars_found
    assert np.degrees(np.arccos(true_to_found[2, 2])) < 0.2
    assert abs(true_to_found[2, 3]) < 0.003  # z = 0 on the bar tops, not on the rock top
    assert abs(true_to_found[:3, :3] @ [0.0, 1.0, 0.0] @ [0.0, 1.0, 0.0]) > np.cos(
        np.radians(0.5))  # world y along the bars
    assert adjustment.x_range == pytest.approx((-1.5, 1.5), abs=0.05)
    assert adjustment.y_range == pytest.approx((-1.5, 1.5), abs=0.05)
    assert np.abs(true_to_found[:2, 3]).max() < 0.05  # origin at the grate centre


def test_origin_option_moves_the_origin_and_the_printed_extent():
    rng = np.random.default_rng(6)
    pose = _reference_pose(0.0)
    in_reference = (_world_scene(rng, False) - pose[:3, 3]) @ pose[:3, :3]
    adjustment = zero_adjust([(in_reference, np.zeros(3))], CalibrationConfig(), grate=GRATE,
                             origin_m=np.array([0.0, -1.5, 0.0]))
    assert adjustment.y_range == pytest.approx((0.0, 3.0), abs=0.05)
    assert "y_range = [" in adjustment.grate_toml() and "top_z = 0.000" in adjustment.grate_toml()


def test_a_view_without_a_large_horizontal_plane_is_refused():
    rng = np.random.default_rng(7)
    wall = np.column_stack([rng.uniform(-2, 2, 20_000), rng.uniform(-1.5, 1.5, 20_000),
                            np.full(20_000, 3.0)])  # a wall 3 m ahead, image up is -y
    with pytest.raises(ZeroAdjustError, match="no near-horizontal plane"):
        zero_adjust([(wall, np.zeros(3))], CalibrationConfig(), grate=GRATE,
                    up_hint=np.array([0.0, -1.0, 0.0]))
