"""Planning on simulated blaze-101 scenes with the simulator's ideal segmentation.

The segmentation is the ground truth (each point labelled with its rock), so
this pins what planning alone does on realistic ToF data: noise, flying pixels,
occlusion in piles, rocks stacked on rocks.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim import SimWorld
from edge.config import load_config
from edge.model import FrameSet, Rock, Segmentation
from edge.perception.fusion import fuse
from edge.planning import TargetGate, make_plan
from edge.poses import sensor_transforms

CONFIG = load_config()
MIN_POINTS = 300  # rocks seen by fewer points are too occluded to judge


def _truth_plan(seed: int, world: SimWorld | None = None, seq: int = 0):
    """A plan of frame set `seq` of the world of `seed`, segmented by the ground truth."""
    world = world or SimWorld(CONFIG, seed=seed)
    transforms = sensor_transforms(CONFIG)
    time_s = 1.0 + seq / 30.0
    frames = {
        name: world.render(name, transforms[name], seq=seq, timestamp_s=time_s)
        for name in CONFIG.sensors
    }
    cloud = fuse(FrameSet(seq, frames), transforms, CONFIG)
    labels = np.full(len(cloud.points_m), -1, dtype=np.int32)
    rocks = []
    for truth_id in np.unique(cloud.truth_ids[cloud.truth_ids >= 0]):
        indices = np.flatnonzero(cloud.truth_ids == truth_id)
        labels[indices] = len(rocks)
        points = cloud.points_m[indices]
        rocks.append(
            Rock(int(truth_id), points.mean(axis=0), np.ptp(points, axis=0), len(indices), indices)
        )
    plan = make_plan(cloud, Segmentation(labels, rocks, cloud.normals), CONFIG)
    return world, cloud, plan


@pytest.fixture(scope="module")
def scenes():
    return [_truth_plan(seed) for seed in (3, 5)]


def test_oversize_flags_agree_with_the_simulators_sieve_truth(scenes):
    judged = agree = false_oversize = 0
    for world, _, plan in scenes:
        truth = {rock.id: rock for rock in world.truth_rocks()}
        for rock, oversize in zip(plan.rocks, plan.oversize, strict=True):
            if rock.n_points < MIN_POINTS:
                continue
            judged += 1
            agree += oversize == truth[rock.id].oversize
            false_oversize += oversize and not truth[rock.id].oversize
    assert judged >= 20
    assert agree / judged >= 0.85
    assert false_oversize <= 1


def test_every_target_lies_on_its_rock_and_faces_up_highest_first(scenes):
    for _, cloud, plan in scenes:
        assert plan.targets
        rocks = {rock.id: rock for rock in plan.rocks}
        tops = []
        for target in plan.targets:
            points = cloud.points_m[rocks[target.rock_id].point_indices]
            gap = np.linalg.norm(points - target.break_point_m, axis=1).min()
            assert gap < 0.03
            if not target.hard:
                assert target.normal[2] >= 0.85
            tops.append(points[:, 2].max())
        # each rock struck is within the tie of the highest one still waiting
        for position, top in enumerate(tops):
            assert top >= max(tops[position:]) - CONFIG.planning.order_tie_m


def test_targets_are_confirmed_over_noisy_consecutive_frames_with_stable_track_ids():
    world = SimWorld(CONFIG, seed=5)
    gate = TargetGate(CONFIG.planning)
    released = []
    for seq in range(4):  # same rocks, fresh sensor noise each frame
        _, _, plan = _truth_plan(5, world, seq)
        gated = gate.update(plan, now_s=plan.timestamp_s + 0.05, allowed=True)
        released.append({t.rock_id: t.track_id for t in gated.targets})
    assert released[0] == released[1] == {}
    assert released[2] and released[2] == released[3]
    assert len(released[2]) == len(plan.targets)
