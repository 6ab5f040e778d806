"""Image detector benchmark: precision and recall at IoU 0.75 (Niu et al. 2019's criterion)
on unseen simulated pictures, side by side with a baseline, and the image pipeline's
boulders one-to-one.

Each scene is a simulated stereo pair, its depth (`[stereo]`, the plane sweep by
default) and its rectified left picture with the simulator's truth per pixel:

- `varied`: stations, loads of every rock family, baselines, exposures and dust drawn as
  for training (`edge.learning.image_data`), from a seed the model never saw (training:
  seed 0);
- `default`: the pair of bench_stereo (3.4 m up, looking at the grate centre, baseline
  0.3 m) over the config's own loads, at each --dust level.

Detector: the shipped model (or --model) through `ImageDetector`, at the image
pipeline's thresholds. Baseline: the boxes of the geometric pipeline's clusters
(Lampinen & Mattila 2021) on the same pair's depth cloud, each cluster's box the
bounding box of its pixels (clusters of BASELINE_MIN_POINTS points or more). Both are
scored by `edge.learning.image_eval` against the
boxes of the boulders seen on at least MIN_BOX_PIXELS pixels; a box on a smaller
boulder or on gravel counts neither way. One-to-one: `edge.perception.scoring` on the
pair's cloud (boulders of at least 300 fused points), the image pipeline's rocks (its
boxes lifted, the default, and its masks, `lift = "mask"`) and the geometric
pipeline's. The `lift = "mask"` row's precision and recall are of its rocks' boxes,
each the bounding box of its mask's pixels in its depth run on the depth map, grown
across no depth edge by up to the cloud's edge band (a box refined by the depth: a
shadow or the grate in a detection's mask is not the rock's, the rest of its surface
beside the mask is; not its points' pixels, which the band leaves short), scored as the
detector's, their points as the score. CPU ms: the detector's processor time per picture (this
process, all threads), median over the scenes. `--compare MODEL ...`: other detectors
scored on the same pictures and clouds (their boxes lifted), e.g. the model a new one
would replace.

    .venv/bin/python benchmarks/bench_image.py --scenes 40 --seed 9
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import describe_machine  # noqa: E402

from drivers.sim import SimWorld  # noqa: E402
from drivers.sim.world import sim_pose, stereo_rig  # noqa: E402
from drivers.sim_config import SimSensorConfig  # noqa: E402
from edge.config import Config, StereoConfig, load_config  # noqa: E402
from edge.learning.image_data import SENSOR, ImageSpec, scene_station, truth_boxes  # noqa: E402
from edge.learning.image_eval import IOU_MIN, DetectionCounts  # noqa: E402
from edge.model import RECTIFIED_LEFT, FrameSet, Segmentation  # noqa: E402
from edge.perception import create_segmenter  # noqa: E402
from edge.perception.fusion import fuse  # noqa: E402
from edge.perception.image_detector import Detections  # noqa: E402
from edge.perception.image_segmenter import detection_at, mask_rock_box  # noqa: E402
from edge.perception.scoring import Score, score  # noqa: E402
from edge.stereo.depth import StereoDepth  # noqa: E402

MIN_VISIBLE_POINTS = 300
#: baseline clusters smaller than this are not boxes (stereo noise makes many fragments;
#: a counted boulder, 400 pixels, has about 200 points at the fusion's pixel stride 2)
BASELINE_MIN_POINTS = 100
POSE = {"position_m": (0.2, -1.6, 3.4), "look_at_m": (0.0, 0.0, 0.0)}


def cluster_boxes(labels: np.ndarray, pixels: np.ndarray, width: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(boxes, sizes) of the labelled clusters: the bounding boxes of their pixels."""
    boxes, sizes = [], []
    for label in np.unique(labels[labels >= 0]):
        mine = pixels[labels == label]
        if len(mine) < BASELINE_MIN_POINTS:
            continue
        rows, cols = mine // width, mine % width
        boxes.append([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])
        sizes.append(len(mine))
    return np.array(boxes, dtype=float).reshape(-1, 4), np.array(sizes, dtype=float)


