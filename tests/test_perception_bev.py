"""The `bev` pipeline: BEV projection and its inverse, the decode of both model formats
on small models built here, model card checks, centroids V1/V2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge.config import Config, ConfigError, load_config
from edge.model import FusedCloud
from edge.perception.bev import BevGrid, project
from edge.perception.centroids import rocks_mean, rocks_v1, rocks_v2
from edge.perception.mask_refine import edge_pixels, refine_labels

ROOT = Path(__file__).resolve().parents[1]
RES = 0.02


def _grid() -> BevGrid:
    return BevGrid(fwd_range_m=(0.0, 1.0), side_range_m=(0.0, 0.5), resolution_m=0.1,
                   height_range_m=(0.0, 0.4))


def test_projection_puts_known_points_in_known_pixels_and_maps_them_back() -> None:
    points = np.array([
        [0.05, 0.05, 0.3],   # row 0, col 0
        [0.95, 0.45, 0.2],   # row 4, col 9
        [0.35, 0.25, 0.1],   # row 2, col 3 ...
        [0.33, 0.21, 0.5],   # ... the higher of the two, clipped to 0.4
        [1.20, 0.10, 0.0],   # outside the forward range
        [np.nan, 0.1, 0.1],  # invalid
    ])
    bev = project(points, _grid(), intensity=np.array([100, 200, 300, 500, 1, 1.0]))
    assert bev.image.shape == (3, 5, 10) and bev.channels == ("height", "intensity", "density")
    assert bev.pixel_of_point.tolist() == [0, 4 * 10 + 9, 2 * 10 + 3, 2 * 10 + 3, -1, -1]
    assert bev.counts[2, 3] == 2 and bev.counts.sum() == 4
    height = bev.image[0]
    assert height[0, 0] == pytest.approx(0.75) and height[4, 9] == pytest.approx(0.5)
    assert height[2, 3] == pytest.approx(1.0) and height[1, 1] == 0.0
    assert bev.top_point[2, 3] == 3 and bev.top_point[1, 1] == -1
    x_map, y_map, z_map = bev.xyz_maps(points)
    assert (x_map[2, 3], y_map[2, 3], z_map[2, 3]) == pytest.approx((0.33, 0.21, 0.5))
    assert bev.points_of_pixels([2 * 10 + 3]).tolist() == [2, 3]
    # density over the 95th percentile of the occupied pixels' counts, clipped at 1
    assert bev.image[2, 2, 3] == pytest.approx(1.0) and bev.image[2, 0, 0] < 1.0
    intensity = bev.image[1]
    assert intensity[2, 3] > intensity[4, 9] > intensity[0, 0] > 0


def test_projection_without_intensity_leaves_that_channel_empty() -> None:
    bev = project(np.array([[0.5, 0.2, 0.2]]), _grid())
    assert bev.image[1].max() == 0.0 and bev.image[0].max() > 0
    with pytest.raises(ValueError, match="unknown channel 'colour'"):
        project(np.zeros((1, 3)), _grid(), channels=("height", "colour"))


def _blocks_as_one_instance() -> np.ndarray:
    """The BEV instance plane of `_blocks` seen as one rock (32 x 32 pixels, -1 empty): the
    offsets see one rock, so both blocks vote for one centre, (15, 15)."""
    instances = np.full((32, 32), -1, dtype=np.int32)
    instances[10:20, 5:26] = 0
    return instances


def _blocks(split_m: float = 0.30) -> tuple[np.ndarray, np.ndarray]:
    """Two touching blocks of points 1 cm apart: A from x 0.10 to `split_m`, B from there
    to 0.52, both y 0.20-0.40, tops at 0.3 and 0.25 m; truth per point 0 (A) or 1 (B)."""
    xs = np.arange(0.105, 0.52, 0.01)
    ys = np.arange(0.205, 0.40, 0.01)
    xx, yy = np.meshgrid(xs, ys)
    zz = np.where(xx < split_m, 0.3, 0.25)
    points = np.column_stack([xx.ravel(), yy.ravel(), zz.ravel()])
    return points, (points[:, 0] >= split_m).astype(np.int32)


def _config(tmp_path: Path, model: Path, extra: str = "", span_m: float = 0.64) -> Config:
    site = tmp_path / "site.toml"
    site.write_text(f'[pipeline]\nname = "bev"\n[pipeline.bev]\nmodel = "{model}"\n'
                    f'fwd_range_m = [0.0, {span_m}]\nside_range_m = [0.0, {span_m}]\n{extra}')
    return load_config(site)


def _cloud(points: np.ndarray) -> FusedCloud:
    return FusedCloud(0, 0.0, points, normals=np.tile([0.0, 0.0, 1.0], (len(points), 1)))


def _agreement(labels: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of points whose label is their block's (either numbering)."""
    return max(np.mean(labels == truth), np.mean(labels == 1 - truth))


