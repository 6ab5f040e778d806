"""The image pipeline (Niu et al. 2019): detections scored at IoU 0.75, boxes decoded from
the model's planes, each box lifted to its rock by depth, struck at its centroid on the
RANSAC plane, nearest the camera first; `edge detect --pipeline image` end to end with
a model the test builds, and the refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from training_support import train_tiny

from drivers.recording import RecordingWriter
from drivers.sim.world import SimWorld, sim_pose, stereo_rig
from drivers.sim_config import SimSensorConfig
from edge.config import Config, SimConfig
from edge.learning.image_data import (
    ImageSpec,
    block_instances,
    box_targets,
    scene_station,
    turned_boxes,
)
from edge.learning.image_eval import DetectionCounts, box_iou
from edge.perception.image_detector import (
    FOLDED_CHANNELS,
    decode_detections,
    folded,
    network_input,
    turned_input,
    unfolded,
)
from edge.perception.image_segmenter import dominant_depth_run

ROOT = Path(__file__).resolve().parent.parent


def test_detections_count_at_iou_075_with_duplicates_false_and_small_boulders_ignored():
    truth = np.array([[0, 0, 100, 100], [200, 0, 300, 100]], dtype=float)
    ignored = np.array([[400, 0, 420, 20]], dtype=float)
    boxes = np.array([[0, 0, 100, 90],      # IoU 0.9: found
                      [0, 0, 100, 80],      # the same boulder again: false
                      [200, 0, 300, 70],    # IoU 0.7: not good enough, false
                      [401, 0, 420, 20]])   # a boulder too small to count: left out
    counts = DetectionCounts()
    counts.add(boxes, np.array([0.9, 0.8, 0.7, 0.6]), truth, ignored)
    assert (counts.true_positives, counts.false_positives, counts.false_negatives) == (1, 2, 1)
    assert counts.precision == pytest.approx(1 / 3) and counts.recall == pytest.approx(0.5)
    assert box_iou(boxes[:1], truth[:1])[0, 0] == pytest.approx(0.9)


def test_decoded_boxes_cover_each_instance_but_its_strays_scaled_back_best_first():
    planes = np.full((4, 12, 16), -10.0, dtype=np.float32)
    planes[0, 2:6, 3:9] = 10.0   # instance A: rows 2-5, cols 3-8
    planes[0, 8:11, 12:15] = 10.0  # instance B
    planes[1, 4, 6] = 0.0        # A's centre, score 0.5
    planes[1, 9, 13] = 10.0      # B's centre, score ~1
    planes[2:] = 0.0
    planes[0, 0, 15] = 10.0      # a stray pixel voting for A's centre: not in A's box
    planes[2, 0, 15], planes[3, 0, 15] = 4 / 32, -9 / 32
    found = decode_detections(planes, scale=(2.0, 2.0), foreground_min=0.5, centre_min=0.3,
                              offset_scale_px=32.0, min_pixels=4)
    np.testing.assert_allclose(found.boxes, [[24, 16, 30, 22], [6, 4, 18, 12]])
    assert found.scores[0] > 0.99 and found.scores[1] == pytest.approx(0.5)
    assert (found.instances == 1).sum() == 24 and found.instances[0, 15] == -1


def test_a_detection_without_its_centre_among_its_pixels_is_dropped():
    planes = np.full((4, 12, 16), -10.0, dtype=np.float32)
    planes[2:] = 0.0
    planes[0, 2:6, 2:6] = 10.0   # a rock with its centre
    planes[1, 4, 4] = 10.0
    planes[0, 2:6, 10:14] = 10.0  # pixels voting for a centre on the background beside them
    planes[1, 9, 12] = 10.0
    planes[2, 2:6, 10:14] = 5 / 32
    found = decode_detections(planes, scale=(4.0, 4.0), foreground_min=0.5, centre_min=0.2,
                              offset_scale_px=32.0, min_pixels=4)
    np.testing.assert_allclose(found.boxes, [[8, 8, 24, 24]])
    assert set(np.unique(found.instances)) == {-1, 0}


def test_a_wider_peak_window_keeps_one_centre_for_a_long_rock_and_must_be_odd(tmp_path):
    from edge.config import ConfigError, load_config

    planes = np.full((4, 8, 20), -10.0, dtype=np.float32)
    planes[0, 2:6, 2:16] = 10.0  # one long rock
    planes[1, 3, 5], planes[1, 4, 11] = 2.0, 1.0  # two bumps of its heatmap, 6 pixels apart
    planes[2:] = 0.0
    counts = [len(decode_detections(planes, scale=(4.0, 4.0), foreground_min=0.5,
                                    centre_min=0.2, offset_scale_px=32.0, min_pixels=4,
                                    peak_window_px=window).boxes) for window in (5, 9, 13)]
    assert counts == [2, 2, 1]
    site = tmp_path / "site.toml"
    site.write_text("[pipeline.image]\npeak_window = 8\n")
    with pytest.raises(ConfigError, match="peak_window must be odd"):
        load_config(site)
    assert load_config(None).pipeline.image.peak_window == 9


def test_box_targets_turn_and_flip_with_their_picture():
    instances = np.full((7, 11), -1)
    instances[1:4, 2:9] = 0
    instances[5:7, 0:3] = 1
    boxes = np.array([[2, 1, 9, 4], [0, 5, 3, 7]], dtype=float)  # the masks' own boxes
    for turns in range(4):
        for flipped in (False, True):
            seen = np.rot90(instances, turns)
            seen = seen[:, ::-1] if flipped else seen
            got = turned_boxes(boxes, instances.shape, turns, flipped)
            for k in range(2):
                rows, cols = np.nonzero(seen == k)
                np.testing.assert_allclose(
                    got[k], [cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])
    planes = box_targets(instances, np.array([[1.5, 0.25, 9.0, 4.0], [0, 5, 3, 7]]))
    # pixel (row 1, col 2): centre (2.5, 1.5); its box's left edge 1.0 away, top 1.25
    np.testing.assert_allclose(planes[:, 1, 2], [1.0, 1.25, 6.5, 2.5])
    assert (planes[:, 0, 0] == 0).all()


def test_a_folded_input_holds_every_picture_pixel_and_turns_as_its_picture_does():
    picture = np.arange(8 * 12, dtype=np.uint8).reshape(8, 12)
    folded = network_input(picture, FOLDED_CHANNELS, (2, 3))
    assert folded.shape == (16, 2, 3)
    # channel grey_RC of model pixel (y, x) is picture pixel (4y + R, 4x + C)
    assert folded[FOLDED_CHANNELS.index("grey_13"), 1, 2] * 255 == picture[5, 11]
    for turns in range(4):
        for flipped in (False, True):
            seen = np.rot90(picture, turns)
            seen = np.ascontiguousarray(seen[:, ::-1] if flipped else seen)
            np.testing.assert_array_equal(
                turned_input(folded, turns, flipped),
                network_input(seen, FOLDED_CHANNELS, (seen.shape[0] // 4, seen.shape[1] // 4)))
    grey = network_input(picture, ("grey",), (2, 3))
    np.testing.assert_array_equal(turned_input(grey, 1, True),
                                  np.rot90(grey, 1, (1, 2))[:, :, ::-1])


def test_a_model_pixel_is_the_boulder_holding_most_of_its_block():
    ids = np.full((4, 8), -1)
    ids[:, 0:3] = 5    # 12 of the first block's 16 pixels: boulder 5's
    ids[:2, 4:8] = 7   # half of the second block: 7's (at least half)
    ids[2:, 4:8] = 9   # the other half, but 9 is gravel
    instances, rocks = block_instances(ids, np.array([5, 7]), 4)
    np.testing.assert_array_equal(instances, [[0, 1]])
    np.testing.assert_array_equal(rocks, [5, 7])
    ids[:, 2] = -1     # 8 of 16 left to 5, 7 loses its half to 9
    ids[1, 4:8] = 9
    instances, rocks = block_instances(ids, np.array([5, 7]), 4)
    np.testing.assert_array_equal(instances, [[0, -1]])
    np.testing.assert_array_equal(rocks, [5])


def test_training_stations_carry_every_rock_family_dark_to_bright():
    local, dust = scene_station(Config(), ImageSpec(), 0, 3)
    assert set(local.sim.rock_shapes) == {"faceted", "slab", "elongated", "cobble", "tipped",
                                          "irregular"}
    assert local.sim.rock_reflectivity == (0.08, 0.7) and 0.0 <= dust <= 0.1


def test_training_stations_are_mostly_auto_exposed_the_rest_fixed_at_3_to_5_ms():
    spec = ImageSpec()
    exposures = [scene_station(Config(), spec, 0, i)[0].sensors["pair"].exposure_time_s
                 for i in range(20)]
    fixed = [e for e in exposures if e is not None]
    assert 2 <= len(fixed) <= 9  # a quarter of 20, give or take the draw
    assert all(spec.exposure_s[0] <= e <= spec.exposure_s[1] for e in fixed)
    fixed_only = scene_station(Config(), ImageSpec(auto_exposure_share=0.0), 0, 3)[0]
    assert fixed_only.sensors["pair"].exposure_time_s is not None


def test_a_left_only_pair_renders_the_pairs_left_picture_pixel_for_pixel():
    # the training's pictures leave the right camera uncast: the left must not change
    sensor = SimSensorConfig(camera="stereo", position_m=(0.3, -1.2, 3.6),
                             look_at_m=(0.0, 0.0, 0.0), rate_hz=15.0)
    config = Config(sensors={"cam": sensor}, sim=SimConfig(seed=3, process=False))
    frames = []
    for left_only in (False, True):
        world = SimWorld(config, stereo_left_only=left_only)
        try:
            frames.append(world.render("cam", sim_pose(config, "cam"), seq=2,
                                       timestamp_s=0.0, dust=0.05))
        finally:
            world.close()
    pair, left = frames
    assert set(pair.images) == {"left", "right"} and set(left.images) == {"left"}
    np.testing.assert_array_equal(left.images["left"], pair.images["left"])
    np.testing.assert_array_equal(left.truth_ids, pair.truth_ids)
    np.testing.assert_array_equal(left.truth_depth_m, pair.truth_depth_m)


def test_voted_boxes_are_each_edges_median_of_the_pixels_votes():
    planes = np.full((8, 12, 16), -10.0, dtype=np.float32)
    planes[0, 2:6, 3:9] = 10.0   # one instance: rows 2-5, cols 3-8
    planes[1, 4, 6] = 10.0
    planes[2:4] = 0.0
    box = np.array([2.6, 1.3, 9.4, 6.2])  # finer than the model's pixels
    rows, cols = np.mgrid[0:12, 0:16] + 0.5
    planes[4] = np.log(np.maximum(cols - box[0], 0.25))
    planes[5] = np.log(np.maximum(rows - box[1], 0.25))
    planes[6] = np.log(np.maximum(box[2] - cols, 0.25))
    planes[7] = np.log(np.maximum(box[3] - rows, 0.25))
    planes[4, 3, 4] = np.log(40.0)  # one pixel's wild vote moves nothing
    found = decode_detections(planes, scale=(2.0, 4.0), foreground_min=0.5, centre_min=0.3,
                              offset_scale_px=32.0, min_pixels=4)
    np.testing.assert_allclose(found.boxes, [box * (2.0, 4.0, 2.0, 4.0)], atol=1e-5)
    masked = decode_detections(planes[:4], scale=(2.0, 4.0), foreground_min=0.5,
                               centre_min=0.3, offset_scale_px=32.0, min_pixels=4)
    np.testing.assert_allclose(masked.boxes, [[6, 8, 18, 24]])


def test_fine_planes_box_each_instance_at_the_pictures_pixels_not_its_neighbours():
    coarse = np.full((12, 16), -1)
    coarse[2:6, 3:9] = 0   # rock A's model pixels
    coarse[6, 3:9] = 1     # rock B, touching A from below
    picture = np.zeros((48, 64), dtype=bool)  # A's picture pixels: x 13..36, y 9..22
    picture[9:23, 13:37] = True
    picture[24:28, 13:37] = True   # B's, x 13..36, y 24..27
    planes = np.zeros((24, 12, 16), dtype=np.float32)
    planes[0] = np.where(coarse >= 0, 10.0, -10.0)
    planes[1] = -10.0
    for k, (r, c) in enumerate([(3, 6), (6, 6)]):
        planes[1, r, c] = 10.0
        rr, cc = np.nonzero(coarse == k)
        planes[2, rr, cc], planes[3, rr, cc] = (r - rr) / 32, (c - cc) / 32
    planes[8:] = folded(np.where(picture, 10.0, -10.0))
    found = decode_detections(planes, scale=(4.0, 4.0), foreground_min=0.5, centre_min=0.3,
                              offset_scale_px=32.0, min_pixels=4, votes=False)
    # A reaches into the free model pixel column 9 (picture column 36) beside it, not
    # into B's row nor into the free pixel (6, 9) diagonal to it, which is B's neighbour
    boxes = {tuple(box) for box in found.boxes.tolist()}
    assert boxes == {(13.0, 9.0, 37.0, 23.0), (13.0, 24.0, 37.0, 28.0)}
    a = int(np.argmin(found.boxes[:, 1]))  # A's picture pixels are its mask's
    np.testing.assert_array_equal(found.fine_instances == a,
                                  picture & (np.arange(48) < 23)[:, None])
    assert unfolded(folded(picture)).tolist() == picture.tolist()


def test_a_box_head_detector_votes_its_boxes_unless_told_to_box_its_masks(tmp_path):
    pytest.importorskip("torch")
    from image_support import image_model

    from edge.perception.image_detector import ImageDetector

    instances = np.full((12, 16), -1)
    instances[2:6, 3:9] = 0
    box = np.array([2.6, 1.3, 9.4, 6.2])
    model = image_model(tmp_path / "boxes.onnx", instances, boxes=box[None])
    picture = np.zeros((48, 64), dtype=np.uint8)  # four picture pixels a model pixel
    votes = ImageDetector(model, centre_min=0.3).detect(picture)
    masks = ImageDetector(model, centre_min=0.3, boxes="masks").detect(picture)
    np.testing.assert_allclose(votes.boxes, [box * 4], atol=1e-4)
    np.testing.assert_allclose(masks.boxes, [[12, 8, 36, 24]])


def test_a_mask_lift_takes_a_fine_detections_picture_pixels_not_its_model_pixels():
    from edge.perception.image_detector import Detections
    from edge.perception.image_segmenter import ImageSegmenter

    fine = np.full((8, 8), -1, dtype=np.int32)
    fine[:, :6] = 0  # the rock's picture pixels; its model pixels (4 x 4) hold cols 0..3
    found = Detections(np.array([[0.0, 0.0, 6.0, 8.0]]), np.array([0.9]),
                       np.array([[0, -1], [0, -1]], dtype=np.int32), (4.0, 4.0), fine)
    segmenter = ImageSegmenter.__new__(ImageSegmenter)  # the lift alone, no model
    segmenter._params = Config().pipeline.image.model_copy(update={"lift": "mask"})
    pixels = np.arange(64)
    (rock,) = segmenter._lift(found, pixels + 100, pixels, 8, np.full(64, 3.0))
    np.testing.assert_array_equal(rock.indices, np.flatnonzero(fine.reshape(-1) == 0) + 100)


def test_a_mask_rocks_box_is_its_masks_pixels_at_its_depth_with_the_clouds_band_too():
    from edge.perception.image_detector import Detections
    from edge.perception.image_segmenter import mask_rock_box
    from edge.stereo.depth import edge_band

    depth = np.full((24, 32), 3.4, dtype=np.float32)  # the grate
    depth[6:18, 8:24] = 3.0  # the rock: x 8..23, y 6..17
    depth[0, 0] = np.nan
    instances = np.full((6, 8), -1, dtype=np.int32)
    instances[1:5, 2:6] = 0  # its mask, 4 x 4 picture pixels a model pixel: y 4..19
    found = Detections(np.array([[8.0, 4.0, 24.0, 20.0]]), np.array([0.9]), instances,
                       (4.0, 4.0))
    stereo = Config().stereo
    band = edge_band(depth, stereo.edge_step_m, stereo.edge_band_px, stereo.edge_gap_px)
    rows, cols = np.nonzero((depth == 3.0) & ~band)  # the rock's points in the cloud
    assert cols.min() > 8 and rows.max() + 1 < 18  # their box falls short
    np.testing.assert_array_equal(mask_rock_box(found, 0, depth, (3.0, 3.0)), [8, 6, 24, 18])
    assert mask_rock_box(found, 0, depth, (2.0, 2.5)) is None


def test_a_mask_rocks_box_grows_onto_its_surface_up_to_the_band_but_over_no_depth_edge():
    from edge.perception.image_detector import Detections
    from edge.perception.image_segmenter import mask_rock_box

    depth = np.full((24, 40), 3.4, dtype=np.float32)  # the grate
    depth[4:20, 4:30] = 3.0 + np.linspace(0.0, 0.06, 26, dtype=np.float32)  # the rock, tilted
    depth[4:20, 30:36] = 3.03  # a rock touching it, 0.03 m in front of its edge there
    depth[12, 4:8] = np.nan
    fine = np.full((24, 40), -1, dtype=np.int32)
    fine[8:16, 8:24] = 0  # the mask: 4 pixels short of the rock's left, top and bottom,
    #                       6 short of its right
    found = Detections(np.array([[8.0, 8.0, 24.0, 16.0]]), np.array([0.9]),
                       np.full((6, 10), -1, dtype=np.int32), (4.0, 4.0), fine)
    run = (3.0, 3.06)  # the depths of the rock's points
    np.testing.assert_array_equal(mask_rock_box(found, 0, depth, run), [8, 8, 24, 16])
    np.testing.assert_array_equal(  # 3 pixels on its own surface, none onto the others
        mask_rock_box(found, 0, depth, run, grow_px=3, step_m=0.01), [5, 5, 27, 19])
    np.testing.assert_array_equal(
        mask_rock_box(found, 0, depth, run, grow_px=9, step_m=0.01), [4, 4, 30, 20])


def test_a_box_takes_the_largest_run_of_depths_without_a_jump():
    depths = np.array([3.50, 3.02, 3.55, 3.00, 3.52, 3.05, 3.53, 3.51])
    np.testing.assert_array_equal(dominant_depth_run(depths, 0.08), [0, 2, 4, 6, 7])
    assert len(dominant_depth_run(np.empty(0), 0.08)) == 0


@pytest.fixture(scope="module")
def stereo_scene(tmp_path_factory):
    """A simulated pair over a pile, its depth, and a model whose detections are the
    boulders' true pixels (so the test checks the lifting, not a network)."""
    pytest.importorskip("torch")
    from image_support import image_model

    from edge.stereo.depth import StereoDepth

    sensor = SimSensorConfig(camera="stereo", position_m=(-0.2, -1.6, 3.4),
                             look_at_m=(0.0, 0.0, 0.0), rate_hz=15.0)
    config = Config(sensors={"cam": sensor}, sim=SimConfig(seed=5, process=False))
    world = SimWorld(config)
    raw = world.render("cam", sim_pose(config, "cam"), seq=0, timestamp_s=0.0)
    boulders = sorted(rock.id for rock in world.truth_rocks() if not rock.gravel)
    world.close()
    calibration = stereo_rig(config, "cam").calibration("cam")
    frame, _ = StereoDepth(calibration, config.stereo).with_depth(raw)
    small = frame.truth_ids[::2, ::2]
    instances = np.full(small.shape, -1, dtype=np.int32)
    keep = np.isin(small, boulders)
    instances[keep] = np.unique(small[keep], return_inverse=True)[1]
    model = image_model(tmp_path_factory.mktemp("model") / "truth.onnx", instances)
    pipeline = config.pipeline.model_copy(update={
        "name": "image", "image": config.pipeline.image.model_copy(update={"model": str(model)})})
    return config.model_copy(update={"pipeline": pipeline}), raw, frame, calibration


