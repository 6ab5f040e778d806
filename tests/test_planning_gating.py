"""TargetGate: confirmation over consecutive frame sets, stable track ids, age and permission."""

from __future__ import annotations

import numpy as np
import pytest

from edge.config import PlanningConfig
from edge.model import Plan, Rock, Target
from edge.planning import TargetGate

CONFIG = PlanningConfig(confirm_frames=3, track_radius_m=0.15, max_age_s=0.5, track_forget_frames=2)


def _plan(time_s: float, centroids, *, frame_set_id: int = 0) -> Plan:
    """A plan with one oversize rock (and target, in the given order) per centroid."""
    rocks, targets = [], []
    for index, centroid in enumerate(centroids):
        centre = np.asarray(centroid, dtype=float)
        rocks.append(Rock(index, centre, np.full(3, 0.6), 100, np.arange(0)))
        targets.append(Target(index, centre + (0.05, 0.0, 0.3), np.array([0, 0, 1.0]), 5.0, index))
    return Plan(frame_set_id, time_s, rocks, [True] * len(rocks), targets)


def _feed(gate: TargetGate, centroids, time_s: float, *, allowed: bool = True) -> Plan:
    return gate.update(_plan(time_s, centroids), now_s=time_s + 0.05, allowed=allowed)


def test_target_is_released_only_after_confirm_frames_consecutive_frame_sets():
    gate = TargetGate(CONFIG)
    released = [len(_feed(gate, [(0, 0, 0.3)], 0.1 * k).targets) for k in range(5)]
    assert released == [0, 0, 1, 1, 1]


def test_released_target_carries_this_frame_sets_break_point_and_a_track_id():
    gate = TargetGate(CONFIG)
    for k in range(2):
        _feed(gate, [(0.01 * k, 0, 0.3)], 0.1 * k)
    plan = _feed(gate, [(0.02, 0, 0.3)], 0.2)
    (target,) = plan.targets
    np.testing.assert_allclose(target.break_point_m, (0.07, 0.0, 0.6))
    assert target.track_id >= 0
    assert plan.rocks and plan.oversize == [True]


def _unaimed(time_s: float, centroids) -> Plan:
    """`_plan` as the service makes it while the boom is busy: no break points, no targets."""
    plan = _plan(time_s, centroids)
    return Plan(plan.frame_set_id, time_s, plan.rocks, plan.oversize, [], aimed=False)


def test_a_plan_without_break_points_keeps_the_oversize_rocks_tracks_and_releases_nothing():
    gate = TargetGate(CONFIG)
    rocks = [(0, 0, 0.3), (1.0, 0.5, 0.3)]
    first = [target.track_id for target in
             [_feed(gate, rocks, 0.1 * k) for k in range(3)][-1].targets]
    for k in range(3, 3 + 2 * CONFIG.track_forget_frames):  # longer than tracks are kept unseen
        assert gate.update(_unaimed(0.1 * k, rocks), 0.1 * k + 0.05, allowed=True).targets == []
    confirming = [_feed(gate, rocks, 0.1 * k) for k in range(7, 10)]
    assert [len(plan.targets) for plan in confirming] == [0, 0, 2]  # confirmed afresh
    assert [target.track_id for target in confirming[-1].targets] == first


def test_one_missed_frame_set_restarts_confirmation():
    gate = TargetGate(CONFIG)
    _feed(gate, [(0, 0, 0.3)], 0.0)
    _feed(gate, [(0, 0, 0.3)], 0.1)
    _feed(gate, [], 0.2)
    released = [len(_feed(gate, [(0, 0, 0.3)], 0.3 + 0.1 * k).targets) for k in range(3)]
    assert released == [0, 0, 1]


def test_track_ids_are_stable_across_frame_sets_and_distinct_between_rocks():
    gate = TargetGate(CONFIG)
    ids = []
    for k in range(6):
        drift = 0.02 * k
        plan = _feed(gate, [(drift, 0, 0.3), (1.0 + drift, 0.5, 0.3)], 0.1 * k)
        ids.append({t.rock_id: t.track_id for t in plan.targets})
    assert ids[2] == ids[3] == ids[4] == ids[5]
    assert len(set(ids[5].values())) == 2


def _ids_by_place(plan: Plan) -> dict[tuple[float, ...], int]:
    centroids = {rock.id: rock.centroid_m for rock in plan.rocks}
    return {tuple(np.round(centroids[t.rock_id], 2)): t.track_id for t in plan.targets}


def test_track_id_follows_the_rock_when_the_segmenter_reorders_rocks():
    gate = TargetGate(CONFIG)
    for k in range(3):
        plan = _feed(gate, [(0, 0, 0.3), (1, 0, 0.3)], 0.1 * k)
    swapped = _feed(gate, [(1, 0, 0.3), (0, 0, 0.3)], 0.3)
    assert len(swapped.targets) == 2
    assert _ids_by_place(plan) == _ids_by_place(swapped)


