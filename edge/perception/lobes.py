"""Lobe merge: clusters of one rock that meet along a long seam without a crease become one.

The flood fill stops wherever the surface bends inwards (`fill_concavity_deg`), and the
merge stage joins pieces whose seam is mostly convex (`merge_max_concave`). A rock that is
not convex (a waist between two lobes, a hollow where a piece broke out) keeps a valley of
its own: its pieces meet along a concave seam, which those rules read as the valley
between two rocks, and stay apart. Their seam differs from the one between two rocks in
three ways the voxel normals and heights show:

* no crease: the waist of one rock is a smooth groove, so the voxels along it keep their
  normals (their neighbourhood's surface variation stays under `normal_max_variation`),
  where two rocks meet at a sharp bend whose voxels lose theirs;
* length: the groove runs across the rock's whole width, so the two pieces share a seam
  long for the smaller piece's size, where two rocks that merely touch share a short one;
* height: the groove runs over the rock's top, so the larger piece rises little above it,
  where a small rock lying against a tall one's flank meets it far below its top; but it
  is a groove, below the larger piece's top, where two rocks side by side can meet along a
  smooth seam at the height of the larger one's top (bench_stereo's varied stations,
  tuning seed 9 scene 18 at dust 0.03, a ToF frame alone: a cobble's piece and an
  irregular rock, the seam 0.00 m below the larger one's top, none of its voxels creased).

On tuning seeds 61, 41 and 47 (16 scenes each, both paths, clean and dust 0.03; the
seams with at least 10 voxel pairs between the clusters this stage receives, each cluster
named by the rock most of its points belong to): the rule joined 141 seams, 134 of them
between pieces of one rock and 7 with a gravel stone on one side (none between two
boulders); with 0.3 pairs per voxel instead of 0.5 it joined 155 and 14, one of them two
boulders. Seams between pieces of one rock lie deep too (a quarter of the joined ones over
0.2 m below the larger piece's top), so the depth bound is loose; a small stone resting on
a boulder's smooth flank passes all three tests and joins it.

Only where the segmenter fitted the normals on its voxel grid (files, ToF frames by
default): image normals have no surface-variation test, so their seams carry no crease
mark of this kind.
"""

from __future__ import annotations

import numba
import numpy as np

from edge.union_find import component_labels, find_root

#: a seam of fewer voxel pairs is a touch point: its creased share says nothing
MIN_SEAM_PAIRS = 10


def merge_lobes(label: np.ndarray, first: np.ndarray, second: np.ndarray,
                creased: np.ndarray, height_m: np.ndarray, max_creased: float,
                min_seam_ratio: float, min_seam_depth_m: float, max_seam_depth_m: float
                ) -> np.ndarray:
    """Cluster per voxel (-1: none, others 0..K-1) after joining every two clusters whose
    seam (`first`/`second`: the voxel pairs within the search radius) has at least
    `MIN_SEAM_PAIRS` pairs and `min_seam_ratio` pairs per voxel of the smaller cluster, at
    most `max_creased` of whose voxels are `creased` (no normal), and whose voxels' median
    height (`height_m`, per voxel) lies at least `min_seam_depth_m` and at most
    `max_seam_depth_m` below the larger cluster's top (the 95th percentile of its voxels'
    heights). Joins are transitive; the result is numbered 0, 1, ... in the order of each
    group's lowest cluster."""
    count = int(label.max()) + 1 if label.size else 0
    if count < 2:
        return label
    cross = _cross_pairs(label, first, second)
    if cross.size == 0:
        return label
    a, b = label[first[cross]], label[second[cross]]
    low, high = np.minimum(a, b).astype(np.int64), np.maximum(a, b).astype(np.int64)
    key = low * count + high
    keys, contacts = np.unique(key, return_counts=True)
    # each seam voxel once per seam: (seam, voxel) for both ends of every pair
    voxel = np.concatenate([first[cross], second[cross]]).astype(np.int64)
    seam_voxel = np.unique(np.concatenate([key, key]) * len(label) + voxel)
    seam_of = np.searchsorted(keys, seam_voxel // len(label))
    voxels = np.bincount(seam_of, minlength=len(keys))
    folded = np.bincount(seam_of, weights=creased[seam_voxel % len(label)].astype(np.float64),
                         minlength=len(keys))
    size = np.bincount(label[label >= 0], minlength=count)
    left, right = keys // count, keys % count
    smaller = np.minimum(size[left], size[right])
    join = ((contacts >= MIN_SEAM_PAIRS) & (contacts >= min_seam_ratio * smaller)
            & (folded <= max_creased * voxels))
    larger = np.where(size[left] >= size[right], left, right)
    for seam in np.flatnonzero(join):  # the few seams left: their depths one by one
        on_seam = seam_voxel[seam_of == seam] % len(label)
        top = np.percentile(height_m[label == larger[seam]], 95)
        depth = top - np.median(height_m[on_seam])
        join[seam] = min_seam_depth_m <= depth <= max_seam_depth_m
    if not join.any():
        return label
    group = _groups(count, left[join], right[join])
    return np.where(label >= 0, group[np.maximum(label, 0)], -1).astype(label.dtype)


@numba.njit(cache=True, nogil=True)
def _cross_pairs(label: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Indices of the pairs whose two voxels lie in two different clusters."""
    out = np.empty(first.shape[0], dtype=np.int64)
    found = 0
    for pair in range(first.shape[0]):
        a, b = label[first[pair]], label[second[pair]]
        if a >= 0 and b >= 0 and a != b:
            out[found] = pair
            found += 1
    return out[:found]


@numba.njit(cache=True, nogil=True)
def _groups(count: int, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Group of each of `count` clusters once every (left, right) pair is joined, numbered
    in the order of each group's lowest cluster (a forest rooted at its lowest nodes)."""
    parent = np.arange(count)
    for pair in range(left.shape[0]):
        a, b = find_root(parent, left[pair]), find_root(parent, right[pair])
        if a != b:
            parent[max(a, b)] = min(a, b)
    return component_labels(parent)
