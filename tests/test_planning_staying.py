"""StayWatch and make_plan: a near-mesh rock that stays in place becomes oversize (fake time)."""

from __future__ import annotations

import numpy as np
from mesh_support import box

from edge.config import PlanningConfig, load_config
from edge.model import FusedCloud, Rock, Segmentation
from edge.planning import make_plan
from edge.planning.staying import StayWatch

WATCH = PlanningConfig(stay_s=10.0, stay_radius_m=0.1, stay_forget_s=2.0)
HERE = np.array([[0.2, -0.3, 0.25]])


def _answers(watch: StayWatch, times_s, centroids=HERE) -> list[bool]:
    return [watch.update(centroids, time_s)[0] for time_s in times_s]


def test_a_rock_in_place_has_stayed_from_stay_s_on_and_is_counted_once():
    watch = StayWatch(WATCH)
    counted = []
    answers = []
    for time_s in np.arange(0.0, 13.0, 1.0):
        answers.append(watch.update(HERE, float(time_s))[0])
        counted.append(watch.newly_stayed)
    assert answers == [False] * 10 + [True] * 3
    assert counted == [0] * 10 + [1, 0, 0]


def test_a_rock_that_moves_further_than_the_radius_starts_its_stay_again():
    watch = StayWatch(WATCH)
    _answers(watch, [0.0, 5.0])
    jitter = HERE + (0.05, 0.05, 0.0)  # within the radius of where the stay began
    assert _answers(watch, [9.0, 10.0], jitter) == [False, True]
    moved = HERE + (0.3, 0.0, 0.0)
    assert _answers(watch, [11.0, 20.0, 21.0], moved) == [False, False, True]


def test_brief_misses_keep_the_clock_and_a_long_absence_forgets_the_rock():
    watch = StayWatch(WATCH)
    _answers(watch, [0.0, 4.0])
    watch.update(np.empty((0, 3)), 5.0)  # hidden (the boom in view) for a moment
    assert _answers(watch, [5.5, 10.0]) == [False, True]
    watch.update(np.empty((0, 3)), 11.0)
    watch.update(np.empty((0, 3)), 13.0)  # unseen 3 s > stay_forget_s
    assert _answers(watch, [13.5, 23.0, 23.5]) == [False, False, True]


def test_two_rocks_are_watched_apart_and_old_or_repeated_times_change_nothing():
    watch = StayWatch(WATCH)
    both = np.vstack([HERE, HERE + (1.0, 0.0, 0.0)])
    watch.update(both[:1], 0.0)
    watch.update(both, 5.0)
    assert watch.update(both, 5.0) == [False, False]  # not newer
    assert watch.update(both, float("nan")) == [False, False]
    assert watch.update(both, 10.0) == [True, False]
    assert watch.update(both, 15.0) == [True, True]


def test_stay_s_zero_turns_the_rule_off():
    watch = StayWatch(WATCH.model_copy(update={"stay_s": 0.0}))
    assert not watch.enabled
    assert _answers(watch, [0.0, 100.0]) == [False, False]


def _scene(meshes):
    """A fused cloud's points and an ideal segmentation of `meshes` (tops and flanks)."""
    points, rocks, start = [], [], 0
    for index, mesh in enumerate(meshes):
        xyz = np.asarray(mesh.sample_points_uniformly(3000).points)
        xyz = xyz[xyz[:, 2] > 0.005]
        rocks.append(Rock(index, xyz.mean(axis=0), np.ptp(xyz, axis=0), len(xyz),
                          np.arange(start, start + len(xyz))))
        points.append(xyz)
        start += len(xyz)
    labels = np.concatenate([np.full(len(p), i, dtype=np.int32) for i, p in enumerate(points)])
    return np.concatenate(points), Segmentation(labels, rocks)


def test_make_plan_targets_a_near_mesh_rock_that_stayed_and_says_why():
    config = load_config()  # mesh_m 0.5
    config = config.model_copy(update={"planning": config.planning.model_copy(
        update={"stay_s": 1.0, "stay_margin_m": 0.1})})
    points, segmentation = _scene([
        box((0.45, 0.45, 0.3), (-0.8, -0.6)),  # passes by its size, but near the mesh
        box((0.25, 0.25, 0.2), (0.5, 0.5)),  # well under the mesh: never watched
        box((0.7, 0.7, 0.6), (0.3, -0.9)),  # oversize by its size
    ])
    watch = StayWatch(config.planning)
    plans = [make_plan(FusedCloud(frame_set_id=k, timestamp_s=0.5 * k, points_m=points),
                       segmentation, config, stays=watch) for k in range(3)]
    assert [plan.oversize for plan in plans] == [[False, False, True]] * 2 + [[True, False, True]]
    assert [sorted(t.rock_id for t in plan.targets) for plan in plans] == [[2], [2], [0, 2]]
    last = plans[-1]
    assert [last.oversize_reason(index) for index in range(3)] == ["stayed", None, "size"]
    assert {t.rock_id: t.stayed for t in last.targets} == {0: True, 2: False}
    alone = make_plan(FusedCloud(frame_set_id=9, timestamp_s=9.0, points_m=points),
                      segmentation, config)
    assert alone.oversize == [False, False, True] and alone.stayed == [False] * 3
