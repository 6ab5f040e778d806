"""Registration + zero adjustment recover known simulated sensor poses (drivers.sim)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from calibration.calfile import CalibrationError
from calibration.registration import (
    Hypothesis,
    Prepared,
    RegistrationError,
    clearly_better,
    grate_region,
    grate_top_agreement,
    map_shift,
    mutual_see_through,
    mutual_view_check,
    rough_choice,
    see_through_fraction,
    view_check,
)
from calibration.sources import SensorCloud
from calibration.zero_adjust import ZeroAdjustment
from drivers.sim import SimWorld
from edge.commands.calibrate import solve
from edge.config import Config, load_config
from edge.geometry import look_at_transform

PIXEL_STEP = 2  # quarter resolution keeps the suite fast; accuracy targets still hold


def _config(tmp_path, rocks: tuple[int, int] = (4, 8)) -> Config:
    site = tmp_path / "site.toml"
    site.write_text(f"[sim]\nseed = 11\nrocks = [{rocks[0]}, {rocks[1]}]\n"
                    f"gravel = {0 if rocks == (0, 0) else 10}\n")
    return load_config(site)


def _clouds(config: Config, poses: dict[str, np.ndarray]) -> dict[str, SensorCloud]:
    world = SimWorld(config)
    clouds = {}
    for name, pose in poses.items():
        frame = world.render(name, pose, seq=0, timestamp_s=0.0)
        points = frame.xyz_m[::PIXEL_STEP, ::PIXEL_STEP].reshape(-1, 3).astype(np.float64)
        clouds[name] = SensorCloud(name, f"SN-{name}", points[np.all(np.isfinite(points), 1)],
                                   "sim")
    return clouds


def _nudged(pose: np.ndarray, degrees: tuple[float, float, float],
            metres: tuple[float, float, float]) -> np.ndarray:
    """A mounting pose that is a few degrees and centimetres off (a tape-measure guess)."""
    nudge = np.eye(4)
    nudge[:3, :3] = cv2.Rodrigues(np.radians(np.array(degrees)))[0]
    nudge[:3, 3] = metres
    return pose @ nudge


def _pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg) of estimate relative to truth."""
    delta = np.linalg.inv(truth) @ estimate
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(delta[:3, 3]) * 1000), float(angle)


def _check_world(transforms: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                 config: Config, max_mm: float = 2.0) -> None:
    names = list(truth)
    relative = np.linalg.inv(transforms[names[0]]) @ transforms[names[1]]
    true_relative = np.linalg.inv(truth[names[0]]) @ truth[names[1]]
    millimetres, degrees = _pose_error(relative, true_relative)
    assert millimetres < max_mm and degrees < 0.1, (millimetres, degrees)
    # estimated world <- true world; the true grate top is z = 0 over the grate area
    true_to_estimate = transforms[names[0]] @ np.linalg.inv(truth[names[0]])
    tilt_deg = np.degrees(np.arccos(np.clip(true_to_estimate[2, 2], -1, 1)))
    assert tilt_deg < 0.2
    (x0, x1), (y0, y1) = config.site.grate.x_range, config.site.grate.y_range
    corners = np.array([[x, y, 0.0, 1.0] for x in (x0, x1) for y in (y0, y1)])
    assert np.max(np.abs((corners @ true_to_estimate.T)[:, 2])) < 0.003