def rock_boxes(segmentation: Segmentation, found: Detections, pixels: np.ndarray,
               depth_m: np.ndarray, stereo: StereoConfig) -> tuple[np.ndarray, np.ndarray]:
    """(boxes, sizes) of a `lift = "mask"` segmentation's rocks (of `found`'s masks):
    each its mask's pixels in its points' depth run on the depth map, grown by the
    cloud's edge band (`stereo.edge_band_px`) across no depth edge (`stereo.edge_step_m`)
    (`image_segmenter.mask_rock_box`; `pixels`: each cloud point's pixel index)."""
    boxes, sizes = [], []
    width = depth_m.shape[1]
    for rock in segmentation.rocks:
        mine = pixels[rock.point_indices]
        held = detection_at(found, mine // width, mine % width)
        detection = int(np.bincount(held[held >= 0]).argmax())  # all of one, by the lift
        depths = depth_m.reshape(-1)[mine]
        box = mask_rock_box(found, detection, depth_m, (depths.min(), depths.max()),
                            grow_px=stereo.edge_band_px, step_m=stereo.edge_step_m)
        if box is not None:
            boxes.append(box)
            sizes.append(rock.n_points)
    return np.array(boxes, dtype=float).reshape(-1, 4), np.array(sizes, dtype=float)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=9)
    parser.add_argument("--dust", type=float, nargs="+", default=[0.0, 0.03])
    parser.add_argument("--model", help="ONNX detector (default: the shipped one)")
    parser.add_argument("--compare", nargs="*", default=[],
                        help="other ONNX detectors scored on the same scenes")
    parser.add_argument("--config", help="site config merged over service.toml")
    args = parser.parse_args(argv)
    base = load_config(args.config)
    if args.model:
        base = _with_model(base, args.model)
    image_segmenter = create_segmenter(base, "image")
    masks = base.model_copy(update={"pipeline": base.pipeline.model_copy(update={
        "image": base.pipeline.image.model_copy(update={"lift": "mask"})})})
    mask_segmenter = create_segmenter(masks, "image")
    geometric = create_segmenter(base, "geometric")
    others = [create_segmenter(_with_model(base, path), "image") for path in args.compare]
    conditions: list[tuple[str, float | None]] = [("varied", None)]
    conditions += [("default", dust) for dust in args.dust]
    print(f"machine: {describe_machine()}; {args.scenes} scenes per condition, seed "
          f"{args.seed}; model {image_segmenter.model_info['name']} "
          f"({image_segmenter.model_info['sha256'][:12]}); IoU {IOU_MIN}")
    print("| scenes | dust | method | TP | FP | FN | precision | recall | one-to-one "
          "| detector CPU ms |")
    print("|" + "---|" * 10)
    for name, dust in conditions:
        detector, baseline, rocks = DetectionCounts(), DetectionCounts(), DetectionCounts()
        ones = {name: Score(0, 0, (), ()) for name in ("image", "mask", "geometric")}
        cpu_ms = []
        other_counts = [DetectionCounts() for _ in others]
        other_ones = [Score(0, 0, (), ()) for _ in others]
        other_ms: list[list[float]] = [[] for _ in others]
        for index in range(args.scenes):
            local, level = _station(base, name, args.seed, index, dust)
            frame, boulders, gravel = _pair(local, args.seed, index, level)
            counted, ignored = truth_boxes(frame.truth_ids, boulders)
            ignored = np.vstack([ignored, *truth_boxes(frame.truth_ids, gravel)])
            picture = frame.images[RECTIFIED_LEFT]
            started = time.process_time()
            found = image_segmenter.detector.detect(picture)
            cpu_ms.append((time.process_time() - started) * 1e3)
            detector.add(found.boxes, found.scores, counted, ignored)
            cloud = fuse(FrameSet(index, {SENSOR: frame}), {SENSOR: sim_pose(local, SENSOR)},
                         local)
            segmentation = geometric.segment(cloud)
            boxes, sizes = cluster_boxes(segmentation.labels, cloud.source[:, 1],
                                         picture.shape[1])
            baseline.add(boxes, sizes, counted, ignored)
            truth = set(boulders.tolist())
            ones["geometric"] += score(cloud.points_m, segmentation.labels, cloud.truth_ids,
                                       truth, MIN_VISIBLE_POINTS)
            ones["image"] += score(cloud.points_m, image_segmenter.segment(cloud).labels,
                                   cloud.truth_ids, truth, MIN_VISIBLE_POINTS)
            lifted = mask_segmenter.segment(cloud)
            ones["mask"] += score(cloud.points_m, lifted.labels, cloud.truth_ids, truth,
                                  MIN_VISIBLE_POINTS)
            boxes, sizes = rock_boxes(lifted, found, cloud.source[:, 1],
                                      cloud.views[SENSOR].depth_m, base.stereo)
            rocks.add(boxes, sizes, counted, ignored)
            for k, other in enumerate(others):
                started = time.process_time()
                found = other.detector.detect(picture)
                other_ms[k].append((time.process_time() - started) * 1e3)
                other_counts[k].add(found.boxes, found.scores, counted, ignored)
                other_ones[k] += score(cloud.points_m, other.segment(cloud).labels,
                                       cloud.truth_ids, truth, MIN_VISIBLE_POINTS)
        level_text = f"0-{ImageSpec().dust_max:.2f}" if dust is None else f"{dust:.2f}"
        rows = [("detector (image pipeline)", detector, ones["image"],
                 f"{statistics.median(cpu_ms):.1f}"),
                ("geometric clusters' boxes (baseline)", baseline, ones["geometric"], "")]
        rows += [(f"detector {other.model_info['name']} "
                  f"({other.model_info['sha256'][:12]})", counts, one,
                  f"{statistics.median(ms):.1f}")
                 for other, counts, one, ms in zip(others, other_counts, other_ones,
                                                    other_ms, strict=True)]
        for method, counts, one, ms in rows:
            print(f"| {name} | {level_text} | {method} | {counts.true_positives} "
                  f"| {counts.false_positives} | {counts.false_negatives} "
                  f"| {counts.precision * 100:.2f} % | {counts.recall * 100:.2f} % "
                  f"| {one.rate * 100:.1f} % ({one.correct}/{one.boulders}) | {ms} |",
                  flush=True)
        one = ones["mask"]
        print(f"| {name} | {level_text} | the same detections, `lift = \"mask\"`: its rocks' "
              f"pixels' boxes | {rocks.true_positives} | {rocks.false_positives} "
              f"| {rocks.false_negatives} | {rocks.precision * 100:.2f} % "
              f"| {rocks.recall * 100:.2f} % "
              f"| {one.rate * 100:.1f} % ({one.correct}/{one.boulders}) | |", flush=True)
    return 0


