"""Benchmark scoring: one-to-one (Lampinen & Mattila 2021), centroid errors (Kern et al. 2024)."""

from __future__ import annotations

import numpy as np

from edge.perception.scoring import score, visible_boulders

POINTS = np.column_stack([np.arange(40, dtype=float), np.zeros(40), np.zeros(40)])
TRUTH = np.repeat([0, 1], 20)


def test_a_perfect_segmentation_clusters_every_boulder_with_zero_error():
    result = score(POINTS, TRUTH.copy(), TRUTH, {0, 1}, 1)
    assert (result.boulders, result.correct) == (2, 2)
    assert result.xy_errors_m == (0.0, 0.0)


def test_a_merge_of_two_boulders_fails_both():
    result = score(POINTS, np.zeros(40, int), TRUTH, {0, 1}, 1)
    assert result.correct == 0


def test_a_large_boulder_merged_with_most_of_a_small_one_fails_both():
    points = np.column_stack([np.arange(110, dtype=float), np.zeros(110), np.zeros(110)])
    truth = np.repeat([0, 1], [100, 10])
    labels = np.zeros(110, int)
    labels[-2:] = -1  # 8 of the small boulder's 10 points are in the big cluster
    assert score(points, labels, truth, {0, 1}, 1).correct == 0


def test_a_group_of_boulders_keeps_a_merge_with_a_boulder_outside_it_as_a_miss():
    points = np.column_stack([np.arange(130, dtype=float), np.zeros(130), np.zeros(130)])
    truth = np.repeat([0, 1, 2], [100, 10, 20])
    labels = np.repeat([0, 0, 1], [100, 10, 20])  # the small boulder 1 merged into 0
    whole = score(points, labels, truth, {0, 1, 2}, 1)
    assert score(points, labels, truth, {0, 2}, 1).correct == 2  # alone, 0 would pass
    group = whole.among({0, 2} & visible_boulders(truth, {0, 1, 2}, 1))
    assert (group.boulders, group.correct, dict(group.misses)) == (2, 1, {0: "merge"})
    assert visible_boulders(truth, {0, 1, 2}, 15) == {0, 2}


def test_a_split_boulder_fails():
    labels = TRUTH.copy()
    labels[:10] = 5
    result = score(POINTS, labels, TRUTH, {0, 1}, 1)
    assert result.correct == 1


def test_boulders_with_too_few_points_and_gravel_are_not_counted():
    result = score(POINTS, TRUTH.copy(), TRUTH, {0}, 1)
    assert result.boulders == 1
    assert score(POINTS, TRUTH.copy(), TRUTH, {0, 1}, 21).boulders == 0


def test_centroid_error_is_measured_against_the_visible_points():
    labels = TRUTH.copy()
    labels[19] = 1  # boulder 0 loses a point to boulder 1's cluster
    result = score(POINTS, labels, TRUTH, {0, 1}, 1)
    assert result.correct == 2
    assert np.isclose(result.xy_errors_m[0], 0.5)  # mean of 0..18 vs 0..19
    assert result.rate == 1.0


def test_each_miss_is_named_by_its_kind():
    big = np.column_stack([np.arange(100, dtype=float), np.zeros(100), np.zeros(100)])
    truth = np.repeat([0, 1, 2, 3, 4], 20)
    labels = np.full(100, -1)
    labels[:40] = 0           # boulders 0 and 1 in one cluster: a merge
    labels[40:50] = 1         # boulder 2 in two halves: a split
    labels[50:60] = 2
    labels[60:68] = 3         # boulder 3: 8 of 20 points, the rest unlabelled
    result = score(big, labels, truth, {0, 1, 2, 3, 4}, 1)  # boulder 4: no cluster
    assert result.correct == 0
    assert dict(result.misses) == {0: "merge", 1: "merge", 2: "split", 3: "partial",
                                   4: "none"}