def test_each_box_is_lifted_to_its_own_rock_and_struck_nearest_the_camera_first(stereo_scene):
    from edge.model import FrameSet
    from edge.perception.fusion import fuse
    from edge.perception.image_segmenter import ImageSegmenter
    from edge.planning import make_plan

    config, _, frame, _ = stereo_scene
    pose = sim_pose(config, "cam")
    cloud = fuse(FrameSet(0, {"cam": frame}), {"cam": pose}, config)
    assert set(cloud.views) == {"cam"}
    segmentation = ImageSegmenter(config).segment(cloud)
    assert len(segmentation.rocks) >= 4
    majority = []
    for rock in segmentation.rocks:
        ids, counts = np.unique(cloud.truth_ids[rock.point_indices], return_counts=True)
        majority.append(int(ids[np.argmax(counts)]))
        assert counts.max() > 0.6 * rock.n_points  # mostly one boulder
        # the paper's centroid: a point of the rock's surface
        assert np.min(np.linalg.norm(cloud.points_m[rock.point_indices] - rock.centroid_m,
                                     axis=1)) < 1e-9
    assert len(set(majority)) == len(majority)  # one rock per boulder
    depths = [segmentation.order_keys[rock.id] for rock in segmentation.rocks]
    assert depths == sorted(depths)
    plan = make_plan(cloud, segmentation, config)
    assert plan.targets
    camera = pose[:3, 3]
    for target in plan.targets:
        point, normal = segmentation.aims[target.rock_id]
        np.testing.assert_allclose(target.break_point_m, point)
        assert abs(np.linalg.norm(target.normal) - 1.0) < 1e-9 and target.normal[2] > 0.5
        rock = segmentation.rocks[target.rock_id]
        assert np.linalg.norm(point - rock.centroid_m) < 0.05  # on the plane at the centroid
    order = [np.linalg.norm(t.break_point_m - camera) for t in plan.targets]
    assert [t.order for t in plan.targets] == list(range(len(plan.targets)))
    keys = [segmentation.order_keys[t.rock_id] for t in plan.targets]
    assert keys == sorted(keys) and order[0] <= max(order)
    # the planner's own break points and order when asked
    planner = config.pipeline.image.model_copy(update={"break_point": "planner",
                                                       "order": "planner"})
    own = config.model_copy(update={"pipeline": config.pipeline.model_copy(
        update={"image": planner})})
    other = ImageSegmenter(own).segment(cloud)
    assert other.aims is None and other.order_keys is None
    assert make_plan(cloud, other, own).targets
    # masks instead of boxes: a neighbour's corner in a box stays the neighbour's
    masks = config.model_copy(update={"pipeline": config.pipeline.model_copy(update={
        "image": config.pipeline.image.model_copy(update={"lift": "mask"})})})
    for rock in ImageSegmenter(masks).segment(cloud).rocks:
        _, counts = np.unique(cloud.truth_ids[rock.point_indices], return_counts=True)
        assert counts.max() > 0.85 * rock.n_points