def test_known_poses_are_recovered_from_rough_mounting_poses(tmp_path):
    """The default station: two sensors 2.6 m apart on opposite sides; tape-measure poses."""
    config = _config(tmp_path)
    truth = {"a": look_at_transform(np.array([-1.2, -0.4, 3.0]), np.zeros(3)),
             "b": look_at_transform(np.array([1.2, 0.4, 3.0]), np.zeros(3))}
    rough = {"a": _nudged(truth["a"], (1.0, -1.5, 2.0), (0.03, -0.04, 0.02)),
             "b": _nudged(truth["b"], (-2.0, 1.0, -1.0), (-0.05, 0.02, 0.04))}
    calibration, adjustment = solve(_clouds(config, truth), config, rough)
    _check_world({n: s.transform for n, s in calibration.sensors.items()}, truth, config)
    assert adjustment.bars_found
    world_y_of_bars = calibration.sensors["a"].transform[:3, :3] @ np.linalg.inv(
        truth["a"])[:3, :3] @ np.array([0.0, 1.0, 0.0])
    assert abs(world_y_of_bars[1]) > np.cos(np.radians(0.5))  # y runs along the bars


def test_known_poses_are_recovered_without_a_rough_pose(tmp_path):
    """1.1 m apart on one side, aimed at different points; no prior at all: the grate each
    sensor sees on its own gives the starts."""
    config = _config(tmp_path)
    truth = {"a": look_at_transform(np.array([-0.6, -1.2, 3.2]), np.array([0.0, 0.2, 0.0])),
             "b": look_at_transform(np.array([0.5, -1.3, 3.0]), np.array([0.2, 0.0, 0.0]))}
    calibration, _ = solve(_clouds(config, truth), config, rough=None)
    assert calibration.sensors["b"].registered_to == "a"
    _check_world({n: s.transform for n, s in calibration.sensors.items()}, truth, config)


def test_empty_grate_without_rocks_is_still_registered_and_zeroed(tmp_path):
    """The 2 mm target is for a loaded grate. Without rocks only the bar sides hold the
    across-bar direction, and the wide normals that keep range noise out of the loaded
    layouts round the bar edges: 2.8 mm here (quarter resolution), so 4 mm is pinned."""
    config = _config(tmp_path, rocks=(0, 0))
    truth = {"a": look_at_transform(np.array([-1.2, -0.4, 3.0]), np.zeros(3)),
             "b": look_at_transform(np.array([1.2, 0.4, 3.0]), np.zeros(3))}
    rough = {"a": truth["a"], "b": _nudged(truth["b"], (1.0, 1.0, -1.5), (0.04, 0.03, -0.02))}
    calibration, adjustment = solve(_clouds(config, truth), config, rough)
    _check_world({n: s.transform for n, s in calibration.sensors.items()}, truth, config,
                 max_mm=4.0)
    assert adjustment.x_range[0] == pytest.approx(config.site.grate.x_range[0], abs=0.05)
    assert adjustment.x_range[1] == pytest.approx(config.site.grate.x_range[1], abs=0.05)


def test_a_sensor_that_sees_only_floor_is_refused_with_what_to_check(tmp_path):
    config = _config(tmp_path)
    poses = {"a": look_at_transform(np.array([-1.2, -0.4, 3.0]), np.zeros(3)),
             "b": look_at_transform(np.array([7.0, 7.0, 3.0]), np.array([9.0, 9.0, 0.0]))}
    with pytest.raises(CalibrationError, match="looks elsewhere"):
        solve(_clouds(config, poses), config, rough=None)


def test_an_alignment_hidden_behind_one_sensors_surface_is_caught_from_the_other_side():
    """B's patch moved 0.5 m behind the wall A sees is not in A's free space, but A's wall
    then stands in front of what B measured: only the check from both sides refuses it."""
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 120), np.linspace(-1, 1, 120)), -1)
    wall = np.column_stack([grid.reshape(-1, 2), np.full(grid[..., 0].size, 3.0)])
    patch = wall[np.all(np.abs(wall[:, :2]) < 0.4, axis=1)]
    behind = np.eye(4)
    behind[2, 3] = 0.5
    a, b = Prepared(wall, 0.015), Prepared(patch, 0.015)
    assert see_through_fraction(b, a, behind, 0.04) == 0.0
    assert mutual_see_through(b, a, behind, 0.04) > 0.9
    assert mutual_see_through(b, a, np.eye(4), 0.04) == 0.0


