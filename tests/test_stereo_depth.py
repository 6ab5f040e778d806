"""Simulated stereo pairs, their rectification, and plane-sweep / SGBM depth against truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from drivers.sim.world import SimWorld, sim_pose, stereo_rig
from drivers.sim_config import SimSensorConfig
from edge.config import Config, SimConfig, StereoConfig
from edge.model import Frame
from edge.stereo.depth import StereoDepth
from edge.stereo.plane_sweep import plane_sweep_disparity
from edge.stereo.rectify import Rectifier


def _config(**stereo: object) -> Config:
    sensor = SimSensorConfig(camera="stereo", position_m=(-0.2, -1.6, 3.4),
                          look_at_m=(0.0, 0.0, 0.0), rate_hz=15.0)
    return Config(sensors={"cam": sensor}, sim=SimConfig(seed=11, process=False),
                  stereo=StereoConfig(**stereo))


@pytest.fixture(scope="module")
def rendered() -> tuple[Config, Frame]:
    config = _config()
    world = SimWorld(config)
    return config, world.render("cam", sim_pose(config, "cam"), seq=0, timestamp_s=0.0)


def test_a_simulated_stereo_sensor_renders_two_textured_pictures_with_truth(rendered):
    config, frame = rendered
    left, right = frame.images["left"], frame.images["right"]
    assert frame.xyz_m is None
    assert left.shape == right.shape == (480, 640) and left.dtype == np.uint8
    assert not np.array_equal(left, right)  # two viewpoints, independent noise
    assert frame.truth_ids.shape == frame.truth_depth_m.shape == (480, 640)
    rock = frame.truth_ids >= 0
    assert 0.02 < rock.mean() < 0.9
    # rocks at 3-4.5 m from the 3.4 m high camera; texture everywhere
    assert 2.5 < np.nanmedian(frame.truth_depth_m[rock]) < 5.0
    assert cv2.Laplacian(left, cv2.CV_32F)[rock].std() > 3.0


def test_dust_hazes_the_pictures_and_adds_speckle(rendered):
    config, clear = rendered
    world = SimWorld(config)
    dusty = world.render("cam", sim_pose(config, "cam"), seq=0, timestamp_s=0.0, dust=0.8)
    for side in ("left", "right"):
        assert dusty.images[side].std() < 0.7 * clear.images[side].std()  # contrast lost
        assert dusty.images[side].mean() > clear.images[side].mean()  # bright airlight


def test_rectified_rendered_pair_puts_matching_points_on_one_row(rendered):
    config, frame = rendered
    rectifier = Rectifier(stereo_rig(config, "cam").calibration())
    geometry = rectifier.geometry
    truth_depth = rectifier.rectify("left", frame.truth_depth_m, nearest=True)

    def track(source: np.ndarray, target: np.ndarray, points: np.ndarray,
              start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        found, status, _ = cv2.calcOpticalFlowPyrLK(
            source, target, points, start.copy(), winSize=(15, 15), maxLevel=1,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        return found, status.ravel() == 1

    left, right = rectifier.rectify_pair(frame.images["left"], frame.images["right"])
    # corners tracked left -> right, each started at the column its true depth predicts
    # (the search only has to find the row), kept where tracking back returns to them
    corners = cv2.goodFeaturesToTrack(left, 400, 0.01, 8)
    cols, rows = corners[:, 0, 0].astype(int), corners[:, 0, 1].astype(int)
    disparity = geometry.focal_px * geometry.baseline_m / truth_depth[rows, cols]
    corners = corners[np.isfinite(disparity)]
    start = corners.copy()
    start[:, 0, 0] -= disparity[np.isfinite(disparity)]
    matched, ok = track(left, right, corners, start)
    back, back_ok = track(right, left, matched, corners)
    ok &= back_ok & (np.linalg.norm(back - corners, axis=2).ravel() < 0.2)
    row_error = np.abs(matched[ok, 0, 1] - corners[ok, 0, 1])
    assert ok.sum() > 100
    assert np.median(row_error) < 0.5 and np.percentile(row_error, 90) < 1.0


@pytest.mark.parametrize("method", ["plane_sweep", "sgbm"])
def test_depth_matches_the_rendered_truth_on_rock_surfaces(rendered, method):
    config, frame = rendered
    depth = StereoDepth(stereo_rig(config, "cam").calibration(), _config(method=method).stereo)
    with_depth, result = depth.with_depth(frame)
    truth, ids = with_depth.truth_depth_m, with_depth.truth_ids
    rock = (ids >= 0) & np.isfinite(truth)
    valid = np.isfinite(result.depth_m)
    error = np.abs(result.depth_m - truth)[rock & valid] / truth[rock & valid]
    assert valid[rock].mean() > 0.85
    assert np.median(error) < 0.01
    # the cloud is the depth along the rectified left optical axis, metres
    assert with_depth.xyz_m.shape == (480, 640, 3) and with_depth.xyz_m.dtype == np.float32
    np.testing.assert_array_equal(with_depth.xyz_m[..., 2], result.depth_m)
    assert with_depth.normal_window_px == StereoConfig().normal_window_px
    assert np.isnan(with_depth.xyz_m[~valid]).all()


def _pair_of_a_dark_square_before_a_bright_background(
        near_px: int, far_px: int, box: tuple[int, int, int, int]) -> tuple[np.ndarray, ...]:
    """A rectified pair: a dark, faintly textured square (disparity `near_px`, rows and
    columns `box` in the left picture) before a bright, strongly textured background
    (`far_px`), both smooth noise fixed in the scene."""
    rng = np.random.default_rng(3)

    def texture(mean: float, std: float) -> np.ndarray:
        noise = cv2.GaussianBlur(rng.normal(0, 1, (480, 800)).astype(np.float32), (0, 0), 1.5)
        return mean + std * noise / noise.std()

    background, square = texture(150, 40), texture(45, 5)
    top, bottom, first, last = box
    rows, cols = np.mgrid[0:480, 0:640]
    in_rows = (rows >= top) & (rows < bottom)
    left = np.where(in_rows & (cols >= first) & (cols < last), square[rows, cols],
                    background[rows, cols + 100])
    seen = cols + near_px  # the square's column a right pixel sees
    right = np.where(in_rows & (seen >= first) & (seen < last),
                     square[rows, np.minimum(seen, 799)], background[rows, cols + far_px + 100])
    return tuple(np.clip(image, 0, 255).astype(np.uint8) for image in (left, right))


def test_a_faint_surface_before_a_contrasted_one_keeps_its_depth_to_its_outline():
    # a rock's dark shaded flank against the bright grate: the sweep's cost weighs every
    # pixel of a window alike, so the grate's plane does not win the flank's windows, and
    # a pixel by the outline takes the window on its own side
    config = _config()
    geometry = StereoDepth(stereo_rig(config, "cam").calibration(), config.stereo).geometry
    near_px, far_px, box = 48, 37, (180, 300, 260, 380)
    left, right = _pair_of_a_dark_square_before_a_bright_background(near_px, far_px, box)
    disparity = plane_sweep_disparity(left, right, geometry, config.stereo)
    square = disparity[box[0] + 4:box[1] - 4, box[2]:box[3]]
    own = np.abs(square - near_px) < 1
    # 0.66 and 0.71 by the mean-subtracted cost, 0.87 and 0.96 normalized, both without
    # shifting the windows
    assert own[:, :4].mean() > 0.9 and own[:, -4:].mean() > 0.9
    assert own.mean() > 0.93


def test_a_short_baseline_is_swept_at_full_resolution_and_a_long_one_halved():
    from dataclasses import replace

    from edge.stereo.plane_sweep import sweep_scale

    config = _config()
    geometry = StereoDepth(stereo_rig(config, "cam").calibration(), config.stereo).geometry
    long, short = replace(geometry, baseline_m=0.3), replace(geometry, baseline_m=0.12)
    assert sweep_scale(long, config.stereo) == 2  # 27.7 px at 6 m: 13.9 px halved
    assert sweep_scale(short, config.stereo) == 1  # 11 px at 6 m: 5.5 halved
    assert sweep_scale(short, _config(min_swept_disparity_px=0.0).stereo) == 2  # off
    assert sweep_scale(short, _config(downsample=4).stereo) == 1
    assert sweep_scale(long, _config(downsample=4).stereo) == 2


def test_a_short_baseline_pairs_full_resolution_sweep_has_fewer_bad_rock_pixels():
    # the sub-pixel fit errs by a fraction of a swept pixel: on a 0.12 m baseline the
    # halved pair leaves a rock at 4 m 8 px of disparity, and a fifth of its depth is off
    # by over 2 %
    sensor = SimSensorConfig(camera="stereo", position_m=(-0.2, -1.6, 3.4),
                             look_at_m=(0.0, 0.0, 0.0), rate_hz=15.0, baseline_m=0.12)
    config = _config().model_copy(update={"sensors": {"cam": sensor}})
    frame = SimWorld(config).render("cam", sim_pose(config, "cam"), seq=0, timestamp_s=0.0)
    bad = {}
    for name, floor in (("finer", config.stereo.min_swept_disparity_px), ("halved", 0.0)):
        settings = config.stereo.model_copy(update={"min_swept_disparity_px": floor})
        with_depth, result = StereoDepth(stereo_rig(config, "cam").calibration(),
                                         settings).with_depth(frame)
        truth = with_depth.truth_depth_m
        rock = (with_depth.truth_ids >= 0) & np.isfinite(truth) & np.isfinite(result.depth_m)
        assert rock.sum() > 0.8 * ((with_depth.truth_ids >= 0) & np.isfinite(truth)).sum()
        error = np.abs(result.depth_m[rock] - truth[rock]) / truth[rock]
        bad[name] = (error > 0.02).mean()
    assert bad["finer"] < 0.75 * bad["halved"]


def test_depth_of_a_pair_with_nothing_to_match_is_invalid_not_invented():
    config = _config()
    depth = StereoDepth(stereo_rig(config, "cam").calibration(), config.stereo)
    flat = np.full((480, 640), 128, np.uint8)
    assert np.isnan(depth.compute(flat, flat).depth_m).all()


def test_a_pair_of_the_wrong_size_is_refused_naming_the_sizes():
    config = _config()
    depth = StereoDepth(stereo_rig(config, "cam").calibration(), config.stereo)
    small = np.zeros((240, 320), np.uint8)
    with pytest.raises(ValueError, match="320 x 240"):
        depth.compute(small, small)


def test_the_image_dust_score_is_low_in_clear_air_and_blind_in_thick_dust(rendered):
    from edge.health.dust import image_dust_score

    config, clear = rendered
    health = config.health
    world = SimWorld(config)
    thick = world.render("cam", sim_pose(config, "cam"), seq=0, timestamp_s=0.0, dust=0.6)
    score = lambda frame: image_dust_score(frame.images["left"],  # noqa: E731
                                           health.image_contrast_clear,
                                           health.image_texture_clear)
    assert score(clear) < health.dust_degraded
    assert score(thick) >= health.dust_blind


def test_despeckle_removes_dust_motes_and_leaves_texture_alone(rendered):
    from edge.stereo.depth import despeckle

    _, frame = rendered
    picture = frame.images["left"].copy()
    picture[100:102, 200:202] = 255  # a 2 x 2 mote
    cleaned = despeckle(picture)
    assert cleaned[100:102, 200:202].max() < 200
    untouched = np.ones(picture.shape, bool)
    untouched[99:103, 199:203] = False
    changed = (cleaned != frame.images["left"]) & untouched
    assert changed.mean() < 0.01  # texture and noise stay (a few bright pixels of it go)


def test_a_clear_stereo_pair_is_clear_and_a_dusty_one_degraded_for_the_dust_monitor(rendered):
    from edge.health.dust import DustMonitor

    config, _ = rendered
    world = SimWorld(config)
    pose = sim_pose(config, "cam")
    depth = StereoDepth(stereo_rig(config, "cam").calibration(), config.stereo)

    def index(dust: float) -> float:
        monitor = DustMonitor(config, pose)
        for seq in range(3):
            frame, _ = depth.with_depth(world.render("cam", pose, seq=seq, timestamp_s=0.0,
                                                     dust=dust))
            reading = monitor.update(frame)
        return reading.index

    assert index(0.0) < 0.1  # its fewer valid pixels are not counted as dust
    assert index(0.3) >= config.health.dust_degraded


def test_a_stereo_frames_normals_take_its_window_and_a_tof_frames_fusions_unchanged():
    from dataclasses import replace

    from perception_support import overhead_frame

    from edge.config import load_config
    from edge.model import FrameSet
    from edge.perception.fusion import fuse
    from edge.perception.normals import organized_normals, orient_towards

    config = load_config()
    # a ToF frame's image normals (the geometric pipeline fits its own by default)
    geometric = config.pipeline.geometric.model_copy(update={"voxel_normals": False})
    config = config.model_copy(update={"pipeline": config.pipeline.model_copy(
        update={"geometric": geometric})})
    fusion = config.fusion
    frame, transform = overhead_frame()
    tof = fuse(FrameSet(0, {"top": frame}), {"top": transform}, config)
    world = frame.xyz_m @ transform[:3, :3].T.astype(np.float32) + transform[:3, 3]
    pixels = tof.source[:, 1]
    viewpoint = transform[:3, 3]
    # a ToF frame: [fusion]'s window and depth-edge step, exactly as before
    expected = orient_towards(organized_normals(
        world.astype(np.float32), pixels, fusion.normal_window_px, fusion.normal_max_step_m,
        fusion.normal_speckle_m), tof.points_m, viewpoint)
    np.testing.assert_allclose(tof.normals, expected, atol=1e-6)
    # a stereo frame: its own window, the step grown with it (its edge band kept here)
    config = config.model_copy(update={"stereo": config.stereo.model_copy(
        update={"edge_band_px": 0})})
    stereo = fuse(FrameSet(0, {"top": replace(frame, normal_window_px=13)}),
                  {"top": transform}, config)
    wide = orient_towards(organized_normals(
        world.astype(np.float32), pixels, 13, fusion.normal_max_step_m * 13 / 5,
        fusion.normal_speckle_m), tof.points_m, viewpoint)
    np.testing.assert_array_equal(stereo.source, tof.source)
    np.testing.assert_allclose(stereo.normals, wide, atol=1e-6)
    assert np.nanmax(np.abs(stereo.normals - tof.normals)) > 0.01
    assert StereoConfig().normal_window_px == 13 and fusion.normal_window_px == 5


def test_the_edge_band_is_the_pixels_near_a_depth_step_not_a_slope_or_a_hole():
    from edge.stereo.depth import edge_band

    depth = np.full((20, 30), 4.0, dtype=np.float32)
    depth[:, 15:] = 3.5  # a boulder's edge: 50 cm between columns 14 and 15
    band = edge_band(depth, 0.05, 3)
    assert band[:, 11:19].all() and not band[:, :11].any() and not band[:, 19:].any()
    ramp = 4.0 - 0.01 * np.arange(30, dtype=np.float32)[None, :].repeat(20, axis=0)
    ramp[5:9, 5:25] = np.nan  # a hole in the depth is no edge
    assert not edge_band(ramp, 0.05, 3).any()
    assert not edge_band(depth, 0.05, 0).any()  # 0: off


def test_a_depth_step_with_an_unmatched_gap_is_an_edge_when_the_gap_is_short():
    from edge.stereo.depth import edge_band

    depth = np.full((20, 30), 4.0, dtype=np.float32)
    depth[:, 15:] = 3.5  # a nearer rock from column 15 ...
    depth[:, 12:15] = np.nan  # ... the farther surface's 3 pixels beside it unmatched
    assert not edge_band(depth, 0.05, 3).any()  # only valid neighbours: no edge
    band = edge_band(depth, 0.05, 3, gap_px=3)  # the gap takes the farther depth
    assert band[:, 11:19].all() and not band[:, :11].any() and not band[:, 19:].any()
    assert not edge_band(depth, 0.05, 3, gap_px=2).any()  # a longer gap is not bridged


def test_bridging_a_rows_gaps_takes_the_farther_side_and_leaves_the_ends_and_long_runs():
    from edge.stereo.depth import bridge_row_gaps

    nan = np.nan
    depth = np.array([[nan, 3.0, nan, nan, 4.0, nan, nan, nan, 3.5, nan]], np.float32)
    bridged = bridge_row_gaps(depth, 2)
    np.testing.assert_array_equal(
        bridged, np.array([[nan, 3.0, 4.0, 4.0, 4.0, nan, nan, nan, 3.5, nan]], np.float32))
    np.testing.assert_array_equal(bridge_row_gaps(depth, 3)[0, 5:8], [4.0, 4.0, 4.0])
    assert np.isnan(bridge_row_gaps(depth, 0)[0, 2])


def test_fusion_leaves_a_stereo_frames_edge_band_out_and_a_tof_frames_in():
    from dataclasses import replace

    from perception_support import overhead_frame

    from edge.config import load_config
    from edge.model import FrameSet
    from edge.perception.fusion import fuse
    from edge.stereo.depth import edge_band

    config = load_config()
    frame, transform = overhead_frame()
    tof = fuse(FrameSet(0, {"top": frame}), {"top": transform}, config)
    stereo = fuse(FrameSet(0, {"top": replace(frame, normal_window_px=13)}),
                  {"top": transform}, config)
    band = edge_band(frame.xyz_m[..., 2], config.stereo.edge_step_m,
                     config.stereo.edge_band_px).reshape(-1)
    assert band[tof.source[:, 1]].any()  # the domes' rims are in the ToF frame's cloud
    np.testing.assert_array_equal(stereo.source, tof.source[~band[tof.source[:, 1]]])


def test_auto_exposure_puts_the_brightest_pixels_near_full_scale_within_its_range():
    from drivers.sim.stereo_camera import (
        AUTO_PERCENTILE,
        AUTO_RANGE_S,
        AUTO_TARGET,
        ImageModel,
        auto_exposure,
    )

    model = ImageModel()
    dark = np.linspace(0.0, 0.3, 10_000, dtype=np.float32)
    exposures = [auto_exposure(dark * gain, model) for gain in (1.0, 2.0)]
    assert exposures[0] == pytest.approx(2 * exposures[1], rel=1e-3)  # half as bright
    top = np.percentile(dark, AUTO_PERCENTILE) * exposures[0] / model.full_scale_exposure_s
    assert top == pytest.approx(AUTO_TARGET, rel=1e-3)
    assert exposures[0] > model.exposure_s  # a dark scene gets more than the fixed 4 ms
    assert auto_exposure(np.zeros(100, np.float32), model) == AUTO_RANGE_S[1]
    assert auto_exposure(np.full(100, 50.0, np.float32), model) == AUTO_RANGE_S[0]


def test_picture_noise_is_shot_noise_in_electrons_plus_read_noise():
    from drivers.sim.stereo_camera import ImageModel

    model = ImageModel(full_well_e=10_200.0, read_noise_e=8.0)  # 40 e- per grey level
    dark = model.noise_dn(np.float32(0.0))
    assert dark == pytest.approx(8.0 / 40.0)
    for signal in (10.0, 100.0, 250.0):  # Poisson: the variance is the electrons
        assert model.noise_dn(np.float32(signal)) ** 2 - dark ** 2 == pytest.approx(
            signal / 40.0, rel=1e-5)
    amplified = ImageModel(full_well_e=10_200.0, read_noise_e=8.0, gain=4.0)  # 10 e-/DN
    # at one grey level, four times fewer electrons: twice the shot noise
    assert amplified.noise_dn(np.float32(100.0)) == pytest.approx(
        np.sqrt(100.0 / 10.0 + (8.0 / 10.0) ** 2))


def test_a_pair_is_auto_exposed_unless_its_exposure_is_fixed(rendered):
    config, auto = rendered  # no exposure_time_s: auto exposure
    fixed_sensor = config.sensors["cam"].model_copy(update={"exposure_time_s": 0.004})
    assert config.sensors["cam"].auto_exposed and not fixed_sensor.auto_exposed
    fixed = config.model_copy(update={"sensors": {"cam": fixed_sensor}})
    frame = SimWorld(fixed).render("cam", sim_pose(fixed, "cam"), seq=0, timestamp_s=0.0)
    for picture in (frame.images["left"], auto.images["left"]):
        assert (picture == 255).mean() < 0.05  # the brightest few, not the scene, clip
    assert np.percentile(auto.images["left"], 98) > np.percentile(frame.images["left"], 98)


def test_exposure_auto_on_a_simulated_blaze_is_rejected_with_its_key(tmp_path):
    from edge.config import ConfigError, load_config

    site = tmp_path / "site.toml"
    site.write_text('[sensors.tof]\ndriver = "sim"\nposition_m = [0, 0, 3]\n'
                    'look_at_m = [0, 0, 0]\nexposure_auto = true\n')
    with pytest.raises(ConfigError, match=r"sensors\.tof"):
        load_config(site)


def _floor_and_block_scene():
    """An Open3D scene of a floor (z = 0, geometry 0) and a 1 m block on it (x, y in
    -0.5..0.5, geometry 1), for the renderer's shading."""
    import open3d as o3d

    floor = o3d.geometry.TriangleMesh.create_box(20.0, 20.0, 0.1).translate((-10, -10, -0.1))
    block = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0).translate((-0.5, -0.5, 0.0))
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in (floor, block):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def _floor_radiance(model, floor_x_m: list[float]) -> np.ndarray:
    """`cast_image`'s radiance of the floor points (x, 0, 0) seen from (-2, 0, 5) m, past
    the block."""
    from drivers.sim.stereo_camera import StereoRig, cast_image

    camera = np.eye(4)
    camera[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down
    camera[:3, 3] = (-2.0, 0.0, 5.0)
    rays = np.array([[x + 2.0, 0.0, 5.0] for x in floor_x_m])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    image = cast_image(_floor_and_block_scene(), np.array([-1, -1], np.int32),
                       np.array([0.5, 0.5]), camera, rays.astype(np.float32), StereoRig(),
                       model)
    return image.radiance


def test_the_floor_in_a_blocks_shadow_gets_only_the_ambient_light():
    from drivers.sim.stereo_camera import ImageModel

    # a floodlight low in +x: the block's shadow falls on the floor at x < -0.5
    model = ImageModel(light_m=(10.0, 0.0, 10.0), texture_contrast_other=0.0)
    shadowed, lit = _floor_radiance(model, [-1.2, 2.0])
    albedo = model.albedo_per_reflectivity * 0.5
    assert shadowed <= albedo * model.ambient * 1.001
    assert lit > albedo * (model.ambient + (1 - model.ambient) * 0.6)


def test_a_crevice_sees_less_ambient_light_than_an_open_surface():
    from drivers.sim.stereo_camera import ImageModel

    # the light straight above the block: no shadow on the floor beside it
    model = ImageModel(light_m=(0.0, 0.0, 50.0), texture_contrast_other=0.0)
    foot, near, open_ = _floor_radiance(model, [-0.52, -0.8, -3.0])
    albedo = model.albedo_per_reflectivity * 0.5
    direct = albedo * (1 - model.ambient)  # the light is nearly overhead everywhere
    assert open_ == pytest.approx(direct + albedo * model.ambient, rel=0.01)
    # the block hides most of the sky's lower half at its foot, less further off
    assert foot - direct < 0.8 * albedo * model.ambient
    assert foot < near < open_