def test_detect_pipeline_image_writes_a_plan_from_a_stereo_recording_and_refuses_a_cloud(
        tmp_path, stereo_scene):
    config, raw, _, calibration = stereo_scene
    recording = tmp_path / "rec"
    RecordingWriter(recording, {"cam": "SIM-CAM"}, {"cam": calibration}).write(raw)
    cloud = tmp_path / "cloud.ply"
    cloud.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                     "property float y\nproperty float z\nend_header\n0 0 0.5\n")
    site = tmp_path / "site.toml"
    site.write_text(
        '[sensors.cam]\ndriver = "sim"\ncamera = "stereo"\nposition_m = [-0.2, -1.6, 3.4]\n'
        'look_at_m = [0.0, 0.0, 0.0]\n'
        f'[pipeline.image]\nmodel = "{config.pipeline.image.model}"\n')
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "edge", "detect", str(recording), str(cloud), "--config",
         str(site), "--pipeline", "image", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 1, done.stderr  # the cloud: no pictures
    errors = done.stderr.strip().splitlines()
    assert len(errors) == 1 and "cloud.ply" in errors[0] and "stereo" in errors[0]
    plan = json.loads((out / "rec_000000.json").read_text())
    assert plan["pipeline"] == "image" and plan["model"]["name"] == "truth"
    assert len(plan["rocks"]) >= 4
    targets = [rock for rock in plan["rocks"] if rock["order"] is not None]
    assert targets and sorted(rock["order"] for rock in targets) == list(range(len(targets)))
    assert (np.load(out / "rec_000000.labels.npy") >= 0).sum() > 1000
    assert np.load(out / "rec_000000.depth.npy").shape == (480, 640)


