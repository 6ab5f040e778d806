"""Zero adjustment on synthetic grates: plane choice, bar direction, extent, refusal."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.zero_adjust import ZeroAdjustError, bar_angle, zero_adjust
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


def _sim_views(grate: dict, site: dict, rocks: bool = True
               ) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, GrateConfig]:
    """Both default sim sensors' points in the left sensor's frame (true poses, half
    resolution), the left sensor's true pose and the grate."""
    from drivers.sim import Optics, SimWorld
    from edge.config import load_config
    from edge.poses import sensor_transforms

    config = load_config()
    sim = config.sim.model_copy(update={
        "process": False, "seed": 4, "rocks": (3, 6) if rocks else (0, 0),
        "site": config.sim.site.model_copy(update=site)})
    config = config.model_copy(update={"sim": sim, "site": config.site.model_copy(update={
        "grate": config.site.grate.model_copy(update=grate)})})
    world = SimWorld(config, optics=Optics(width=320, height=240))
    poses = sensor_transforms(config)
    reference = np.linalg.inv(poses["left"])
    views = []
    for name, pose in poses.items():
        xyz = world.render(name, pose, seq=0, timestamp_s=0.0).xyz_m.reshape(-1, 3)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)].astype(float)
        to_reference = reference @ pose
        views.append((xyz @ to_reference[:3, :3].T + to_reference[:3, 3], to_reference[:3, 3]))
    return views, poses["left"], config.site.grate


def _assert_on_the_bar_tops(adjustment, left_pose: np.ndarray, grate: GrateConfig) -> None:
    true_to_found = adjustment.world_from_reference @ np.linalg.inv(left_pose)
    corners = np.array([[x, y, grate.top_z, 1.0] for x in grate.x_range for y in grate.y_range])
    assert np.abs((corners @ true_to_found.T)[:, 2]).max() < 0.003
    assert np.degrees(np.arccos(np.clip(true_to_found[2, 2], -1, 1))) < 0.2


@pytest.mark.parametrize(("grate", "site"), [
    ({"floor_z": -1.3}, {"surround": "floor", "floor_margin_m": 4.0}),
    ({"kind": "grid", "floor_z": -1.0}, {"surround": "floor"}),
    ({"floor_z": -1.6}, {"surround": "deck", "deck_side": "+x", "deck_offset_m": 0.5}),
    ({"kind": "grid", "floor_z": -1.6},
     {"surround": "deck", "deck_side": "-x", "deck_offset_m": -0.6}),
], ids=["floor-larger-than-the-grate", "grid-over-a-floor", "deck-above", "grid-deck-below"])
def test_the_bar_tops_are_found_over_a_larger_floor_and_beside_a_deck(grate, site):
    views, left_pose, grate_config = _sim_views(grate, site)
    adjustment = zero_adjust(views, CalibrationConfig(), grate=grate_config)
    _assert_on_the_bar_tops(adjustment, left_pose, grate_config)
    assert adjustment.x_range[1] - adjustment.x_range[0] < 3.6  # the grate, not the floor


def _two_grates(rng: np.random.Generator) -> np.ndarray:
    """A grizzly at z = 0 over a second one (a screen deck) at z = -0.6, over a floor at
    -1.8, all seen from CAMERA_WORLD: two planes that are both seen through."""
    xy = rng.uniform(-1.5, 1.5, (150_000, 2))
    pitch = GRATE.mesh_m + GRATE.bar_width_m
    upper = np.abs(((xy[:, 0] + pitch / 2) % pitch) - pitch / 2) < GRATE.bar_width_m / 2
    lower = np.abs(((xy[:, 1] + pitch / 2) % pitch) - pitch / 2) < GRATE.bar_width_m / 2
    parts = [np.column_stack([xy[upper], np.zeros(upper.sum())])]
    for mask, z in ((~upper & lower, -0.6), (~upper & ~lower, -1.8)):
        crossing = np.column_stack([xy[mask], np.zeros(mask.sum())])
        parts.append(CAMERA_WORLD + (crossing - CAMERA_WORLD) * (CAMERA_WORLD[2] - z)
                     / CAMERA_WORLD[2])
    points = np.vstack(parts)
    return points + rng.normal(0.0, 0.004, points.shape)


