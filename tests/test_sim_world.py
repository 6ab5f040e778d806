"""SimWorld: procedural piles on the grizzly, ground truth, scene life and dust."""

from __future__ import annotations

import threading
import time

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.context import SensorContext
from drivers.sim import Optics, SimWorld, ToFModel, shared_world
from drivers.sim.grate import bar_centres_x
from drivers.sim.optics import ViewUpdate
from drivers.sim.rocks import make_rock, split, volume_centroid
from drivers.sim.shared import WORLD_KEY
from edge.config import Config, load_config
from edge.poses import sensor_transforms

SMALL = Optics(width=160, height=120)


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config()


def _with_sim(config: Config, **sim) -> Config:
    return config.model_copy(update={"sim": config.sim.model_copy(update=sim)})


def _world_points(frame, pose):
    xyz = frame.xyz_m.reshape(-1, 3).astype(float)
    valid = np.all(np.isfinite(xyz), axis=1)
    return xyz[valid] @ pose[:3, :3].T + pose[:3, 3], frame.truth_ids.reshape(-1)[valid]


def test_rock_is_angular_convex_and_of_the_requested_size():
    rng = np.random.default_rng(3)
    for size in (0.3, 0.6, 1.0):
        rock = make_rock(rng, size)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(rock.vertices),
                                         o3d.utility.Vector3iVector(rock.triangles))
        assert mesh.is_watertight()
        assert 0.7 * size < rock.dims_m[0] <= 1.15 * size
        assert rock.dims_m[0] >= rock.dims_m[1] >= rock.dims_m[2]
        # broken faces: many triangles share a normal (flat facets), unlike a smooth blob
        mesh.compute_triangle_normals()
        normals = np.round(np.asarray(mesh.triangle_normals), 2)
        _, counts = np.unique(normals, axis=0, return_counts=True)
        assert counts.max() >= 2


def test_rock_lies_on_a_broken_face_with_its_centre_of_mass_above_it():
    rng = np.random.default_rng(8)
    for _ in range(5):
        rock = make_rock(rng, 0.7, max_tilt_deg=0.0)
        z = rock.vertices[:, 2]
        bottom = rock.vertices[z < z.min() + 1e-6]
        assert len(bottom) >= 3  # a face, not a corner, is down
        centre = volume_centroid(rock)
        # stable: the centre of mass projects inside the bottom face's bounding box
        assert np.all(centre[:2] >= bottom[:, :2].min(axis=0) - 1e-9)
        assert np.all(centre[:2] <= bottom[:, :2].max(axis=0) + 1e-9)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), azimuth=st.floats(0, np.pi),
       elevation=st.floats(-1.2, 1.2), offset=st.floats(-0.2, 0.2))
def test_split_pieces_keep_the_rocks_volume(seed, azimuth, elevation, offset):
    rock = make_rock(np.random.default_rng(seed), 0.8)
    normal = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                       np.sin(elevation)])
    pieces = split(rock, rock.centroid_m + offset * normal, normal)
    total = sum(_volume(piece) for piece in pieces)
    assert total == pytest.approx(_volume(rock), rel=1e-6)


def _volume(rock) -> float:
    corners = rock.vertices[rock.triangles] - rock.vertices.mean(axis=0)
    return abs(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum()
               ) / 6.0


def test_split_gives_two_convex_pieces_on_either_side_of_the_plane():
    rock = make_rock(np.random.default_rng(1), 0.8)
    pieces = split(rock, rock.centroid_m, np.array([1.0, 0.0, 0.0]))
    assert len(pieces) == 2
    x = rock.centroid_m[0]
    assert pieces[0].vertices[:, 0].max() <= x + 1e-9
    assert pieces[1].vertices[:, 0].min() >= x - 1e-9


def test_bars_leave_openings_of_the_mesh_size(config):
    grate = config.site.grate
    centres = bar_centres_x(grate)
    gaps = np.diff(centres) - grate.bar_width_m
    np.testing.assert_allclose(gaps, grate.mesh_m)
    assert centres.min() - grate.bar_width_m / 2 >= grate.x_range[0]
    assert centres.max() + grate.bar_width_m / 2 <= grate.x_range[1]