def test_the_service_refuses_the_image_pipeline_without_a_stereo_sensor():
    from types import SimpleNamespace

    from edge.config import ConfigError, load_config
    from edge.stereo.sensor import refuse_without_pictures

    image = SimpleNamespace(name="image", needs_views=True)
    config = load_config(None)  # two simulated blaze-101s
    with pytest.raises(ConfigError, match=r"^config key pipeline.name: the image pipeline "
                                          r"needs a stereo sensor's pictures; none of "
                                          r"sensors left, right is a stereo pair$"):
        refuse_without_pictures(config, image)
    refuse_without_pictures(config, SimpleNamespace(name="geometric"))
    pair = SimSensorConfig(camera="stereo", position_m=(0.2, -1.6, 3.4),
                           look_at_m=(0.0, 0.0, 0.0))
    refuse_without_pictures(config.model_copy(update={"sensors": {
        **config.sensors, "right": pair}}), image)


def test_a_tiny_image_training_run_writes_a_detector_the_pipeline_loads(tmp_path):
    pytest.importorskip("torch")
    out = tmp_path / "tiny.onnx"
    card, stderr = train_tiny("image", out, scenes=1, seed=3, timeout_s=600)
    from edge.config import load_config
    from edge.perception.image_segmenter import ImageSegmenter

    assert card.task == "image-detect"
    assert card.input.channels == FOLDED_CHANNELS
    assert (card.input.height, card.input.width) == (120, 160)
    assert {"precision", "recall", "iou_min", "scenes"} <= set(card.metrics)
    assert "val" in stderr  # the validation loss every epoch
    site = tmp_path / "site.toml"
    site.write_text(f'[pipeline.image]\nmodel = "{out}"\n')
    assert ImageSegmenter(load_config(site)).model_info["sha256"] == card.sha256