def test_two_see_through_planes_are_refused_unless_a_rough_pose_picks_one():
    rng = np.random.default_rng(8)
    pose = _reference_pose(0.0)
    in_reference = (_two_grates(rng) - pose[:3, 3]) @ pose[:3, :3]
    views = [(in_reference, np.zeros(3))]
    with pytest.raises(ZeroAdjustError, match=r"two planes 0\.6\d m apart.*--init"):
        zero_adjust(views, CalibrationConfig(), grate=GRATE)
    rough_top = np.linalg.inv(pose) @ [0.02, -0.03, 0.04, 1.0]  # 5 cm off the bar tops
    adjustment = zero_adjust(views, CalibrationConfig(), grate=GRATE, top_hint_m=rough_top[:3])
    true_to_found = adjustment.world_from_reference @ np.linalg.inv(pose)
    assert abs(true_to_found[2, 3]) < 0.003


def test_a_grate_covered_so_that_nothing_is_seen_through_is_refused():
    rng = np.random.default_rng(9)
    xy = rng.uniform(-2.5, 2.5, (60_000, 2))  # a solid slab: a deck, not a grate
    slab = np.column_stack([xy, np.zeros(len(xy))]) + rng.normal(0.0, 0.004, (len(xy), 3))
    pose = _reference_pose(0.0)
    with pytest.raises(ZeroAdjustError, match="seen through"):
        zero_adjust([((slab - pose[:3, 3]) @ pose[:3, :3], np.zeros(3))], CalibrationConfig(),
                    grate=GRATE)


def test_bar_angle_of_a_patch_narrower_than_two_bar_pitches_is_no_crash():
    """A single sensor's view of a layer can hold only a few openings in a strip
    narrower than the smoothing window (two pitches): no bars, not a traceback."""
    strip = np.random.default_rng(1).uniform([0.0, 0.0], [0.05, 0.05], (300, 2))
    assert bar_angle(strip, 0.1, 0.5) is None


def test_a_deck_read_as_seen_through_is_told_from_the_grate_by_one_sensors_own_view():
    """A tuning station (seed 103, layout 14: a grizzly, a deck 0.33 m below the bars
    0.2 m beside it): with both sensors' raw points the deck's plane takes in rock
    faces at its height across the gap, its footprint closes over the gap, and the
    floor seen down the gap reads as its openings, so two planes can be seen
    through (9 % of the deck's area, the limit 8 %: refused or not from run to
    run, as Open3D's threaded RANSAC draws its planes). The reference sensor's
    own zero adjustment (what `edge calibrate` hands the fused one without a
    rough pose) says which is the grate."""
    from calibration.registration import Prepared
    from drivers.sim import SimWorld
    from drivers.sim.layout import sample_layout
    from edge.commands.simulate import sim_poses
    from edge.config import load_config

    config = load_config()
    layouts = config.sim.layouts.model_copy(update={"sensor_height_m": (3.0, 4.5),
                                                    "baseline_m": (0.8, 3.0)})
    config = config.model_copy(update={"sim": config.sim.model_copy(
        update={"process": False, "layouts": layouts})})
    config = sample_layout(config, np.random.default_rng([103, 14, 1]))
    poses = sim_poses(config)
    world = SimWorld(config, seed=[103, 14])
    reference = np.linalg.inv(poses["left"])
    views, own = [], {}
    for name, pose in poses.items():
        xyz = world.render(name, pose, seq=0, timestamp_s=0.0).xyz_m[::2, ::2].reshape(-1, 3)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)].astype(float)
        own[name] = xyz
        to_reference = reference @ pose
        views.append((xyz @ to_reference[:3, :3].T + to_reference[:3, 3], to_reference[:3, 3]))
    grate = config.site.grate
    alone = Prepared(own["left"], 0.015).grate(config.calibration, grate)
    assert alone is not None
    adjustment = zero_adjust(views, config.calibration, grate=grate,
                             top_hint_m=alone.origin_in_reference_m)
    _assert_on_the_bar_tops(adjustment, poses["left"], grate)