def test_a_load_lies_on_the_grate_within_the_configured_counts_and_sizes(config):
    world = SimWorld(config, seed=11, optics=SMALL)
    rocks = world.truth_rocks()
    boulders = [rock for rock in rocks if not rock.gravel]
    low, high = config.sim.rocks
    assert 1 <= len(boulders) <= high
    grate = config.site.grate
    for rock in rocks:
        assert rock.bounds_m[0, 2] > grate.floor_z
        assert rock.bounds_m[1, 2] > grate.top_z
        assert grate.x_range[0] <= rock.centroid_m[0] <= grate.x_range[1]
        assert rock.oversize == (rock.dims_m[1] > grate.mesh_m and not rock.gravel)
    for rock in boulders:
        assert rock.dims_m[0] <= 1.15 * config.sim.rock_size_m[1]
    assert any(rock.oversize for rock in rocks)


def test_rocks_are_stacked_some_resting_on_others(config):
    stacked, grate_top = 0, config.site.grate.top_z
    for seed in range(4):
        rocks = SimWorld(config, seed=seed, optics=SMALL).truth_rocks()
        stacked += sum(rock.bounds_m[0, 2] > grate_top + 0.1 for rock in rocks)
    assert stacked > 0


def test_same_seed_gives_the_same_scene_and_frames(config):
    pose = sensor_transforms(config)["left"]
    a, b = SimWorld(config, seed=5, optics=SMALL), SimWorld(config, seed=5, optics=SMALL)
    assert [r.id for r in a.truth_rocks()] == [r.id for r in b.truth_rocks()]
    for ra, rb in zip(a.truth_rocks(), b.truth_rocks(), strict=True):
        np.testing.assert_array_equal(ra.centroid_m, rb.centroid_m)
    fa = a.render("left", pose, seq=3, timestamp_s=0.0)
    fb = b.render("left", pose, seq=3, timestamp_s=0.0)
    np.testing.assert_array_equal(fa.xyz_m, fb.xyz_m)
    np.testing.assert_array_equal(fa.truth_ids, fb.truth_ids)
    other = SimWorld(config, seed=6, optics=SMALL).truth_rocks()
    assert [r.centroid_m.tolist() for r in other] != [r.centroid_m.tolist() for r in
                                                      a.truth_rocks()]


def test_real_resolution_frame_has_the_driver_contract(config):
    world = SimWorld(config, seed=2)
    pose = sensor_transforms(config)["right"]
    frame = world.render("right", pose, seq=9, timestamp_s=12.5)
    assert frame.xyz_m.shape == (480, 640, 3) and frame.xyz_m.dtype == np.float32
    assert frame.intensity.shape == (480, 640) and frame.intensity.dtype == np.uint16
    assert frame.confidence.dtype == np.uint16 and frame.truth_ids.dtype == np.int32
    assert (frame.sensor, frame.serial, frame.seq, frame.timestamp_s) == (
        "right", "SIM-RIGHT", 9, 12.5)
    invalid = ~np.isfinite(frame.xyz_m[..., 2])
    assert np.isnan(frame.xyz_m[invalid]).all()
    assert (frame.confidence[invalid] == 0).all() and (frame.truth_ids[invalid] == -1).all()
    assert 0.8 < 1 - invalid.mean() < 1.0


def test_truth_ids_mark_points_on_their_rock(config):
    # without flying pixels every return lies on a surface, so labels can be checked
    world = SimWorld(config, seed=4, optics=SMALL, model=ToFModel(flying_fraction=0.0))
    poses = sensor_transforms(config)
    rocks = {rock.id: rock for rock in world.truth_rocks()}
    for name, pose in poses.items():
        points, ids = _world_points(world.render(name, pose, seq=0, timestamp_s=0.0), pose)
        labelled = ids >= 0
        assert labelled.any()
        assert set(np.unique(ids[labelled])) <= set(rocks)
        for rock_id in np.unique(ids[labelled]):
            rock = rocks[int(rock_id)]
            margin = 0.03  # range noise
            lo, hi = rock.bounds_m[0] - margin, rock.bounds_m[1] + margin
            on_rock = points[ids == rock_id]
            assert np.all((on_rock >= lo) & (on_rock <= hi), axis=1).mean() > 0.99
        # the grate, station floor and pit are labelled -1 and lie at or below the bar tops
        assert np.percentile(points[~labelled, 2], 99) < 0.05