def _with_model(base: Config, path: str) -> Config:
    image = base.pipeline.image.model_copy(update={"model": path})
    return base.model_copy(update={"pipeline": base.pipeline.model_copy(
        update={"image": image})})


def _station(base: Config, name: str, seed: int, index: int, dust: float | None
             ) -> tuple[Config, float]:
    if name == "varied":
        return scene_station(base, ImageSpec(), seed, index)
    pair = SimSensorConfig(camera="stereo", rate_hz=15.0, **POSE)
    return base.model_copy(update={"sensors": {SENSOR: pair}}), float(dust or 0.0)


def _pair(local: Config, seed: int, index: int, dust: float):
    """The pair's frame with its depth (rectified truth), boulder and gravel ids."""
    world = SimWorld(local, seed=[seed, index])
    try:
        raw = world.render(SENSOR, sim_pose(local, SENSOR), seq=index, timestamp_s=0.0,
                           dust=dust)
        rocks = world.truth_rocks()
    finally:
        world.close()
    depth = StereoDepth(stereo_rig(local, SENSOR).calibration(SENSOR), local.stereo)
    frame, _ = depth.with_depth(raw)
    boulders = np.array([rock.id for rock in rocks if not rock.gravel], dtype=np.int32)
    gravel = np.array([rock.id for rock in rocks if rock.gravel], dtype=np.int32)
    return frame, boulders, gravel


if __name__ == "__main__":
    sys.exit(main())