def test_edge_format_model_separates_two_touching_blocks(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from bev_support import edge_model, edge_planes

    from edge.perception.bev_segmenter import BevSegmenter

    points, truth = _blocks()
    instances = np.full((32, 32), -1, dtype=np.int32)
    instances[10:20, 5:15] = 0   # A: rows y 0.20-0.40, cols x 0.10-0.30
    instances[10:20, 15:26] = 1  # B: cols x 0.30-0.52
    planes = edge_planes(instances, [(15, 10), (15, 20)], 32.0)
    model = edge_model(tmp_path / "fixed.onnx", planes, metres_per_pixel=RES)
    segmenter = BevSegmenter(_config(tmp_path, model))
    result = segmenter.segment(_cloud(points))
    assert len(result.rocks) == 2
    assert _agreement(result.labels, truth) == 1.0
    assert {"bev_projection", "inference", "mapping", "total"} <= set(result.timing_ms)
    assert segmenter.model_info["sha256"] == json.loads(
        model.with_name("fixed.card.json").read_text())["sha256"]


def test_boundary_grouping_separates_blocks_whose_offsets_point_at_one_centre(
        tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from bev_support import edge_model, edge_planes

    from edge.perception.bev_segmenter import BevSegmenter

    points, truth = _blocks()
    instances = _blocks_as_one_instance()
    edge = np.zeros((32, 32), dtype=bool)
    edge[10:20, 14:16] = True  # the two pixel columns where A meets B
    planes = edge_planes(instances, [(15, 15)], 32.0, boundary=edge)
    model = edge_model(tmp_path / "boundary.onnx", planes, metres_per_pixel=RES)
    by_boundary = _config(tmp_path, model, 'grouping = "boundary"\n')
    result = BevSegmenter(by_boundary).segment(_cloud(points))
    assert len(result.rocks) == 2
    assert _agreement(result.labels, truth) == 1.0
    unsplit = _config(tmp_path, model, "split_min_fit_ratio = inf\n")
    assert len(BevSegmenter(unsplit).segment(_cloud(points)).rocks) == 1
    planes = edge_planes(instances, [(15, 15)], 32.0, boundary=np.zeros_like(edge))
    model = edge_model(tmp_path / "no-edge.onnx", planes, metres_per_pixel=RES)
    by_boundary = _config(tmp_path, model, 'grouping = "boundary"\n')
    assert len(BevSegmenter(by_boundary).segment(_cloud(points)).rocks) == 1


def test_centres_grouping_parts_a_mask_along_its_boundary_where_the_tops_step(
        tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from bev_support import edge_model, edge_planes

    from edge.perception.bev_segmenter import BevSegmenter

    points, truth = _blocks()  # tops 0.30 and 0.25 m: not one surface
    instances = _blocks_as_one_instance()
    edge = np.zeros((32, 32), dtype=bool)
    edge[10:20, 14:16] = True
    planes = edge_planes(instances, [(15, 15)], 32.0, boundary=edge)
    model = edge_model(tmp_path / "boundary.onnx", planes, metres_per_pixel=RES)
    result = BevSegmenter(_config(tmp_path, model)).segment(_cloud(points))
    assert len(result.rocks) == 2
    assert _agreement(result.labels, truth) > 0.95
    flat = points.copy()
    flat[:, 2] = 0.3  # one flat top: the boundary plane alone does not part it
    assert len(BevSegmenter(_config(tmp_path, model)).segment(_cloud(flat)).rocks) == 1


def test_distance_grouping_parts_blocks_whose_offsets_point_at_one_centre(
        tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from bev_support import edge_model, edge_planes

    from edge.perception.bev_segmenter import BevSegmenter

    points, truth = _blocks()
    instances = _blocks_as_one_instance()
    cols = np.arange(32)
    # the interior distance peaks inside each block and dips where they meet (14 | 15)
    profile = np.where(cols < 15, 1 - np.abs(cols - 9.5) / 5.5, 1 - np.abs(cols - 20) / 5.5)
    distance = np.where(instances >= 0, np.clip(profile, 0.0, 1.0)[None, :], 0.0)
    planes = edge_planes(instances, [(15, 15)], 32.0, boundary=np.zeros((32, 32), bool),
                         distance=distance)
    model = edge_model(tmp_path / "distance.onnx", planes, metres_per_pixel=RES)
    for grouping in ('grouping = "distance"\n', ""):  # "auto", the default, picks it
        result = BevSegmenter(_config(tmp_path, model, grouping)).segment(_cloud(points))
        assert len(result.rocks) == 2
        assert _agreement(result.labels, truth) == 1.0
    by_centres = BevSegmenter(_config(tmp_path, model, 'grouping = "centres"\n'))
    assert len(by_centres.segment(_cloud(points)).rocks) == 1
    plain = edge_model(tmp_path / "plain.onnx", planes[:, :5], metres_per_pixel=RES)
    assert "grouping = 'distance' needs a model with the interior-distance plane" in \
        _refusal(tmp_path, plain, 'grouping = "distance"\n')


def test_distance_targets_peak_in_each_instance_and_fall_to_where_it_ends() -> None:
    from edge.learning.bev_data import interior_distance, targets

    instances = np.full((7, 13), -1, dtype=np.int32)
    instances[1:6, 1:6] = 0  # 5 x 5
    instances[1:6, 6:11] = 1  # 5 x 5, touches 0 along columns 5 | 6
    instances[0, 12] = 2  # one pixel
    distance = interior_distance(instances)
    assert distance[instances < 0].sum() == 0.0
    assert distance[3, 3] == 1.0 and distance[3, 8] == 1.0 and distance[0, 12] == 1.0
    # one pixel from the edge, the shared one as from the background: a third of the core
    assert distance[3, 5] == pytest.approx(1 / 3) and distance[3, 6] == pytest.approx(1 / 3)
    assert distance[1, 3] == pytest.approx(1 / 3) and distance[2, 3] == pytest.approx(2 / 3)
    planes = targets(instances, RES, boundary=True, distance=True, weights=True)
    assert planes.shape == (7, 7, 13) and np.array_equal(planes[5], distance)


def test_boundary_targets_mark_where_instances_touch_not_where_background_begins() -> None:
    from edge.learning.bev_data import instance_boundaries, targets

    instances = np.full((8, 10), -1, dtype=np.int32)
    instances[2:6, 1:5] = 0
    instances[2:6, 5:8] = 1  # touches 0 along columns 4 | 5
    instances[0, 9] = 2  # alone in a corner
    edge = instance_boundaries(instances)
    expected = np.zeros_like(edge)
    expected[2:6, 4:6] = True
    assert np.array_equal(edge, expected)
    planes = targets(instances, RES, boundary=True)
    assert planes.shape == (5, 8, 10) and np.array_equal(planes[4] > 0, expected)
    assert targets(instances, RES).shape == (4, 8, 10)


def test_a_narrower_centre_sigma_keeps_apart_the_peaks_of_close_centres() -> None:
    from edge.learning.bev_data import CENTRE_SIGMA_M, targets

    instances = np.full((9, 14), -1, dtype=np.int32)
    instances[2:7, 1:6] = 0  # centre (4, 3)
    instances[2:7, 6:11] = 1  # centre (4, 8): five pixels on
    wide = targets(instances, RES)[1]
    narrow = targets(instances, RES, centre_sigma_m=0.03)[1]
    assert wide[4, 3] == narrow[4, 3] == 1.0 and wide[4, 8] == narrow[4, 8] == 1.0
    # two pixels from the nearer centre, midway: exp(-4 / (2 sigma^2)) in pixels
    sigma_px = CENTRE_SIGMA_M / RES
    assert wide[4, 5] == pytest.approx(np.exp(-4 / (2 * sigma_px ** 2)), rel=1e-5)
    assert narrow[4, 5] == pytest.approx(np.exp(-4 / (2 * 1.5 ** 2)), rel=1e-5)
    assert narrow[4, 5] < wide[4, 5] - 0.25  # the valley between the two peaks deeper
    # under a pixel the Gaussian stays one pixel wide
    assert np.array_equal(targets(instances, RES, centre_sigma_m=0.001)[1],
                          targets(instances, RES, centre_sigma_m=RES)[1])


def test_offset_weights_count_each_instance_alike_and_more_where_they_touch() -> None:
    from edge.learning.bev_data import FOCUS_REACH_PX, FOCUS_WEIGHT, targets

    instances = np.full((20, 30), -1, dtype=np.int32)
    instances[2:18, 1:17] = 0  # 256 px
    instances[8:16, 17:25] = 1  # 64 px, touches 0 along columns 16 | 17
    weights = targets(instances, RES, boundary=True, weights=True)[-1]
    assert weights[instances < 0].sum() == 0.0
    far = instances.copy()
    far[:, 17 - FOCUS_REACH_PX - 1:17 + FOCUS_REACH_PX + 1] = -1
    small, large = weights[far == 1], weights[far == 0]
    assert np.allclose(small, small[0]) and np.allclose(large, large[0])
    assert small[0] * 64 == pytest.approx(large[0] * 256)  # one instance, one share
    assert weights[8, 17] == pytest.approx(FOCUS_WEIGHT * small[0])
    assert weights[instances >= 0].mean() == pytest.approx(1.0)


def test_sqrt_offset_weights_give_an_instance_the_root_of_its_size() -> None:
    from edge.learning.bev_data import offset_weights

    instances = np.full((20, 40), -1, dtype=np.int32)
    instances[1:17, 1:17] = 0  # 256 px
    instances[1:9, 25:33] = 1  # 64 px, far from 0: no focus weight
    weights = offset_weights(instances, size_power=0.5)
    large, small = weights[instances == 0], weights[instances == 1]
    assert np.allclose(large, large[0]) and np.allclose(small, small[0])
    assert large.sum() / small.sum() == pytest.approx(2.0)  # sqrt(256 / 64)
    assert weights[instances >= 0].mean() == pytest.approx(1.0)


def test_focus_offset_weights_weigh_pixels_alike_but_more_where_instances_touch() -> None:
    from edge.learning.bev_data import FOCUS_REACH_PX, FOCUS_WEIGHT, offset_weights

    instances = np.full((20, 30), -1, dtype=np.int32)
    instances[2:18, 1:17] = 0  # 256 px
    instances[8:16, 17:25] = 1  # 64 px, touches 0 along columns 16 | 17
    weights = offset_weights(instances, size_power=0.0)
    far = instances.copy()
    far[:, 17 - FOCUS_REACH_PX - 1:17 + FOCUS_REACH_PX + 1] = -1
    plain = weights[far >= 0]
    assert np.allclose(plain, plain[0])  # by area: the small rock's pixels as the large's
    assert weights[8, 16] == pytest.approx(FOCUS_WEIGHT * plain[0])
    assert weights[8, 17] == pytest.approx(FOCUS_WEIGHT * plain[0])
    assert weights[instances >= 0].mean() == pytest.approx(1.0)


def test_ultralytics_seg_export_is_decoded_without_ultralytics(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from bev_support import ultralytics_seg_model

    from edge.perception.bev_segmenter import BevSegmenter

    points, truth = _blocks(split_m=0.32)
    # boxes in input pixels (x0, y0, x1, y1); a third, weaker copy of A is suppressed by NMS
    model = ultralytics_seg_model(tmp_path / "yolo.onnx", (32, 32),
                                  [(4, 4, 16, 24), (16, 4, 28, 24), (4, 4, 16, 24)],
                                  metres_per_pixel=RES, scores=[0.9, 0.8, 0.5])
    result = BevSegmenter(_config(tmp_path, model)).segment(_cloud(points))
    assert len(result.rocks) == 2
    assert _agreement(result.labels, truth) == 1.0


def test_ultralytics_decode_checks_the_output_layout() -> None:
    from edge.perception.instance_decode import decode_ultralytics_seg

    with pytest.raises(ValueError, match="expected 4 \\+ 1 classes \\+ 2 mask coefficients"):
        decode_ultralytics_seg(np.zeros((1, 6, 4)), np.zeros((1, 2, 8, 8)), (32, 32),
                               score_min=0.25, classes=1, min_pixels=1)


def _refusal(tmp_path: Path, model: Path, extra: str = "", span_m: float = 0.64) -> str:
    from edge.perception.bev_segmenter import BevSegmenter

    with pytest.raises(ConfigError) as caught:
        BevSegmenter(_config(tmp_path, model, extra, span_m))
    message = str(caught.value)
    assert "\n" not in message and message.startswith("config key pipeline.bev.model: ")
    return message


def test_model_cards_that_do_not_fit_are_refused_with_one_line(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from bev_support import edge_model, edge_planes, ultralytics_seg_model

    fixed = ultralytics_seg_model(tmp_path / "yolo.onnx", (32, 32), [(4, 8, 16, 20)],
                                  metres_per_pixel=RES)
    assert "takes 32 x 32 images, the pipeline makes 40 x 40" in _refusal(
        tmp_path, fixed, span_m=0.8)
    assert "trained at 0.02 m per pixel, the config asks for 0.01" in _refusal(
        tmp_path, fixed, "resolution_m = 0.01\n")
    planes = edge_planes(np.full((32, 32), -1, dtype=np.int32), [(1, 1)], 32.0)
    odd = edge_model(tmp_path / "odd.onnx", planes, metres_per_pixel=RES,
                     channels=("height", "colour"))
    assert "model takes channels ['height', 'colour'], the pipeline makes only" in _refusal(
        tmp_path, odd)
    plain = edge_model(tmp_path / "plain.onnx", planes, metres_per_pixel=RES)
    assert "grouping = 'boundary' needs a model with the boundary plane" in _refusal(
        tmp_path, plain, 'grouping = "boundary"\n')
    card = json.loads(plain.with_name("plain.card.json").read_text())
    card["outputs"] = ["foreground", "boundary"]
    plain.with_name("plain.card.json").write_text(json.dumps(card))
    assert "an edge-format card's outputs are ['foreground', 'centre', 'offset_row', " \
        "'offset_col'] or" in _refusal(tmp_path, plain)
    card = json.loads(fixed.with_name("yolo.card.json").read_text())
    card["classes"] = ["ore"]
    fixed.with_name("yolo.card.json").write_text(json.dumps(card))
    assert "model classes ['ore'] lack ['rock']" in _refusal(tmp_path, fixed)
    fixed.write_bytes(fixed.read_bytes() + b"\0")
    assert "does not match its card's" in _refusal(tmp_path, fixed)
    fixed.with_name("yolo.card.json").unlink()
    assert "no model card yolo.card.json beside it" in _refusal(tmp_path, fixed)
    assert "model file not found" in _refusal(tmp_path, tmp_path / "missing.onnx")


def test_centroid_v2_drops_outliers_and_v1_clusters_the_masks() -> None:
    points, truth = _blocks()
    stray = np.array([[0.2, 0.3, 1.4]])  # a flying pixel above block A, in its mask
    cloud = np.vstack([points, stray])
    labels = np.concatenate([truth, [0]]).astype(np.int32)
    v2 = rocks_v2(cloud, labels.copy(), neighbors=16, std_ratio=1.0, max_points=1500)
    plain = cloud[labels == 0].mean(axis=0)
    block_a = points[truth == 0].mean(axis=0)
    rock_a = next(rock for rock in v2 if np.isclose(rock.centroid_m[2], 0.3, atol=0.01))
    assert abs(rock_a.centroid_m[2] - block_a[2]) < 0.1 * abs(plain[2] - block_a[2])
    v1_labels = labels.copy()
    v1 = rocks_v1(cloud, v1_labels)
    assert len(v1) == 2
    assert _agreement(v1_labels[:-1], truth) > 0.95


def test_mean_centroid_keeps_a_sparsely_seen_flank_that_v2_drops() -> None:
    # a rock's densely seen top (5 mm apart, z 0.3) and its flank seen at a grazing angle
    # (2 cm apart, x = 0.2, z 0.02-0.28): real points, sparse
    xs, ys = np.meshgrid(np.arange(0.0, 0.2, 0.005), np.arange(0.0, 0.2, 0.005))
    top = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.3)])
    ys, zs = np.meshgrid(np.arange(0.0, 0.2, 0.02), np.arange(0.02, 0.29, 0.02))
    flank = np.column_stack([np.full(ys.size, 0.2), ys.ravel(), zs.ravel()])
    points = np.vstack([top, flank])
    labels = np.zeros(len(points), dtype=np.int32)
    visible = points.mean(axis=0)
    (mean,) = rocks_mean(points, labels.copy())
    (v2,) = rocks_v2(points, labels.copy(), neighbors=16, std_ratio=1.0, max_points=5000)
    assert np.allclose(mean.centroid_m, visible)
    assert v2.centroid_m[2] - visible[2] > 0.005  # SOR pulled it up to the top


def test_points_under_an_overhang_take_the_nearest_top_layer_instance() -> None:
    # rock 1's flank: a vertical strip at x = 0.38 m, z 0.05-0.25, below its top (z 0.26
    # from x = 0.42); rock 0's overhang (z 0.4) covers the flank's pixel (x 0.3-0.4), so
    # the pixel's instance is rock 0's
    flank = np.array([[0.38, 0.25, z] for z in np.arange(0.25, 0.04, -0.02)])
    rock1_top = np.array([[x, 0.25, 0.26] for x in np.arange(0.42, 0.6, 0.02)])
    overhang = np.array([[x, 0.25, 0.4] for x in np.arange(0.1, 0.39, 0.02)])
    points = np.vstack([flank, rock1_top, overhang])
    image = project(points, _grid())
    pixel_instance = np.where(points[:, 0] < 0.4, 0, 1).astype(np.int32)
    refined = refine_labels(points, pixel_instance.copy(), image.pixel_of_point,
                            image.top_point, depth_m=0.08, cell_m=0.05)
    assert (refined[:len(flank)] == 1).all()  # grown down from rock 1's top edge
    assert (refined[len(flank):] == pixel_instance[len(flank):]).all()
    unchanged = refine_labels(points, pixel_instance.copy(), image.pixel_of_point,
                              image.top_point, depth_m=0.0, cell_m=0.05)
    assert (unchanged == pixel_instance).all()


def test_points_of_a_mask_edge_pixel_take_the_nearest_interior_instance() -> None:
    # two slabs meeting at x = 0.2 m, A (z 0.2) left and B (z 0.3) right, 5 mm apart;
    # the mask gives A one 20 mm column too many (x 0.20-0.22, B's points)
    grid = BevGrid(fwd_range_m=(0.0, 0.4), side_range_m=(0.0, 0.2), resolution_m=0.02,
                   height_range_m=(0.0, 0.4))
    xs, ys = np.meshgrid(np.arange(0.0025, 0.4, 0.005), np.arange(0.0025, 0.2, 0.005))
    points = np.column_stack([xs.ravel(), ys.ravel(), np.where(xs.ravel() < 0.2, 0.2, 0.3)])
    image = project(points, grid)
    instances = np.where(np.arange(20)[None, :] <= 10, 0, 1).repeat(10, axis=0)
    labels = instances.reshape(-1)[image.pixel_of_point].astype(np.int32)
    truth = (points[:, 0] >= 0.2).astype(np.int32)
    kept = refine_labels(points, labels.copy(), image.pixel_of_point, image.top_point,
                         depth_m=0.05, cell_m=0.05)
    refined = refine_labels(points, labels.copy(), image.pixel_of_point, image.top_point,
                            depth_m=0.05, cell_m=0.05, instances=instances)
    assert (kept[(points[:, 0] > 0.2) & (points[:, 0] < 0.22)] == 0).all()
    assert (refined == truth).all()


def test_an_instance_without_interior_pixels_keeps_its_edge() -> None:
    instances = np.full((6, 8), -1, dtype=np.int32)
    instances[1:5, 1:4] = 0  # 4 x 3: one column of interior
    instances[1:5, 5:7] = 1  # 4 x 2: all edge
    edge = edge_pixels(instances)
    assert not edge[2:4, 2].any() and edge[1:5, 1].all() and edge[1:5, 3].all()
    assert not edge[instances == 1].any()
    assert edge[0, 1:4].all()  # background beside instance 0


def test_a_point_alone_in_3d_keeps_no_instance_whatever_its_pixel() -> None:
    # a 5 mm grid slab (instance 0) and a flying pixel hanging 0.15 m above its middle,
    # in one of the slab's pixels; two points 10 mm apart alone above its corner
    xs, ys = np.meshgrid(np.arange(0.0025, 0.4, 0.005), np.arange(0.0025, 0.2, 0.005))
    slab = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.2)])
    flying = np.array([[0.2, 0.1, 0.35]])
    pair = np.array([[0.05, 0.05, 0.36], [0.06, 0.05, 0.36]])
    points = np.vstack([slab, flying, pair])
    grid = BevGrid(fwd_range_m=(0.0, 0.4), side_range_m=(0.0, 0.2), resolution_m=0.02,
                   height_range_m=(0.0, 0.4))
    image = project(points, grid)
    labels = np.zeros(len(points), dtype=np.int32)
    refined = refine_labels(points, labels.copy(), image.pixel_of_point, image.top_point,
                            depth_m=0.0, cell_m=0.03, min_neighbours=2)
    assert (refined[:len(slab)] == 0).all()
    assert (refined[len(slab):] == -1).all()
    one = refine_labels(points, labels.copy(), image.pixel_of_point, image.top_point,
                        depth_m=0.0, cell_m=0.03, min_neighbours=1)
    assert one[len(slab)] == -1 and (one[len(slab) + 1:] == 0).all()
    kept = refine_labels(points, labels.copy(), image.pixel_of_point, image.top_point,
                         depth_m=0.0, cell_m=0.03, min_neighbours=0)
    assert (kept == 0).all()
