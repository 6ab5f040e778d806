"""The lobe merge: pieces of one rock meeting along a long seam without a crease join."""

from __future__ import annotations

import numpy as np

from edge.perception.lobes import MIN_SEAM_PAIRS, merge_lobes


def _two_pieces(size: int, seam_pairs: int, creased_voxels: int):
    """Voxel labels of two clusters of `size` voxels each (0, then 1) and one unlabelled
    voxel, and `seam_pairs` voxel pairs between them, the first `creased_voxels` seam
    voxels of cluster 0 without a normal."""
    label = np.array([0] * size + [1] * size + [-1])
    first = np.arange(seam_pairs) % size
    second = size + np.arange(seam_pairs) % size
    # pairs inside each cluster and to the unlabelled voxel are no seam
    first = np.concatenate([first, [0, size, 2 * size]])
    second = np.concatenate([second, [1, size + 1, 0]])
    creased = np.zeros(len(label), dtype=bool)
    creased[:creased_voxels] = True
    return label, first, second, creased


def _merge(label, first, second, creased, max_creased=0.1, min_seam_ratio=0.5,
           height_m=None, min_seam_depth_m=0.0, max_seam_depth_m=0.3):
    height = np.zeros(len(label)) if height_m is None else height_m
    return merge_lobes(label, first, second, creased, height, max_creased, min_seam_ratio,
                       min_seam_depth_m, max_seam_depth_m)


def test_pieces_with_a_long_seam_without_a_crease_become_one():
    label, first, second, creased = _two_pieces(40, 20, 0)
    assert _merge(label, first, second, creased).tolist() == [0] * 80 + [-1]


def test_pieces_whose_seam_lost_its_normals_to_a_crease_stay_apart():
    # 20 pairs join 20 + 20 seam voxels; 5 creased are 12.5 %, over 10 %
    label, first, second, creased = _two_pieces(40, 20, 5)
    assert (_merge(label, first, second, creased) == label).all()
    assert _merge(label, first, second, creased, max_creased=0.15).max() == 0


def test_a_seam_short_for_the_smaller_piece_is_a_touch_not_a_lobe():
    label, first, second, creased = _two_pieces(100, 20, 0)  # 0.2 pairs per voxel
    assert (_merge(label, first, second, creased) == label).all()
    assert _merge(label, first, second, creased, min_seam_ratio=0.2).max() == 0
    small, first, second, creased = _two_pieces(10, MIN_SEAM_PAIRS - 1, 0)
    assert (_merge(small, first, second, creased, min_seam_ratio=0.0) == small).all()


def test_a_seam_far_below_the_larger_pieces_top_is_a_rock_against_its_flank():
    label, first, second, creased = _two_pieces(40, 20, 0)
    label[35:40] = 1  # cluster 1 is the larger; these five voxels are its top
    height = np.zeros(len(label))
    height[35:40] = 0.5
    height[40:80] = 0.1
    height[first[:20]] = height[second[:20]] = 0.15  # the seam
    assert (_merge(label, first, second, creased, height_m=height) == label).all()
    height[35:40] = 0.4  # 0.25 m above the seam's median
    assert _merge(label, first, second, creased, height_m=height).max() == 0


def test_a_seam_at_the_height_of_the_larger_pieces_top_is_two_rocks_side_by_side():
    label, first, second, creased = _two_pieces(40, 20, 0)  # cluster 0 the larger
    height = np.full(len(label), 0.1)
    height[:40] = 0.2
    height[first[:20]] = height[second[:20]] = 0.15  # the seam, 5 cm below its top
    assert _merge(label, first, second, creased, height_m=height,
                  min_seam_depth_m=0.01).max() == 0
    height[:40] = 0.155  # the larger piece's top 5 mm above the seam: no groove
    assert (_merge(label, first, second, creased, height_m=height, min_seam_depth_m=0.01)
            == label).all()
    assert _merge(label, first, second, creased, height_m=height).max() == 0


def test_joins_are_transitive_and_numbered_by_their_lowest_cluster():
    # clusters 0..3: 1-3 share a long smooth seam, 0 and 2 touch nothing
    label = np.repeat(np.arange(4), 30)
    first = np.arange(30, 60)
    second = np.arange(90, 120)
    creased = np.zeros(len(label), dtype=bool)
    merged = _merge(label, first, second, creased)
    assert merged.tolist() == [0] * 30 + [1] * 30 + [2] * 30 + [1] * 30


def test_nothing_to_join_returns_the_labels_unchanged():
    label = np.array([-1, -1, 0, 0])
    assert _merge(label, np.array([0]), np.array([2]), np.zeros(4, bool)) is label
