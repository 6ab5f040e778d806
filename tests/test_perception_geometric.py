"""The Lampinen & Mattila 2021 geometric segmenter and the segmenter registry."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from perception_support import cloud_points, overhead_frame

from edge.config import load_config
from edge.model import FILE_SENSORS, FrameSet, FusedCloud
from edge.perception import SEGMENTERS, create_segmenter
from edge.perception import geometric_kernels as kernels
from edge.perception.baseline import Open3DBaseline
from edge.perception.fusion import fuse, prepare_points
from edge.perception.geometric import GeometricSegmenter
from edge.perception.scoring import score

TOUCHING = ((-0.3, 0.0, 0.35, 0.3, 0.5), (0.3, 0.0, 0.35, 0.3, 0.3))


def _config(voxel_normals: bool = False, **geometric):
    """The default config with `geometric` keys; frames keep their image normals unless
    asked (`voxel_normals`: the default, fitted on the voxel grid, as for file clouds)."""
    config = load_config()
    pipeline = config.pipeline.model_copy(update={"geometric": config.pipeline.geometric
                                                  .model_copy(update={**geometric,
                                                                      "voxel_normals":
                                                                      voxel_normals})})
    return config.model_copy(update={"pipeline": pipeline})


def _segment(domes=None, pixel_stride=None, **geometric):
    frame, transform = overhead_frame(domes=domes) if domes else overhead_frame()
    config = _config(**geometric)
    if pixel_stride is not None:
        config = config.model_copy(update={"fusion": config.fusion.model_copy(
            update={"pixel_stride": pixel_stride})})
    cloud = fuse(FrameSet(0, {"top": frame}), {"top": transform}, config)
    return cloud, GeometricSegmenter(config).segment(cloud)


def test_each_separate_dome_is_one_rock():
    cloud, result = _segment()
    assert len(result.rocks) == 3
    assert score(cloud.points_m, result.labels, cloud.truth_ids, {0, 1, 2}, 10).correct == 3


def test_touching_domes_of_different_height_are_split_at_the_valley():
    cloud, result = _segment(TOUCHING)
    assert len(result.rocks) == 2
    assert score(cloud.points_m, result.labels, cloud.truth_ids, {0, 1}, 10).correct == 2

#: a boulder and a gravel stone leaning on it, inside the boulder's bounding box
GRAVEL_AGAINST = ((0.0, 0.0, 0.45, 0.4, 0.45), (0.3, 0.25, 0.12, 0.12, 0.3))


def test_gravel_in_a_boulders_box_is_kept_apart_by_the_concave_valley_between_them():
    cloud, result = _segment(GRAVEL_AGAINST)
    assert score(cloud.points_m, result.labels, cloud.truth_ids, {0, 1}, 10).correct == 2


@pytest.mark.parametrize("domes", [None, TOUCHING, GRAVEL_AGAINST])
def test_frames_segment_alike_with_normals_fitted_on_the_voxel_grid(domes):
    # like with like: the image normals' path has no lobe merge (which joins the stone
    # resting on the boulder's smooth flank: tests/test_perception_lobes.py pins its rules)
    cloud, result = _segment(domes, voxel_normals=True, lobe_min_seam_ratio=math.inf)
    assert cloud.normals is None  # fusion left them to the segmenter
    rocks = {0, 1} if domes else {0, 1, 2}
    assert score(cloud.points_m, result.labels, cloud.truth_ids, rocks, 10).correct == len(rocks)
    assert np.isfinite(result.normals[result.labels >= 0]).all(axis=1).mean() > 0.5
    # The paper's box rules alone (no boundary test) absorb the stone into the boulder.
    cloud, seed_rule = _segment(GRAVEL_AGAINST, merge_max_concave=1.0)
    assert len(seed_rule.rocks) == 1


def test_rim_fragments_join_their_rock_instead_of_being_dropped():
    # Merges off, so only the fragment rule decides what happens to the rim voxels
    # whose normals were dropped at the depth edge.
    cloud, dropped = _segment(fragment_rounds=0, merge_overlap=1.0, merge_distance_m=0.0)
    cloud, attached = _segment(fragment_rounds=4, merge_overlap=1.0, merge_distance_m=0.0)
    assert (attached.labels < 0).sum() < (dropped.labels < 0).sum() / 2
    assert len(attached.rocks) == 3
    assert score(cloud.points_m, attached.labels, cloud.truth_ids, {0, 1, 2}, 10).correct == 3


def test_flood_fill_stops_where_the_surface_bends_into_a_valley():
    # A 31 deg slope running down onto a gentle one: every step is "lower" and within
    # the angle threshold, so the paper's fill crosses the concave crease at x = 0.
    axis = np.arange(-0.6, 0.6, 0.008)
    x, y = np.meshgrid(axis, axis)
    z = np.where(x < 0, 0.4 - 0.6 * x, 0.4 - 0.05 * x)
    points = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    # each face's own normal (the rule under test is the fill's, not the normals')
    slope = np.where(points[:, 0] < 0, 0.6, 0.05)
    normals = (np.column_stack([slope, np.zeros_like(slope), np.ones_like(slope)])
               / np.hypot(slope, 1.0)[:, None]).astype(np.float32)
    seed_rule = _config(fill_concavity_deg=180.0, fill_seed_concavity_deg=180.0)
    assert len(GeometricSegmenter(seed_rule).segment(
        FusedCloud(0, 0.0, points, normals=normals)).rocks) == 1
    # the seed voxel's outlook alone stops the fill at the crease too
    seed_outlook = _config(fill_concavity_deg=180.0)
    assert len(GeometricSegmenter(seed_outlook).segment(
        FusedCloud(0, 0.0, points, normals=normals)).rocks) == 2
    config = _config()
    cloud = FusedCloud(0, 0.0, points, normals=normals)
    result = GeometricSegmenter(config).segment(cloud)
    assert len(result.rocks) == 2
    for rock in result.rocks:
        side = np.sign(cloud.points_m[rock.point_indices, 0])
        assert abs(side.mean()) > 0.95  # each rock lies on one side of the crease


def _waisted_rock(groove: float = 0.3, width_m: float = 0.08) -> np.ndarray:
    """World-frame points of one rock, a dome with a smooth groove across its middle (a
    waist between two lobes, `groove` of its height deep), on the grate."""
    axis = np.arange(-0.8, 0.8, 0.008)
    x, y = np.meshgrid(axis, axis)
    cap = 0.4 * np.sqrt(np.clip(1.0 - (x / 0.4) ** 2 - (y / 0.35) ** 2, 0.0, None))
    z = cap * (1.0 - groove * np.exp(-0.5 * (x / width_m) ** 2))
    return np.stack([x, y, z], axis=-1).reshape(-1, 3)


def test_a_rock_with_a_waist_is_one_rock_and_two_touching_domes_stay_two():
    config = _config(voxel_normals=True)
    waisted = prepare_points(_waisted_rock(), config)
    # the fill stops in the waist's groove; its lobes meet along a long seam, no crease
    no_lobes = _config(voxel_normals=True, lobe_min_seam_ratio=math.inf)
    assert len(GeometricSegmenter(no_lobes).segment(waisted).rocks) == 2
    assert len(GeometricSegmenter(config).segment(waisted).rocks) == 1
    equal = ((-0.3, 0.0, 0.35, 0.3, 0.4), (0.3, 0.0, 0.35, 0.3, 0.4))
    for domes in (TOUCHING, equal):
        points, ids = cloud_points(domes)
        cloud = prepare_points(points, config)
        result = GeometricSegmenter(config).segment(cloud)
        assert score(cloud.points_m, result.labels, ids[cloud.source[:, 1]], {0, 1},
                     10).correct == 2


@pytest.mark.parametrize(("mutual", "kept"), [(False, False), (True, True)])
def test_a_flat_top_keeps_its_seed_beside_a_flank_at_its_height_sloping_to_it(mutual, kept):
    # A flat top at 466 mm; 80 mm away (outer columns) a flank voxel 1 mm higher whose
    # surface slopes down towards it (30 deg): the flank lies on the top's tangent plane,
    # the top 46 mm above the flank's (tuning seed 223 scene 7: a slab beside a rock).
    from edge.perception.geometric_kernels import unshadowed_seeds
    position = np.array([[0.04, 0.04, 0.466], [0.12, 0.04, 0.467]])
    normal = np.array([[0.0, 0.0, 1.0], [-0.5, 0.0, math.sqrt(0.75)]])
    column = np.array([2 * 10 + 2, 6 * 10 + 2])
    none = np.empty(0, dtype=np.int64)
    keep = unshadowed_seeds(np.array([0]), np.array([0, 1]), column, position, normal, 10, 10,
                            none, none, np.array([4]), np.array([0]), 0.01, mutual)
    assert bool(keep[0]) is kept


#: a low broad boulder and a smaller, higher one resting against its top
STACKED = ((0.0, 0.0, 0.45, 0.45, 0.3), (0.1, 0.1, 0.15, 0.15, 0.4))


def test_a_boulder_keeps_its_seed_beside_a_higher_rock_above_its_tangent_plane():
    from edge.perception import geometric

    # The seeds of the frame's every pixel (8 mm): thinned to the service's checkerboard,
    # the voxel of a rock's highest point need not be its seed, and the paper's plain rule
    # happens to keep both seeds on this scene; the segmentation is checked at both below.
    config = _config()
    config = config.model_copy(update={"fusion": config.fusion.model_copy(
        update={"pixel_stride": 1})})
    frame, transform = overhead_frame(domes=STACKED)
    cloud = fuse(FrameSet(0, {"top": frame}), {"top": transform}, config)
    p = config.pipeline.geometric
    grid = geometric._VoxelGrid(cloud.points_m, _bounds(cloud.points_m), p.voxel_m, 3)
    grid.inliers(p.outlier_radius_m, p.outlier_min_neighbors)
    voxels = geometric._Voxels(grid, cloud.points_m, cloud.normals)
    tops = []
    for rock in (0, 1):
        mine = np.flatnonzero(cloud.truth_ids == rock)
        tops.append(voxels.node_of_point[mine[np.argmax(cloud.points_m[mine, 2])]])
    # Lampinen & Mattila 2021's local maximum: the higher rock within seed_radius_m takes the low
    # boulder's seed, and the higher rock's fill runs down over the whole boulder.
    ranks = np.argsort(voxels.priority(p.seed_radius_m, p.seed_normal_z_min))
    assert ranks[tops[0]] > ranks[tops[1]]
    # (with the fill's tests as they were before the seed voxel's outlook: that stops it too)
    assert len(_segment(STACKED, 1, seed_plane_margin_m=math.inf, fill_concavity_deg=5.0,
                        fill_seed_concavity_deg=180.0)[1].rocks) == 1
    # That rock lies far above the boulder top's tangent plane: it is not the same
    # surface, so the boulder keeps its seed, filled first (lowest seed first).
    ranks = np.argsort(voxels.priority(p.seed_radius_m, p.seed_normal_z_min,
                                       p.seed_plane_margin_m))
    assert ranks[tops[0]] < ranks[tops[1]]
    for pixel_stride in (None, 1):
        cloud, result = _segment(STACKED, pixel_stride)
        assert score(cloud.points_m, result.labels, cloud.truth_ids, {0, 1}, 10).correct == 2


def _two_patches(tilt: float):
    """Voxel centres of two 0.4 m square patches meeting along x = 0, each tilted by
    `tilt` (slope) up towards the seam (> 0: a ridge) or away from it (< 0: a valley),
    with their normals, cluster per voxel and every voxel pair within 45 mm."""
    axis = np.arange(-0.39, 0.4, 0.02)
    x, y = (grid.reshape(-1) for grid in np.meshgrid(axis, axis[axis > 0]))
    z = 0.5 - tilt * np.abs(x)
    normal = np.column_stack([tilt * np.sign(x), np.zeros_like(x), np.ones_like(x)])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    cells = np.column_stack([x, y, z])
    first, second = np.nonzero(np.triu(
        np.linalg.norm(cells[:, None] - cells[None], axis=2) <= 0.045, 1))
    return cells, normal, (x > 0).astype(np.int64), first, second


@pytest.mark.parametrize(("tilt", "merged"), [(0.3, True), (-0.3, False)])
def test_pieces_with_a_long_convex_seam_merge_beyond_the_merge_distance(tilt, merged):
    from edge.perception import geometric
    cells, normal, member, first, second = _two_patches(tilt)
    # Centroids 0.4 m apart (> merge_distance_m) and boxes that barely touch: the
    # paper's rules keep the pieces apart; the long seam merges them unless a valley.
    p = _config().pipeline.geometric
    assert len(set(geometric._merge(cells, normal, member, first, second, 0.02,
                                    p.model_copy(update={"merge_min_contacts": 0})))) == 2
    label = geometric._merge(cells, normal, member, first, second, 0.02, p)
    assert (len(set(label)) == 1) is merged


def _two_box_pieces_merge(valleys: float, lead: float) -> bool:
    """Whether two box-overlapping pieces merge across 100 boundary pairs of which
    `valleys` are concave, their own normals' convex lead `lead` (`merge_rounds` with
    the default config)."""
    from edge.perception.geometric_kernels import merge_rounds
    lo = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    hi = np.array([[0.3, 0.3, 0.3], [0.4, 0.3, 0.3]])
    size = np.array([100.0, 100.0])
    total = (lo + hi) / 2 * size[:, None]
    p = _config().pipeline.geometric
    label = merge_rounds(lo, hi, size, total, np.array([1]), np.array([100.0]),
                         np.array([valleys]), True, 0.08, p.merge_overlap,
                         p.merge_distance_m ** 2, p.merge_max_concave, p.merge_min_contacts,
                         p.merge_seam_max_concave, np.array([lead]), p.merge_min_convex_lead,
                         p.merge_distance_min_contacts)
    return bool(label[0] == label[1])


@pytest.mark.parametrize(("contacts", "merged"), [(3, False), (4, True)])
def test_close_centroids_merge_only_across_a_seam_of_four_pairs(contacts, merged):
    # Boxes sharing a sixth of the smaller one (under merge_overlap), centroids 0.25 m
    # apart (under merge_distance_m): two rocks side by side touching at a point share
    # a pair or two, pieces of one boulder a seam (tuning seeds 223 and 41).
    from edge.perception.geometric_kernels import merge_rounds
    lo = np.array([[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]])
    hi = lo + 0.3
    size = np.array([100.0, 100.0])
    total = (lo + hi) / 2 * size[:, None]
    p = _config().pipeline.geometric
    label = merge_rounds(lo, hi, size, total, np.array([1]), np.array([float(contacts)]),
                         np.array([0.0]), True, 0.08, p.merge_overlap,
                         p.merge_distance_m ** 2, p.merge_max_concave, p.merge_min_contacts,
                         p.merge_seam_max_concave, np.array([0.0]), p.merge_min_convex_lead,
                         p.merge_distance_min_contacts)
    assert bool(label[0] == label[1]) is merged


@pytest.mark.parametrize(("gap_m", "merged"), [(0.30, True), (0.32, False)])
def test_centroids_merge_by_distance_only_closer_than_310_mm(gap_m, merged):
    # Boxes sharing a fifth of the smaller one (under merge_overlap), a long convex seam:
    # a slab leaning on a faceted rock has its centroid 308-323 mm from the rock's
    # (tuning seed 233 scene 6), pieces of one boulder come closer.
    from edge.perception.geometric_kernels import merge_rounds
    lo = np.array([[0.0, 0.0, 0.0], [gap_m, 0.0, 0.0]])
    hi = lo + np.array([0.375, 0.3, 0.3])
    size = np.array([100.0, 100.0])
    total = (lo + hi) / 2 * size[:, None]
    p = _config().pipeline.geometric
    label = merge_rounds(lo, hi, size, total, np.array([1]), np.array([20.0]),
                         np.array([0.0]), True, 0.08, p.merge_overlap,
                         p.merge_distance_m ** 2, p.merge_max_concave, p.merge_min_contacts,
                         p.merge_seam_max_concave, np.array([0.0]), p.merge_min_convex_lead,
                         p.merge_distance_min_contacts)
    assert bool(label[0] == label[1]) is merged


@pytest.mark.parametrize(("valleys", "merged"), [(12, True), (20, False)])
def test_overlapping_pieces_merge_across_a_seam_up_to_15_percent_concave(valleys, merged):
    # Two pieces of one box-overlapping cluster pair, 100 boundary pairs between them:
    # pieces of one boulder meet 0-30 % concave (tuning seeds), two boulders over 40 %.
    assert _two_box_pieces_merge(float(valleys), 0.0) is merged


@pytest.mark.parametrize(("lead", "merged"), [(5, True), (4, False), (-40, False)])
def test_box_pieces_merge_over_a_concave_seam_whose_pairs_mostly_turn_away(lead, merged):
    # 100 boundary pairs, 40 concave beyond the tolerance (more than merge_max_concave),
    # yet their own normals turn away from each other more often than towards: one
    # noisy boulder's seam (tuning seeds 2, 3, 5, 7), not the valley between two.
    assert _two_box_pieces_merge(40.0, float(lead)) is merged


def test_a_seam_leads_only_by_its_clusters_own_normals():
    # Two voxel pairs across clusters 0 | 1: one turning away (convex), one turning in;
    # the second pair's rim voxel has no normal of its own, so it casts no vote.
    from edge.perception.geometric_kernels import boundary_pairs
    cells = np.array([[0.0, 0, 0], [0.02, 0, 0], [0.0, 0.02, 0], [0.02, 0.02, 0]])
    normal = np.array([[-0.3, 0, 0.95], [0.3, 0, 0.95], [0.3, 0, 0.95], [-0.3, 0, 0.95]])
    member = np.array([0, 1, 0, 1])
    first, second = np.array([0, 2]), np.array([1, 3])
    own = np.array([True, True, True, True])
    _, _, _, lead = boundary_pairs(cells, normal, member, first, second, 0.17, own)
    assert lead.tolist() == [1, -1]
    own[3] = False
    _, _, concave, lead = boundary_pairs(cells, normal, member, first, second, 0.17, own)
    assert lead.tolist() == [1, 0] and concave.tolist() == [False, True]


def test_only_image_normals_vote_in_a_seams_convex_lead(monkeypatch):
    # A file cloud's voxel normals are fitted over a neighbourhood that straddles the
    # seam itself, so its seams cast no votes; a frame's image normals do.
    votes = []
    real = kernels.boundary_pairs

    def spy(*args):
        votes.append(bool(args[-1].any()))
        return real(*args)

    monkeypatch.setattr(kernels, "boundary_pairs", spy)
    cloud, _ = _segment(TOUCHING)
    GeometricSegmenter(_config()).segment(
        FusedCloud(0, 0.0, cloud.points_m))
    assert votes == [True, False]


def test_labels_index_rocks_and_rocks_hold_their_points_largest_first():
    cloud, result = _segment()
    assert result.labels.shape == (len(cloud.points_m),) and result.labels.dtype == np.int32
    assert result.labels.min() >= -1 and result.labels.max() == len(result.rocks) - 1
    sizes = [rock.n_points for rock in result.rocks]
    assert sizes == sorted(sizes, reverse=True)
    for rock in result.rocks:
        assert (result.labels[rock.point_indices] == rock.id).all()
        assert rock.n_points == (result.labels == rock.id).sum()
        members = cloud.points_m[rock.point_indices]
        np.testing.assert_allclose(rock.centroid_m, members.mean(axis=0))
        np.testing.assert_allclose(rock.extent_m, np.ptp(members, axis=0))
    assert result.normals is cloud.normals
    assert {"outliers", "voxels", "seeds", "flood_fill", "post_process", "total"} <= set(
        result.timing_ms)


def test_the_seed_reading_of_the_dot_product_keeps_a_dome_whole():
    # With the printed (inverted) test no neighbour with a similar normal would join.
    _, result = _segment(angle_threshold_deg=40.0)
    _, strict = _segment(angle_threshold_deg=1.0)
    assert len(result.rocks) == 3
    assert len(strict.rocks) > len(result.rocks) or sum(
        r.n_points for r in strict.rocks) < sum(r.n_points for r in result.rocks)


def test_isolated_points_in_the_air_are_outliers():
    points, _ = cloud_points()
    rng = np.random.default_rng(2)
    air = np.column_stack([rng.uniform(-1.4, 1.4, (200, 2)), rng.uniform(1.0, 1.8, 200)])
    config = _config()
    cloud = prepare_points(np.vstack([points, air]), config)
    result = GeometricSegmenter(config).segment(cloud)
    in_air = cloud.source[:, 1] >= len(points)
    assert in_air.sum() == 200
    assert (result.labels[in_air] == -1).all()
    assert len(result.rocks) == 3


def test_clusters_under_the_minimum_size_are_dropped():
    _, result = _segment(min_cluster_points=100_000)
    assert result.rocks == [] and (result.labels == -1).all()


def test_a_cloud_too_large_for_the_voxel_grid_is_a_clear_error():
    points = np.array([[0.0, 0.0, 0.0], [100.0, 100.0, 10.0]])
    with pytest.raises(ValueError, match="spans 100.0 x 100.0 x 10.0 m"):
        GeometricSegmenter(load_config()).segment(FusedCloud(0, 0.0, points))


def test_empty_cloud_gives_no_rocks():
    cloud = FusedCloud(0, 0.0, np.empty((0, 3)))
    result = GeometricSegmenter(load_config()).segment(cloud)
    assert result.rocks == [] and result.labels.shape == (0,)


def test_nan_points_are_unlabelled_and_the_rest_segmented():
    points, _ = cloud_points()
    config = load_config()
    cloud = prepare_points(points, config)
    with_nan = np.vstack([cloud.points_m, np.full((5, 3), np.nan)])
    result = GeometricSegmenter(config).segment(FusedCloud(0, 0.0, with_nan))
    assert (result.labels[-5:] == -1).all() and len(result.rocks) == 3
    assert np.isnan(result.normals[-5:]).all()


def test_a_cloud_without_normals_gets_voxel_normals_pointing_up():
    config = load_config()
    points = prepare_points(cloud_points()[0], config).points_m
    result = GeometricSegmenter(config).segment(FusedCloud(0, 0.0, points))
    assert result.normals.shape == points.shape and len(result.rocks) == 3
    known = np.isfinite(result.normals[:, 2])
    assert known.mean() > 0.9 and (result.normals[known, 2] >= 0).all()
    low = points[:, 2] < 0.05  # the domes' feet meet the crop at a shallow slope
    assert np.median(result.normals[low & known, 2]) < np.median(result.normals[~low & known, 2])


def test_voxel_normals_are_left_unknown_where_a_cloud_steps_down():
    xy = np.mgrid[-0.5:0.5:0.006, -0.5:0.5:0.006].reshape(2, -1).T
    tops = np.column_stack([xy, np.where(xy[:, 0] < 0, 0.3, 0.1)])  # a 20 cm step at x = 0
    yz = np.mgrid[-0.5:0.5:0.006, 0.1:0.3:0.006].reshape(2, -1).T
    wall = np.column_stack([np.zeros(len(yz)), yz])  # the step's face, seen from the side
    points = np.vstack([tops, wall])
    result = GeometricSegmenter(load_config()).segment(FusedCloud(0, 0.0, points))
    normals = result.normals[:len(tops)]
    # a band of unknown normals along the whole step, which the fill cannot cross
    bands = [np.isnan(normals[np.abs(xy[:, 0] - x) < 0.003, 2]).mean()
             for x in np.arange(-0.04, 0.04, 0.006)]
    assert max(bands) == 1.0
    flat = np.abs(xy[:, 0]) > 0.1
    assert (normals[flat, 2] > 0.999).all()


def test_a_far_sparse_plane_keeps_its_voxel_normals_once_its_noise_is_taken_off():
    # Two returns per 20 mm voxel with 10 mm of range noise, as on a rock 5 m below the
    # cameras: the noise alone puts the voxel centroids' surface variation over the
    # threshold, unless the noise's share of the least eigenvalue is taken off.
    rng = np.random.default_rng(5)
    centres = np.mgrid[-0.3:0.3:0.02, -0.3:0.3:0.02].reshape(2, -1).T + 0.01
    xy = np.repeat(centres, 2, axis=0) + rng.uniform(-0.01, 0.01, (2 * len(centres), 2))
    points = np.column_stack([xy, 0.2 + rng.normal(0.0, 0.01, len(xy))])
    known = []
    for noise_m in (0.0, 0.01):
        config = load_config()
        config = config.model_copy(update={"fusion": config.fusion.model_copy(
            update={"normal_noise_m": noise_m, "frame_normal_noise_m": 0.01 - noise_m})})
        for sensors in (FILE_SENSORS, ("left", "right")):  # a file's noise, then frames'
            cloud = FusedCloud(0, 0.0, points, sensors=sensors)
            normals = GeometricSegmenter(config).segment(cloud).normals
            known.append(np.isfinite(normals[:, 2]).mean())
    assert known[0] < 0.5 < 0.9 < known[2] and known[3] < 0.5 < 0.9 < known[1]


def test_the_least_principal_axis_is_numpys_smallest_eigenvector():
    rng = np.random.default_rng(3)
    for _ in range(200):
        spread = rng.normal(size=(3, 3)) * rng.uniform(0.001, 0.1, size=3)
        matrix = spread @ spread.T
        *axis, value = kernels._least_axis(matrix)
        values, vectors = np.linalg.eigh(matrix)
        assert abs(abs(np.dot(axis, vectors[:, 0])) - 1) < 1e-9
        assert value == pytest.approx(values[0], abs=1e-12)


_POINTS, _ = cloud_points(spacing_m=0.012)
_CONFIG = load_config()
_BASE = prepare_points(_POINTS, _CONFIG)
_BASE_RESULT = GeometricSegmenter(_CONFIG).segment(_BASE)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dx=st.floats(-0.4, 0.4), dy=st.floats(-0.4, 0.4), yaw=st.floats(-math.pi, math.pi))
def test_a_rigid_motion_of_the_input_moves_every_output_with_it(dx, dy, yaw):
    """The voxel grid stays axis-aligned, so only the rims may change a little (a
    fragment of a few voxels there may come or go)."""
    rotation = np.array([[math.cos(yaw), -math.sin(yaw), 0.0],
                         [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    moved_points = _BASE.points_m @ rotation.T + [dx, dy, 0.0]
    moved = FusedCloud(0, 0.0, moved_points)
    result = GeometricSegmenter(_CONFIG).segment(moved)
    major = [rock for rock in result.rocks if rock.n_points > 0.02 * len(moved_points)]
    assert len(major) == len(_BASE_RESULT.rocks) == 3
    fragments = sum(rock.n_points for rock in result.rocks) - sum(r.n_points for r in major)
    assert fragments < 0.01 * len(moved_points)
    for rock in major:
        members = set(rock.point_indices.tolist())
        ious = [len(members & set(b.point_indices.tolist()))
                / len(members | set(b.point_indices.tolist())) for b in _BASE_RESULT.rocks]
        before = _BASE_RESULT.rocks[int(np.argmax(ious))]
        assert max(ious) > 0.97
        np.testing.assert_allclose(rock.centroid_m, before.centroid_m @ rotation.T + [dx, dy, 0],
                                   atol=0.005)


def test_registry_builds_the_configured_pipeline_and_rejects_unknown_names():
    assert SEGMENTERS["geometric"] == "edge.perception.geometric:GeometricSegmenter"
    assert isinstance(create_segmenter(load_config()), GeometricSegmenter)
    with pytest.raises(ValueError, match="unknown pipeline 'nope'"):
        create_segmenter(load_config(), "nope")


def test_importing_the_package_does_not_import_a_segmenter():
    for name in [m for m in sys.modules if m.startswith("edge.perception")]:
        del sys.modules[name]
    import edge.perception  # noqa: F401

    assert "edge.perception.geometric" not in sys.modules


def test_open3d_baseline_finds_separate_domes():
    cloud, _ = _segment()
    result = Open3DBaseline(load_config()).segment(cloud)
    assert score(cloud.points_m, result.labels, cloud.truth_ids, {0, 1, 2}, 10).correct == 3


def _bounds(points):
    from edge.perception.geometric_kernels import finite_bounds

    return finite_bounds(points)[:2]


def _sequential_algorithm_1(position, normal, cell, order, p):
    """Lampinen & Mattila 2021, Algorithm 1 + 2 as printed (intent of the dot product),
    point by point, plus the fill's concave-bend stop. Neighbours: within the search
    radius, among the voxels whose grid offset is."""
    claimed = np.full(len(position), -1)
    cosine = math.cos(math.radians(p.angle_threshold_deg))
    bend = 2 * math.sin(math.radians(p.fill_concavity_deg) / 2)
    seed_bend = (2 * math.sin(math.radians(p.fill_seed_concavity_deg) / 2)
                 if p.fill_seed_concavity_deg < 180 else math.inf)
    for start in order:
        if claimed[start] >= 0:
            continue
        claimed[start] = start
        cluster = [start]
        for current in cluster:  # grows while iterating, as Ctmp does
            distance = np.linalg.norm(position - position[current], axis=1)
            offset = np.linalg.norm(cell - cell[current], axis=1) * p.voxel_m
            near = (distance <= p.search_radius_m) & (offset <= p.search_radius_m)
            for candidate in np.flatnonzero(near):
                if claimed[candidate] >= 0:
                    continue
                drop = position[current, 2] - position[candidate, 2]
                if normal[current, 2] > p.normal_z_threshold:
                    lower = drop > -p.height_tolerance_m
                else:
                    lower = drop > p.depth_threshold_m
                step = position[current] - position[candidate]
                turn = (normal[current] - normal[candidate]) @ step
                convex = turn >= -bend * np.linalg.norm(step)
                reach = position[start] - position[candidate]
                outlook = (normal[start] - normal[candidate]) @ reach
                convex = convex and outlook >= -seed_bend * np.linalg.norm(reach)
                if normal[current] @ normal[candidate] > cosine and lower and convex:
                    claimed[candidate] = start
                    cluster.append(candidate)
    return claimed


@pytest.mark.parametrize("domes", [None, TOUCHING])
@pytest.mark.parametrize(("fill_concavity_deg", "fill_seed_concavity_deg"),
                         [(5.0, 15.0), (180.0, 180.0)])
def test_compiled_flood_fill_equals_the_sequential_algorithm(domes, fill_concavity_deg,
                                                             fill_seed_concavity_deg):
    from edge.perception import geometric

    config = _config(fill_concavity_deg=fill_concavity_deg,
                     fill_seed_concavity_deg=fill_seed_concavity_deg)
    frame, transform = overhead_frame(domes=domes, spacing_m=0.03) if domes else overhead_frame(
        spacing_m=0.03)
    cloud = fuse(FrameSet(0, {"top": frame}), {"top": transform}, config)
    p = config.pipeline.geometric
    grid = geometric._VoxelGrid(cloud.points_m, _bounds(cloud.points_m), p.voxel_m, 3)
    grid.inliers(p.outlier_radius_m, 0)
    voxels = geometric._Voxels(grid, cloud.points_m, cloud.normals)
    voxels.neighbours(p.search_radius_m)
    rng = np.random.default_rng(3)
    for order in (voxels.priority(p.seed_radius_m, p.seed_normal_z_min),
                  rng.permutation(len(voxels))):
        _, ny, nz = voxels.grid_shape
        cell = np.column_stack([voxels.linear // (ny * nz), voxels.linear // nz % ny,
                                voxels.linear % nz])
        expected = _sequential_algorithm_1(voxels.position_m, voxels.normal, cell, order, p)
        np.testing.assert_array_equal(voxels.flood_fill(order, p), expected)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rounded=st.booleans())
def test_box_candidates_include_every_touching_pair_once(seed, rounded):
    from edge.perception.geometric_kernels import touching_boxes

    rng = np.random.default_rng(seed)
    lo = rng.uniform(0, 2, (200, 3))
    size = np.where(rng.random((200, 1)) < 0.2, rng.uniform(0.1, 0.8, (200, 3)),
                    rng.uniform(0, 0.08, (200, 3)))
    if rounded:  # boxes that touch exactly, on cell boundaries
        lo, size = np.round(lo, 2), np.round(size, 2)
    hi = lo + size
    first, second = touching_boxes(lo, hi, 0.08)
    pairs = {(min(a, b), max(a, b)) for a, b in zip(first.tolist(), second.tolist(), strict=True)}
    assert len(pairs) == len(first) and all(a != b for a, b in pairs)
    touch = np.all((lo[:, None] <= hi[None]) & (hi[:, None] >= lo[None]), axis=2)
    assert {(int(a), int(b)) for a, b in zip(*np.nonzero(np.triu(touch, 1)), strict=True)} <= pairs


def _merge_rounds_in_numpy(lo, hi, size, total, keys, contacts, valleys, leads, p,
                           small_box_m):
    """The merge rounds as the numpy array steps they were before they were compiled:
    the reference `merge_rounds` must equal, pair order and ties included."""
    from edge.perception.geometric_kernels import touching_boxes

    count, merged = len(lo), np.arange(len(lo))
    while True:
        a, b = touching_boxes(lo, hi, small_box_m)
        side = np.minimum(hi[a], hi[b]) - np.maximum(lo[a], lo[b])
        keep = np.all(side >= 0, axis=1)
        a, b, shared = a[keep], b[keep], np.prod(side[keep], axis=1)
        left, right = np.divmod(keys, count)
        extra = (left != right) & ~np.isin(keys, np.minimum(a, b) * count + np.maximum(a, b))
        a, b = np.concatenate([a, left[extra]]), np.concatenate([b, right[extra]])
        shared = np.concatenate([shared, np.zeros(int(extra.sum()))])
        volume = np.prod(hi - lo, axis=1)
        smaller = np.minimum(volume[a], volume[b])
        gap = np.sum((total[a] / size[a, None] - total[b] / size[b, None]) ** 2, axis=1)
        at = np.minimum(np.searchsorted(keys, np.minimum(a, b) * count + np.maximum(a, b)),
                        len(keys) - 1)
        found = keys[at] == np.minimum(a, b) * count + np.maximum(a, b)
        merge = ((shared > p.merge_overlap * smaller)
                 | ((gap < p.merge_distance_m ** 2) & (shared > 0)
                    & (contacts[at] >= p.merge_distance_min_contacts)))
        merge &= found & ((valleys[at] <= p.merge_max_concave * contacts[at])
                          | (leads[at] >= p.merge_min_convex_lead))
        merge |= (found & (valleys[at] <= p.merge_seam_max_concave * contacts[at])
                  & (contacts[at] >= p.merge_min_contacts))
        a, b, fraction = a[merge], b[merge], (shared / smaller)[merge]
        if not len(a):
            return merged
        small = np.where(size[a] <= size[b], a, b)
        best = {}
        for pair in range(len(a)):  # the first of the largest fractions per smaller cluster
            if small[pair] not in best or fraction[pair] > fraction[best[small[pair]]]:
                best[small[pair]] = pair
        label = np.arange(count)
        for pair in sorted(best.values()):
            low, high = sorted((label[a[pair]], label[b[pair]]))
            label[label == high] = low
        group = np.unique(label, return_inverse=True)[1]
        groups = int(group.max()) + 1
        left, right = group[left], group[right]
        apart = left != right
        keys, where = np.unique(np.minimum(left, right)[apart] * groups
                                + np.maximum(left, right)[apart], return_inverse=True)
        contacts = np.bincount(where, contacts[apart], len(keys))
        valleys = np.bincount(where, valleys[apart], len(keys))
        leads = np.bincount(where, leads[apart], len(keys))
        merged_lo, merged_hi = np.full((groups, 3), np.inf), np.full((groups, 3), -np.inf)
        np.minimum.at(merged_lo, group, lo)
        np.maximum.at(merged_hi, group, hi)
        lo, hi = merged_lo, merged_hi
        size = np.bincount(group, size, groups)
        total = np.stack([np.bincount(group, total[:, axis], groups) for axis in range(3)], 1)
        merged, count = group[merged], groups


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_compiled_merge_rounds_equal_the_numpy_rounds(seed):
    from edge.perception.geometric_kernels import merge_rounds

    rng = np.random.default_rng(seed)
    count = 150
    lo = np.round(rng.uniform(0, 1.5, (count, 3)), 2)
    hi = lo + np.round(np.where(rng.random((count, 1)) < 0.2, rng.uniform(0.1, 0.5, (count, 3)),
                                rng.uniform(0.01, 0.08, (count, 3))), 2)
    size = rng.integers(10, 400, count).astype(float)
    total = (lo + hi) / 2 * size[:, None]
    pairs = rng.integers(0, count, (400, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    keys, where = np.unique(pairs.min(axis=1) * count + pairs.max(axis=1), return_inverse=True)
    contacts = np.bincount(where, rng.integers(1, 60, len(pairs)).astype(float), len(keys))
    valleys = np.floor(contacts * rng.choice([0.0, 0.01, 0.05, 0.5], len(keys)))
    leads = np.round(contacts * rng.uniform(-1, 0.3, len(keys)))
    p = _config().pipeline.geometric
    expected = _merge_rounds_in_numpy(lo, hi, size, total, keys, contacts, valleys, leads, p,
                                      0.08)
    merged = merge_rounds(lo, hi, size, total, keys, contacts, valleys, True, 0.08,
                          p.merge_overlap, p.merge_distance_m ** 2, p.merge_max_concave,
                          p.merge_min_contacts, p.merge_seam_max_concave, leads,
                          p.merge_min_convex_lead, p.merge_distance_min_contacts)
    assert len(np.unique(expected)) < count  # the case merges something
    np.testing.assert_array_equal(merged, expected)