def test_default_poses_see_the_whole_grate_and_overlap(config):
    world = SimWorld(_with_sim(config, rocks=(0, 0), gravel=0), seed=1)
    grate = config.site.grate
    bins = [np.linspace(*grate.x_range, 11), np.linspace(*grate.y_range, 11)]
    seen = []
    for name, pose in sensor_transforms(config).items():
        points, _ = _world_points(world.render(name, pose, seq=0, timestamp_s=0.0), pose)
        top = points[np.abs(points[:, 2] - grate.top_z) < 0.03]
        hist, _, _ = np.histogram2d(top[:, 0], top[:, 1], bins=bins)
        seen.append(hist > 0)
    assert seen[0].all() and seen[1].all()


def test_both_sensors_put_the_same_surface_at_the_same_world_place(config):
    exact = ToFModel(flying_fraction=0.0, noise_base_m=0.0, noise_quadratic_m_per_m2=0.0)
    world = SimWorld(config, seed=1, model=exact)
    clouds = {}
    for name, pose in sensor_transforms(config).items():
        points, ids = _world_points(world.render(name, pose, seq=0, timestamp_s=0.0), pose)
        clouds[name] = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[ids >= 0]))
    gaps = np.asarray(clouds["left"].compute_point_cloud_distance(clouds["right"]))
    # where both see a rock they see it in the same place: with 6-7 mm pixel spacing a
    # point's nearest twin is 3.3 mm away (5.5 mm if one pose were off by only 1 cm)
    assert np.median(gaps) < 0.0045


def test_dust_adds_air_returns_and_lowers_the_valid_ratio(config):
    world = SimWorld(config, seed=8, optics=SMALL)
    pose = sensor_transforms(config)["left"]
    pile_top_z = max(rock.bounds_m[1, 2] for rock in world.truth_rocks())
    results = []
    for level in (0.0, 0.3, 0.8):
        frame = world.render("left", pose, seq=1, timestamp_s=0.0, dust=level)
        points, _ = _world_points(frame, pose)
        valid = np.isfinite(frame.xyz_m[..., 2]).mean()
        air = (points[:, 2] > pile_top_z + 0.1).sum() / frame.truth_ids.size
        low_conf = (frame.confidence[frame.confidence > 0] < 5000).mean()
        results.append((valid, air, low_conf))
    (valid0, air0, low0), (valid1, air1, low1), (valid2, air2, low2) = results
    assert air0 == 0.0 and air1 > 0.02 and air2 > air1
    assert valid2 < valid1 < valid0
    assert low2 > low1 > low0


def _with_channels(config: Config, left: int, right: int) -> Config:
    sensors = {name: sensor.model_copy(update={"multi_camera_channel": channel})
               for (name, sensor), channel in zip(config.sensors.items(), (left, right),
                                                  strict=True)}
    return config.model_copy(update={"sensors": sensors})


def test_two_cameras_on_one_multi_camera_channel_interfere(config):
    pose = sensor_transforms(config)["left"]
    results = {}
    for label, channels in (("apart", (0, 1)), ("same", (2, 2))):
        world = SimWorld(_with_channels(config, *channels), seed=8, optics=SMALL,
                         model=ToFModel(flying_fraction=0.0))
        clean = world.render("left", pose, seq=0, timestamp_s=0.0)
        frames = [world.render("left", pose, seq=seq, timestamp_s=0.0) for seq in range(1, 6)]
        depth = np.stack([frame.xyz_m[..., 2] for frame in frames])
        wrong = np.abs(depth - clean.xyz_m[..., 2]) > 0.2
        always = np.isfinite(depth).all(axis=0)
        results[label] = (np.median(np.std(depth[:, always], axis=0)), np.mean(wrong))
    assert results["same"][0] > 2 * results["apart"][0]
    assert results["apart"][1] == 0.0 and results["same"][1] > 0.01


def test_config_dust_applies_when_render_gets_none(config):
    pose = sensor_transforms(config)["left"]
    clear = SimWorld(config, seed=8, optics=SMALL).render("left", pose, seq=1, timestamp_s=0)
    dusty = SimWorld(_with_sim(config, dust=0.6), seed=8, optics=SMALL).render(
        "left", pose, seq=1, timestamp_s=0)
    assert np.isfinite(dusty.xyz_m[..., 2]).mean() < np.isfinite(clear.xyz_m[..., 2]).mean()


