"""Scoring a segmentation against ground truth, as the papers count.

Lampinen & Mattila 2021: a boulder is clustered correctly only when exactly one cluster
matches it one-to-one; merges (two boulders in one cluster) and splits (one
boulder in two clusters) fail. Here the match is point IoU >= 0.5 between the
boulder's points and the cluster's (which makes it unique both ways), and a
cluster that also holds more than half of another boulder's points is a
merge and fails both; a boulder whose matched cluster does not hold more than
half of its points is split (IoU exactly 0.5 at an even split) and fails.
Kern et al. 2024: XY Euclidean error and MAE per axis between the matched cluster's
centroid and the boulder's visible centroid (the mean of its points in the
same cloud).

Every boulder that fails gets the kind of its miss (`MISS_KINDS`, for the benchmark's
tables): `merge` (a cluster holds more than half of it and of another boulder),
`split` (at least two clusters hold a fifth of it each), `none` (no cluster holds any
of its points), else `partial` (its cluster misses too much of it or holds too much
else: the rest of it unlabelled, or gravel and background taken in).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IOU_MIN = 0.5
MISS_KINDS = ("merge", "split", "partial", "none")
SPLIT_SHARE = 0.2  # a piece holding this share of a boulder counts towards a split


@dataclass(frozen=True)
class Score:
    """Counts and centroid errors of one or more scored clouds."""

    boulders: int
    correct: int
    xy_errors_m: tuple[float, ...]
    axis_errors_m: tuple[tuple[float, float, float], ...]
    misses: tuple[tuple[int, str], ...] = ()  # (boulder id, one of MISS_KINDS) per miss

    @property
    def rate(self) -> float:
        return self.correct / self.boulders if self.boulders else 1.0

    def __add__(self, other: Score) -> Score:
        return Score(self.boulders + other.boulders, self.correct + other.correct,
                     self.xy_errors_m + other.xy_errors_m,
                     self.axis_errors_m + other.axis_errors_m, self.misses + other.misses)

    def among(self, members: set[int]) -> Score:
        """The one-to-one count of `members`, boulders this score counted, by their own
        outcomes in it: a boulder merged with one outside `members` stays a miss, where
        scoring `members` alone would pass it. Centroid errors are per score, not per
        boulder, so the result has none."""
        missed = tuple(miss for miss in self.misses if miss[0] in members)
        return Score(len(members), len(members) - len(missed), (), (), missed)


def visible_boulders(truth_ids: np.ndarray, boulder_ids: set[int],
                     min_points: int) -> set[int]:
    """The `boulder_ids` with at least `min_points` points in a cloud: those `score`
    counts."""
    ids, sizes = np.unique(np.asarray(truth_ids), return_counts=True)
    return {int(i) for i, n in zip(ids, sizes, strict=True)
            if int(i) in boulder_ids and n >= min_points}


def score(points_m: np.ndarray, labels: np.ndarray, truth_ids: np.ndarray,
          boulder_ids: set[int], min_points: int) -> Score:
    """Score one cloud: `labels` (-1 none) and `truth_ids` (-1 none) per point; boulders
    are the `boulder_ids` with at least `min_points` points in the cloud."""
    labels = np.asarray(labels)
    truth_ids = np.asarray(truth_ids)
    ids, sizes = np.unique(truth_ids[truth_ids >= 0], return_counts=True)
    boulders = [int(i) for i, n in zip(ids, sizes, strict=True)
                if int(i) in boulder_ids and n >= min_points]
    if not boulders:
        return Score(0, 0, (), ())
    clusters, cluster_sizes = np.unique(labels[labels >= 0], return_counts=True)
    cluster_size = dict(zip(clusters.tolist(), cluster_sizes.tolist(), strict=True))
    truth_size = dict(zip(ids.tolist(), sizes.tolist(), strict=True))
    both = (labels >= 0) & (truth_ids >= 0)
    pairs, shared = np.unique(np.column_stack([truth_ids[both], labels[both]]), axis=0,
                              return_counts=True)
    holds: dict[int, list[int]] = {}  # cluster -> boulders with more than half inside
    best: dict[int, tuple[float, int]] = {}
    majority: set[tuple[int, int]] = set()
    for (truth, cluster), common in zip(pairs.tolist(), shared.tolist(), strict=True):
        if truth in boulders and common * 2 > truth_size[truth]:
            holds.setdefault(cluster, []).append(truth)
            majority.add((truth, cluster))
        iou = common / (truth_size[truth] + cluster_size[cluster] - common)
        if iou >= best.get(truth, (0.0, -1))[0]:
            best[truth] = (iou, cluster)
    pieces: dict[int, list[int]] = {}  # boulder -> points in each cluster holding some
    for (truth, _), common in zip(pairs.tolist(), shared.tolist(), strict=True):
        pieces.setdefault(truth, []).append(common)
    correct, xy, axes, misses = 0, [], [], []
    for truth in boulders:
        iou, cluster = best.get(truth, (0.0, -1))
        if (iou < IOU_MIN or (truth, cluster) not in majority
                or len(holds.get(cluster, [])) > 1):
            misses.append((truth, _miss_kind(truth, truth_size[truth], holds,
                                             pieces.get(truth, []))))
            continue
        correct += 1
        error = points_m[labels == cluster].mean(axis=0) - points_m[truth_ids == truth].mean(axis=0)
        xy.append(float(np.hypot(error[0], error[1])))
        axes.append(tuple(float(e) for e in np.abs(error)))
    return Score(len(boulders), correct, tuple(xy), tuple(axes), tuple(misses))


def _miss_kind(truth: int, size: int, holds: dict[int, list[int]], pieces: list[int]) -> str:
    """The kind of a missed boulder's miss (module docstring): `pieces` are its point
    counts in each cluster holding some of it."""
    if any(truth in held and len(held) > 1 for held in holds.values()):
        return "merge"
    if not pieces:
        return "none"
    if sum(common >= SPLIT_SHARE * size for common in pieces) >= 2:
        return "split"
    return "partial"
