"""Simulated sites: grids with cross bars, a floor or deck around the grate, random
layouts drawn from [sim.layouts], and `edge simulate` drawing one per scene."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.sim import Optics, SimWorld
from drivers.sim.grate import bar_centres_x, bar_centres_y
from drivers.sim.layout import sample_layout
from edge.cli import main
from edge.commands.simulate import sim_poses
from edge.config import Config, ConfigError, load_config

SMALL = Optics(width=160, height=120)


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config()


def _site(config: Config, grate: dict | None = None, site: dict | None = None) -> Config:
    sim = config.sim.model_copy(update={
        "rocks": (0, 0), "gravel": 0, "process": False,
        "site": config.sim.site.model_copy(update=site or {})})
    return config.model_copy(update={
        "sim": sim,
        "site": config.site.model_copy(update={
            "grate": config.site.grate.model_copy(update=grate or {})})})


def _straight_down(world: SimWorld, xy: np.ndarray, top_m: float = 10.0) -> np.ndarray:
    """Height of the first surface under each (x, y), looking straight down."""
    import open3d as o3d

    rays = np.column_stack([xy, np.full(len(xy), top_m), np.tile([0.0, 0.0, -1.0],
                                                                 (len(xy), 1))])
    with world._lock:  # the test reaches into the world's scene
        scene = world._geometry.scene
    hits = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    return top_m - hits["t_hit"].numpy()


def test_a_grid_has_cross_bars_at_the_bar_pitch_and_square_openings(config):
    grid = _site(config, {"kind": "grid"})
    grate = grid.site.grate
    xs, ys = bar_centres_x(grate), bar_centres_y(grate)
    pitch = grate.mesh_m + grate.bar_width_m
    np.testing.assert_allclose(np.diff(ys), pitch)
    world = SimWorld(grid)
    on_cross_bar = np.column_stack([(xs[:-1] + xs[1:]) / 2, np.full(len(xs) - 1, ys[1])])
    in_opening = np.column_stack([(xs[:-1] + xs[1:]) / 2,
                                  np.full(len(xs) - 1, (ys[1] + ys[2]) / 2)])
    np.testing.assert_allclose(_straight_down(world, on_cross_bar), grate.top_z, atol=1e-4)
    np.testing.assert_allclose(_straight_down(world, in_opening), grate.floor_z, atol=1e-4)
    grizzly = SimWorld(_site(config))
    assert np.all(_straight_down(grizzly, on_cross_bar) < grate.top_z - 0.5)


def test_an_open_floor_below_reaches_past_the_grate_and_a_deck_stands_beside(config):
    floor = SimWorld(_site(config, {"floor_z": -1.4}, {"surround": "floor",
                                                       "floor_margin_m": 3.0}))
    outside = np.array([[3.5, 0.0], [-4.0, 2.0], [0.0, -4.4]])  # station floor before
    np.testing.assert_allclose(_straight_down(floor, outside), -1.4, atol=1e-4)
    deck = SimWorld(_site(config, {"floor_z": -1.4}, {
        "surround": "deck", "deck_side": "-y", "deck_offset_m": -0.5, "deck_width_m": 3.0}))
    beside = np.array([[0.0, -2.5], [1.5, -4.5], [-2.0, -3.0]])
    np.testing.assert_allclose(_straight_down(deck, beside), -0.5, atol=1e-4)
    np.testing.assert_allclose(_straight_down(deck, np.array([[0.0, 2.5]])), -1.4, atol=1e-4)


def test_a_deck_level_with_the_bars_is_rejected_with_its_key(tmp_path):
    site = tmp_path / "site.toml"
    site.write_text('[sim.site]\nsurround = "deck"\ndeck_offset_m = 0.0\n')
    with pytest.raises(ConfigError, match=r"config key sim\.site"):
        load_config(site)


def test_layouts_are_drawn_within_their_ranges_and_repeat_for_a_seed(config):
    ranges = config.sim.layouts
    drawn = [sample_layout(config, np.random.default_rng([5, i])) for i in range(40)]
    assert sample_layout(config, np.random.default_rng([5, 3])) == drawn[3]
    kinds = {c.site.grate.kind for c in drawn}
    surrounds = {c.sim.site.surround for c in drawn}
    assert kinds == set(ranges.kinds) and surrounds == set(ranges.surrounds)
    for layout in drawn:
        grate = layout.site.grate
        assert ranges.bar_width_m[0] <= grate.bar_width_m <= ranges.bar_width_m[1]
        assert ranges.mesh_m[0] <= grate.mesh_m <= ranges.mesh_m[1]
        drop = grate.top_z - grate.floor_z
        assert ranges.floor_drop_m[0] <= drop <= ranges.floor_drop_m[1]
        assert ranges.deck_offset_m[0] <= abs(layout.sim.site.deck_offset_m) \
            <= ranges.deck_offset_m[1]
        positions = np.array([s.position_m for s in layout.sensors.values()
                              if s.driver == "sim"])
        heights = positions[:, 2] - grate.top_z
        assert np.all((heights >= ranges.sensor_height_m[0])
                      & (heights <= ranges.sensor_height_m[1]))
        baseline = np.linalg.norm(positions[-1, :2] - positions[0, :2])
        assert ranges.baseline_m[0] - 1e-9 <= baseline <= ranges.baseline_m[1] + 1e-9
    yaws = [np.degrees(np.arctan2(*(np.subtract(c.sensors["right"].position_m,
                                                c.sensors["left"].position_m)[1::-1])))
            for c in drawn]
    assert np.ptp(np.mod(yaws, 360)) > 270  # any yaw, not one side
    rolls = [c.sensors["left"].roll_deg for c in drawn]
    assert min(rolls) < -90 and max(rolls) > 90


def test_a_stereo_pairs_baseline_is_drawn_last_within_its_range(config):
    """The pair's own baseline comes from `stereo_baseline_m` after every other draw,
    so the rest of the station is drawn as before; unset, the pair keeps its own."""
    ranges = config.sim.layouts.model_copy(update={"stereo_baseline_m": (0.1, 0.5)})
    stereo = config.model_copy(update={
        "sim": config.sim.model_copy(update={"layouts": ranges}),
        "sensors": {**config.sensors,
                    "left": config.sensors["left"].model_copy(update={"camera": "stereo"})}})
    kept = stereo.model_copy(update={"sim": config.sim})  # stereo_baseline_m unset
    baselines = []
    for i in range(20):
        tof = sample_layout(config, np.random.default_rng([6, i]))
        pair = sample_layout(stereo, np.random.default_rng([6, i]))
        assert pair.sensors["left"].position_m == tof.sensors["left"].position_m
        assert pair.sensors["right"] == tof.sensors["right"]
        unset = sample_layout(kept, np.random.default_rng([6, i]))
        assert unset.sensors["left"].baseline_m == config.sensors["left"].baseline_m
        baselines.append(pair.sensors["left"].baseline_m)
    assert min(baselines) >= ranges.stereo_baseline_m[0]
    assert max(baselines) <= ranges.stereo_baseline_m[1]
    assert np.ptp(baselines) > 0.2


def test_a_stereo_baseline_range_outside_a_pairs_is_rejected_with_its_key(tmp_path):
    site = tmp_path / "site.toml"
    site.write_text("[sim.layouts]\nstereo_baseline_m = [0.05, 0.4]\n")
    with pytest.raises(ConfigError, match=r"sim\.layouts"):
        load_config(site)


def test_a_drawn_layout_sees_the_grate_from_both_sensors(config):
    layout = sample_layout(config, np.random.default_rng([8, 1]))
    layout = _site(layout)
    world = SimWorld(layout, optics=SMALL)
    for name, pose in sim_poses(layout).items():
        frame = world.render(name, pose, seq=0, timestamp_s=0.0)
        xyz = frame.xyz_m.reshape(-1, 3)
        points = xyz[np.all(np.isfinite(xyz), axis=1)] @ pose[:3, :3].T + pose[:3, 3]
        on_grate = (np.abs(points[:, :2]) < 1.5).all(axis=1)
        assert on_grate.mean() > 0.3, name


def test_simulate_draws_a_station_per_scene_when_layouts_vary(tmp_path):
    site = tmp_path / "site.toml"
    site.write_text("[sim]\nrocks = [1, 2]\ngravel = 0\n[sim.layouts]\nvary = true\n")
    out = tmp_path / "scenes"
    assert main(["simulate", "--out", str(out), "--scenes", "2", "--seed", "4",
                 "--config", str(site)]) == 0
    documents = [json.loads((out / f"scene_{i:04d}.json").read_text()) for i in range(2)]
    assert documents[0]["sensors"]["left"]["transform"] \
        != documents[1]["sensors"]["left"]["transform"]
    assert {"surround", "deck_offset_m"} <= set(documents[0]["site"])
    assert documents[0]["grate"]["kind"] in ("grizzly", "grid")
    again = tmp_path / "again"
    assert main(["simulate", "--out", str(again), "--scenes", "1", "--seed", "4",
                 "--config", str(site)]) == 0
    assert json.loads((again / "scene_0000.json").read_text())["sensors"] \
        == documents[0]["sensors"]


def test_roll_turns_the_image_about_the_optical_axis():
    from edge.geometry import look_at_transform

    plain = look_at_transform(np.array([0.5, -1.0, 3.0]), np.zeros(3))
    turned = look_at_transform(np.array([0.5, -1.0, 3.0]), np.zeros(3), roll_deg=90.0)
    np.testing.assert_allclose(turned[:3, 2], plain[:3, 2])  # same optical axis
    np.testing.assert_allclose(turned[:3, 0], plain[:3, 1], atol=1e-12)  # x where y was
    np.testing.assert_allclose(turned[:3, 3], plain[:3, 3])