def test_a_pose_that_puts_one_view_off_the_other_reads_no_overlap_and_does_not_compete():
    """Moved 12 m aside, B's patch is nowhere in A's view: nothing to look past, so no
    see-through either; the missing overlap is what keeps such a pose from competing."""
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 120), np.linspace(-1, 1, 120)), -1)
    wall = np.column_stack([grid.reshape(-1, 2), np.full(grid[..., 0].size, 3.0)])
    a, b = Prepared(wall, 0.015), Prepared(wall[np.all(np.abs(wall[:, :2]) < 0.4, 1)], 0.015)
    aside = np.eye(4)
    aside[0, 3] = 12.0
    far, right = mutual_view_check(b, a, aside, 0.04), view_check(b, a, np.eye(4), 0.04)
    assert far.overlap == 0.0 and right.overlap > 0.5
    fits = {"fitness": 0.9, "rmse_m": 0.01}
    assert Hypothesis("far", aside, **fits, see_through=far.through,
                      overlap=far.overlap).score == -1.0
    assert Hypothesis("overlapping", aside, **fits, see_through=right.through,
                      overlap=right.overlap).score == 0.0


def test_a_best_answer_must_beat_the_next_by_see_through_and_rock_agreement():
    """The measured cases: a right answer (see-through 0.00005, rocks 0.83) against its
    mirror (0.003, rocks 0) is clear; two noise-level answers (0.001 and 0.002, or 0 and
    0.0015) are not; nor a bare grate's mirror that reads better by see-through with no
    rocks to agree; without rock figures (feature starts) 0.005 of see-through is needed;
    a rival that does not compete (fitness gate) never blocks."""
    apart = np.eye(4)
    apart[0, 3] = 2.0  # sensors 2 m apart

    def scored(see_through: float, rocks: float | None = 0.8,
               fitness: float = 0.6) -> Hypothesis:
        return Hypothesis("h", apart, fitness, 0.01, see_through, 0.5, rocks)

    assert clearly_better(scored(0.00005, 0.83), scored(0.003, 0.0))
    assert not clearly_better(scored(0.001), scored(0.002, 0.0))
    assert not clearly_better(scored(0.0), scored(0.0015, 0.0))
    assert not clearly_better(scored(0.0002, 0.0), scored(0.003, 0.0))  # bare grate mirror
    assert not clearly_better(scored(0.00005, None), scored(0.003, None))
    assert clearly_better(scored(0.00005, None), scored(0.006, None))
    assert clearly_better(scored(0.00005), scored(0.0, 0.9, fitness=0.2))


def _relative(degrees: float, metres: tuple[float, float, float]) -> np.ndarray:
    """Source -> target: the source 2.5 m along x, turned about z and moved by `metres`."""
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.radians(np.array([0.0, 0.0, degrees])))[0]
    pose[:3, 3] = np.array([2.5, 0.0, 0.0]) + metres
    return pose