def test_striking_an_oversize_rock_breaks_it_and_changes_the_scene(config):
    world = SimWorld(config, seed=3, optics=SMALL)
    target = next(rock for rock in world.truth_rocks() if rock.oversize)
    pose = sensor_transforms(config)["left"]
    before = world.render("left", pose, seq=0, timestamp_s=0.0)
    version = world.version
    assert world.break_rock_near(np.r_[target.centroid_m[:2], target.bounds_m[1, 2]])
    assert world.version == version + 1
    ids = {rock.id for rock in world.truth_rocks()}
    assert target.id not in ids
    assert max(ids) > max(rock.id for rock in SimWorld(config, seed=3, optics=SMALL).truth_rocks())
    after = world.render("left", pose, seq=0, timestamp_s=0.0)
    assert target.id in before.truth_ids and target.id not in after.truth_ids


def test_small_rock_struck_falls_through_and_far_strike_misses(config):
    world = SimWorld(config, seed=3, optics=SMALL)
    version = world.version
    assert not world.break_rock_near(np.array([5.0, 5.0, 0.0]))
    assert not world.break_rock_near(np.array([np.nan, 0.0, 0.0]))
    assert world.version == version
    small = next(rock for rock in world.truth_rocks() if not rock.oversize)
    count = len(world.truth_rocks())
    assert world.break_rock_near(small.centroid_m)
    assert small.id not in {rock.id for rock in world.truth_rocks()}
    assert len(world.truth_rocks()) <= count - 1


def test_clearing_the_grate_brings_a_new_load_after_the_clear_delay(config):
    world = SimWorld(_with_sim(config, clear_delay_s=2.0, load_interval_s=100.0), seed=9,
                     optics=SMALL)
    assert not world.advance(0.0)
    for _ in range(50):
        oversize = [rock for rock in world.truth_rocks() if rock.oversize]
        if not oversize:
            break
        world.break_rock_near(oversize[0].centroid_m)
    assert not any(rock.oversize for rock in world.truth_rocks())
    version = world.version
    assert not world.advance(1.0)  # the grate was just seen clear
    assert not world.advance(2.5)
    assert world.advance(3.1)
    assert world.version == version + 1
    assert any(rock.oversize for rock in world.truth_rocks())


def test_a_load_is_dumped_on_top_every_load_interval(config):
    world = SimWorld(_with_sim(config, rocks=(2, 12), load_interval_s=5.0), seed=9,
                     optics=SMALL)
    world.advance(0.0)
    before = {rock.id for rock in world.truth_rocks()}
    assert not world.advance(4.0)
    assert world.advance(5.0)
    assert {rock.id for rock in world.truth_rocks()} - before


def test_a_due_load_can_be_dumped_without_blocking_the_caller(config):
    world = SimWorld(_with_sim(config, rocks=(2, 12), load_interval_s=5.0), seed=9,
                     optics=SMALL)
    pose = sensor_transforms(config)["left"]
    world.render("left", pose, seq=0, timestamp_s=0.0)
    world.advance(0.0, wait=False)
    version = world.version
    assert not world.advance(5.0, wait=False)  # returns before the load has landed
    deadline = time.monotonic() + 30.0
    while world.version == version and time.monotonic() < deadline:
        time.sleep(0.01)
    assert world.version == version + 1
    ids = {rock.id for rock in world.truth_rocks()}
    frame = world.render("left", pose, seq=1, timestamp_s=0.0)
    assert set(np.unique(frame.truth_ids[frame.truth_ids >= 0])) <= ids


def test_one_shared_world_per_context(config):
    config = _with_sim(config, process=False)
    context_a = SensorContext()
    world = shared_world(config, context_a)
    assert shared_world(config, context_a) is world
    assert context_a.holds(WORLD_KEY)
    assert shared_world(config, SensorContext()) is not world