def test_a_rock_that_jumps_beyond_the_track_radius_is_a_new_unconfirmed_track():
    gate = TargetGate(CONFIG)
    for k in range(3):
        first = _feed(gate, [(0, 0, 0.3)], 0.1 * k)
    assert first.targets
    jumped = _feed(gate, [(0.3, 0, 0.3)], 0.3)
    assert jumped.targets == []


def test_greedy_matching_gives_each_rock_its_nearest_track():
    gate = TargetGate(CONFIG)
    for k in range(3):
        plan = _feed(gate, [(0, 0, 0.3), (0.2, 0, 0.3)], 0.1 * k)
    ids = [t.track_id for t in plan.targets]
    # both move 0.08 m towards +x: rock 0 is now 0.12 m from track 1's old place but
    # 0.08 m from its own; greedy by distance must keep both ids
    plan = _feed(gate, [(0.08, 0, 0.3), (0.28, 0, 0.3)], 0.3)
    assert [t.track_id for t in plan.targets] == ids


def test_plan_older_than_max_age_releases_nothing():
    gate = TargetGate(CONFIG)
    for k in range(3):
        _feed(gate, [(0, 0, 0.3)], 0.1 * k)
    late = gate.update(_plan(0.3, [(0, 0, 0.3)]), now_s=0.3 + 0.51, allowed=True)
    assert late.targets == []
    assert late.rocks and late.oversize == [True]
    fresh = gate.update(_plan(0.4, [(0, 0, 0.3)]), now_s=0.45, allowed=True)
    assert len(fresh.targets) == 1


def test_not_allowed_releases_nothing_and_restarts_every_confirmation():
    gate = TargetGate(CONFIG)
    for k in range(3):
        _feed(gate, [(0, 0, 0.3)], 0.1 * k)
    confirmed_id = _feed(gate, [(0, 0, 0.3)], 0.3).targets[0].track_id
    assert _feed(gate, [(0, 0, 0.3)], 0.4, allowed=False).targets == []
    released = [_feed(gate, [(0, 0, 0.3)], 0.5 + 0.1 * k).targets for k in range(3)]
    assert [len(targets) for targets in released] == [0, 0, 1]
    assert released[2][0].track_id == confirmed_id


def test_repeated_or_out_of_order_plan_releases_nothing_and_does_not_count():
    gate = TargetGate(CONFIG)
    _feed(gate, [(0, 0, 0.3)], 1.0)
    _feed(gate, [(0, 0, 0.3)], 1.1)
    assert _feed(gate, [(0, 0, 0.3)], 1.1).targets == []
    assert _feed(gate, [(0, 0, 0.3)], 0.9).targets == []
    assert len(_feed(gate, [(0, 0, 0.3)], 1.2).targets) == 1


def test_plan_without_a_finite_timestamp_releases_nothing_and_does_not_count():
    gate = TargetGate(CONFIG)
    for k in range(3):
        _feed(gate, [(0, 0, 0.3)], 0.1 * k)
    assert gate.update(_plan(float("nan"), [(0, 0, 0.3)]), now_s=0.3, allowed=True).targets == []
    assert len(_feed(gate, [(0, 0, 0.3)], 0.3).targets) == 1


def test_track_unseen_longer_than_track_forget_frames_loses_its_id():
    gate = TargetGate(CONFIG)
    for k in range(3):
        plan = _feed(gate, [(0, 0, 0.3)], 0.1 * k)
    old_id = plan.targets[0].track_id
    for k in range(3):  # track_forget_frames = 2
        _feed(gate, [], 0.3 + 0.1 * k)
    for k in range(3):
        plan = _feed(gate, [(0, 0, 0.3)], 0.6 + 0.1 * k)
    assert plan.targets[0].track_id != old_id


def test_track_unseen_within_track_forget_frames_keeps_its_id():
    gate = TargetGate(CONFIG)
    for k in range(3):
        plan = _feed(gate, [(0, 0, 0.3)], 0.1 * k)
    old_id = plan.targets[0].track_id
    for k in range(2):
        _feed(gate, [], 0.3 + 0.1 * k)
    for k in range(3):
        plan = _feed(gate, [(0, 0, 0.3)], 0.5 + 0.1 * k)
    assert plan.targets[0].track_id == old_id


def test_released_targets_keep_the_plans_order_renumbered_from_zero():
    gate = TargetGate(CONFIG)
    for k in range(2):
        _feed(gate, [(0, 0, 0.3), (1, 1, 0.3)], 0.1 * k)
    # a third rock appears: only the two confirmed ones are released, in plan order
    plan = _feed(gate, [(2, 2, 0.3), (0, 0, 0.3), (1, 1, 0.3)], 0.2)
    assert [t.rock_id for t in plan.targets] == [1, 2]
    assert [t.order for t in plan.targets] == [0, 1]


@pytest.mark.parametrize("frames", [1, 5])
def test_confirm_frames_comes_from_the_config(frames):
    gate = TargetGate(PlanningConfig(confirm_frames=frames))
    released = [len(_feed(gate, [(0, 0, 0.3)], 0.1 * k).targets) for k in range(6)]
    assert released.index(1) == frames - 1