def test_a_rough_pose_only_rules_out_answers_beyond_its_tolerance():
    """The rough pose (the truth with each sensor 10 cm and 5 degrees off, the most its
    tolerance allows) is one start among the others: the best answer within its
    tolerance wins even where the rough start's own answer settled elsewhere, a clearly
    better one beyond it refuses the rough pose as wrong, two answers within it that
    explain the clouds alike are refused as ambiguous, and none within it is refused."""
    config = load_config().calibration
    truth = _relative(0.0, (0.0, 0.0, 0.0))
    turn = cv2.Rodrigues(np.radians(np.array([0.0, 5.0, 0.0])))[0]
    target_off, source_off = np.eye(4), np.eye(4)
    target_off[:3, :3], target_off[:3, 3] = turn, (0.1, 0.0, 0.0)
    source_off[:3, :3], source_off[:3, 3] = turn.T, (0.0, 0.1, 0.0)
    guesses = [("pose", np.linalg.inv(target_off) @ truth @ source_off)]

    def scored(name: str, pose: np.ndarray, see_through: float,
               rocks: float | None = None) -> Hypothesis:
        return Hypothesis(name, pose, 0.6, 0.03, see_through, 0.5, rocks)

    right = scored("features-1", truth, 0.0002)
    bar_over = scored("pose", _relative(0.0, (0.45, 0.0, 0.0)), 0.098)
    mirror = scored("turned-180", _relative(180.0, (0.0, 0.0, 0.0)), 0.0001)
    assert rough_choice([mirror, right, bar_over], guesses, config) is right
    loaded_mirror = replace(mirror, see_through=0.033)
    wrong_rough = [("pose", _relative(180.0, (0.05, 0.0, 0.0)))]
    with pytest.raises(RegistrationError, match="the rough pose looks wrong"):
        rough_choice([right, loaded_mirror], wrong_rough, config)
    twin = scored("grate-0", _relative(0.0, (0.08, 0.0, 0.0)), 0.001)
    with pytest.raises(RegistrationError, match="ambiguous: .* within the rough pose's"):
        rough_choice([right, twin], guesses, config)
    with pytest.raises(RegistrationError, match="no alignment within the rough pose's"):
        rough_choice([mirror], guesses, config)
    tighter = config.model_copy(update={"rough_tolerance_m": 0.01, "rough_tolerance_deg": 0.5})
    with pytest.raises(RegistrationError, match="no alignment within the rough pose's"):
        rough_choice([right], guesses, tighter)


def test_the_map_shift_finds_where_two_views_of_the_rocks_agree():
    """Two views of one loaded grate top, the second shifted by (0.28, -0.16) m and each
    seeing a part of it: the height maps agree at the shift back, within a cell."""
    rng = np.random.default_rng(5)
    xy = rng.uniform(-1.5, 1.5, (60_000, 2))
    z = np.zeros(len(xy))
    for centre, radius, height in zip(rng.uniform(-1.2, 1.2, (8, 2)), rng.uniform(0.15, 0.4, 8),
                                      rng.uniform(0.2, 0.6, 8), strict=True):
        inside = np.linalg.norm(xy - centre, axis=1) < radius
        z[inside] = np.maximum(z[inside], height)
    scene = np.column_stack([xy, z])
    shifted = scene[scene[:, 0] > -0.8] + [0.28, -0.16, 0.0]
    shift = map_shift(shifted, scene[scene[:, 0] < 0.9], np.array([1.8, 1.8]), 0.4)
    assert np.allclose(shift, [-0.28, 0.16], atol=0.04)


def _turned_about_the_grate(pose: np.ndarray, degrees: float) -> np.ndarray:
    """`pose` carried around the grate centre's vertical axis (a mirror-image mounting)."""
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.radians(np.array([0.0, 0.0, degrees])))[0]
    return turn @ pose


def test_a_symmetric_empty_grate_is_refused_without_a_rough_pose(tmp_path):
    """Two sensors on one side of the bare, symmetric grate: the mirror answer (b turned
    180 degrees about the grate centre, 0.8 m from a) explains the clouds as well as the
    truth, and better by see-through (like bar sides overlaid on like). No rocks agree
    under either, so it is refused, not guessed, with what to give instead."""
    config = _config(tmp_path, rocks=(0, 0))
    truth = {"a": look_at_transform(np.array([-1.2, -0.4, 3.0]), np.zeros(3)),
             "b": look_at_transform(np.array([1.2, -0.4, 3.0]), np.zeros(3))}
    with pytest.raises(CalibrationError, match=r"ambiguous: .*--init FILE, or .*position_m"):
        solve(_clouds(config, truth), config, rough=None)