def test_rendering_while_rocks_break_in_another_thread(config):
    world = SimWorld(config, seed=12, optics=SMALL)
    pose = sensor_transforms(config)["left"]
    errors: list[BaseException] = []

    def render() -> None:
        try:
            for seq in range(40):
                frame = world.render("left", pose, seq=seq, timestamp_s=0.0)
                assert frame.xyz_m.shape == (120, 160, 3)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
            errors.append(exc)

    thread = threading.Thread(target=render)
    thread.start()
    for rock in world.truth_rocks()[:4]:
        world.break_rock_near(rock.centroid_m)
    thread.join()
    assert not errors


def test_a_strike_recasts_the_views_as_a_full_cast_would(config):
    world = SimWorld(config, seed=3, optics=SMALL)
    poses = sensor_transforms(config)
    for name, pose in poses.items():
        world.render(name, pose, seq=0, timestamp_s=0.0)
    for _ in range(3):
        target = next(rock for rock in world.truth_rocks() if rock.oversize)
        assert world.break_rock_near(np.r_[target.centroid_m[:2], target.bounds_m[1, 2]])
    cached = {name: world.render(name, pose, seq=4, timestamp_s=0.0)
              for name, pose in poses.items()}
    world._views.clear()  # noqa: SLF001 - force full casts of the same geometry
    for name, pose in poses.items():
        fresh = world.render(name, pose, seq=4, timestamp_s=0.0)
        assert np.array_equal(cached[name].xyz_m, fresh.xyz_m, equal_nan=True)
        assert np.array_equal(cached[name].truth_ids, fresh.truth_ids)


def test_a_world_adopting_a_change_with_its_view_updates_images_it_without_casting(
        config, monkeypatch):
    """The station's render process applies the pixels the physics process re-cast."""
    physics, cameras = SimWorld(config, seed=3, optics=SMALL), SimWorld(config, seed=3,
                                                                        optics=SMALL)
    poses = sensor_transforms(config)
    for name, pose in poses.items():
        physics.view(name, pose)
        cameras.render(name, pose, seq=0, timestamp_s=0.0)
    base_version, before = physics.views()
    sent = {rock.id: rock for rock in physics.rocks}
    target = next(rock for rock in physics.truth_rocks() if rock.oversize)
    assert physics.break_rock_near(np.r_[target.centroid_m[:2], target.bounds_m[1, 2]])
    own = {rock.id: rock for rock in cameras.rocks}  # as the render process's link does
    rocks = tuple(rock if sent.get(rock.id) is not rock else own[rock.id]
                  for rock in physics.rocks)

    def no_cast(*_args, **_kwargs):
        raise AssertionError("a view given for the sensor's pose was cast again")

    monkeypatch.setattr("drivers.sim.world.cast", no_cast)
    version, after = physics.views()
    updates = {name: (pose, base_version, ViewUpdate.between(before[name][1], view))
               for name, (pose, view) in after.items()}
    assert all(0 < len(update.pixels) < len(view.range_m) / 2
               for (_, _, update), (_, view) in zip(updates.values(), after.values(),
                                                    strict=True))
    cameras.adopt(version, rocks, updates)
    assert cameras.version == physics.version
    for name, pose in poses.items():
        mine = cameras.render(name, pose, seq=5, timestamp_s=0.0)
        theirs = physics.render(name, pose, seq=5, timestamp_s=0.0)
        assert np.array_equal(mine.xyz_m, theirs.xyz_m, equal_nan=True)
        assert np.array_equal(mine.truth_ids, theirs.truth_ids)


def test_rocks_clear_of_a_struck_rock_keep_their_place(config):
    world = SimWorld(config, seed=3)
    rocks = world.truth_rocks()
    target = next(rock for rock in rocks if rock.oversize)
    lo, hi = target.bounds_m
    margin_m = 0.3  # beyond the reach of a chain of neighbours leaning on each other
    clear = [rock for rock in rocks if rock.id != target.id and (
        np.any(rock.bounds_m[0, :2] > hi[:2] + margin_m)
        or np.any(rock.bounds_m[1, :2] < lo[:2] - margin_m))]
    assert len(clear) >= 3
    assert world.break_rock_near(np.r_[target.centroid_m[:2], hi[2]])
    after = {rock.id: rock for rock in world.truth_rocks()}
    for rock in clear:
        assert np.array_equal(after[rock.id].centroid_m, rock.centroid_m)