def test_a_mirror_rough_pose_is_refused_on_a_loaded_grate(tmp_path):
    """A rough pose that puts sensor b on the wrong side (turned 180 degrees about the
    grate centre): the truth, half a turn from it, explains the rocks clearly better, and
    nothing within the rough pose's tolerance competes, so the rough pose is refused as
    wrong, naming the half turn."""
    config = _config(tmp_path)
    truth = {"a": look_at_transform(np.array([-1.2, -0.4, 3.0]), np.zeros(3)),
             "b": look_at_transform(np.array([1.2, 0.4, 3.0]), np.zeros(3))}
    rough = {"a": truth["a"], "b": _turned_about_the_grate(truth["b"], 180.0)}
    with pytest.raises(CalibrationError, match=r"(the rough pose looks wrong: .* turned 180 deg|"
                       r"no alignment within the rough pose's tolerance .* 180 deg)"):
        solve(_clouds(config, truth), config, rough)


def test_the_grate_top_check_flags_a_sensor_whose_bar_tops_are_tilted_or_lifted():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1.5, 1.5, (20_000, 2))
    top = np.column_stack([xy, rng.normal(0.0, 0.004, len(xy))])
    tilt = cv2.Rodrigues(np.radians(np.array([0.4, 0.0, 0.0])))[0]
    ranges = ((-1.5, 1.5), (-1.5, 1.5))
    agree = grate_top_agreement({"a": top, "b": top[::-1] + [0.0, 0.0, 0.0005]}, *ranges)
    assert agree is not None and not agree.problem()
    tilted = grate_top_agreement({"a": top, "b": top @ tilt.T}, *ranges)
    assert tilted is not None and "one plane" in tilted.problem() and tilted.tilt_deg > 0.3
    lifted = grate_top_agreement({"a": top, "b": top + [0.0, 0.0, 0.006]}, *ranges)
    assert lifted is not None and lifted.step_m == pytest.approx(0.006, abs=0.001)
    assert "--init" in lifted.problem()
    assert grate_top_agreement({"a": top, "b": top + [5.0, 0.0, 0.0]}, *ranges) is None


def _own_grate(world_from_sensor: np.ndarray, x_range: tuple[float, float],
               y_range: tuple[float, float]) -> ZeroAdjustment:
    return ZeroAdjustment(world_from_sensor, x_range, y_range, 0.0, 0.003, 1000, True)


def test_the_final_refinement_region_holds_both_grates_and_rocks_not_the_floor_or_deck():
    """The final ICP registers one box, cut alike from both clouds: both sensors' own
    grates (each sees a part) 0.3 m wider, from the bars' sides up to the rocks; a deck
    below beside the grate and the floor seen through the openings (far, noisy
    surfaces whose normals the range noise tilts) stay out."""
    target_pose = np.eye(4)  # the target sensor's frame is its grate frame here
    source_pose = np.eye(4)
    source_pose[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, np.pi]))[0]  # the other side
    source_pose[:3, 3] = [2.0, 0.0, 0.0]
    target_from_source = np.linalg.inv(target_pose) @ source_pose
    source_grate = _own_grate(np.linalg.inv(source_pose), (-1.0, 1.5), (-1.5, 1.5))
    target_grate = _own_grate(target_pose, (-1.5, 1.0), (-1.5, 1.5))
    region = grate_region(source_grate, target_grate, target_from_source)
    assert region is not None
    world = np.array([[0.0, 0.0, 0.0], [1.4, 1.4, 0.0], [1.75, 0.0, -0.1], [0.2, 0.1, 1.2],
                      [0.0, 0.0, -0.8], [2.4, 0.0, -0.7], [-2.0, 0.0, 0.0]])
    expected = [True, True, True, True, False, False, False]
    assert list(region.inside(world, np.eye(4))) == expected
    in_source = world @ source_pose[:3, :3] - source_pose[:3, :3].T @ source_pose[:3, 3]
    assert list(region.inside(in_source, target_from_source)) == expected
    alone = grate_region(source_grate, None, target_from_source)
    assert alone is not None and list(alone.inside(world, np.eye(4)))[:2] == [True, True]
    assert grate_region(None, None, target_from_source) is None
