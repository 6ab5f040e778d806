"""BEV benchmark: the learned `bev` pipeline and the geometric one side by side.

Both segment the same fused clouds of scenes none of which was used in training (seed
pairs (--seed, i); `edge train bev` trains on (its seed, 0..) and holds back
(its seed, 1000000..)), drawn like the service's default scenes. Conditions: clean,
3 % dust, and one sensor ("left") turned by +-5 deg about the vertical through the
grate centre (Kern et al.'s rotation test as a mounting change the calibration knows);
`--misregistered` adds the same turn unknown to fusion (a 5 deg calibration fault);
"random stations": each scene on a station drawn from `[sim.layouts]` (grate kind,
bars, surround, camera heights, baseline, yaw, roll).
Printed per condition and pipeline: one-to-one rate, mean IoU of matched boulders, ED_XY,
MAE, e_norm and R^2 per axis (edge.learning.bev_eval), and the median milliseconds per
frame set (bev: projection, inference and mapping); then the resolution table: what the
pixel size alone costs (the truth's own masks at that size mapped back to the points:
the ceiling any model at that size can reach) and the projection and inference time of
the shipped network at that size.

    .venv/bin/python benchmarks/bench_bev.py --scenes 20 --seed 77
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import describe_machine  # noqa: E402

from edge.config import load_config  # noqa: E402
from edge.learning.bev_data import instance_map  # noqa: E402
from edge.learning.bev_eval import PaperMetrics  # noqa: E402
from edge.learning.scenes import EVALUATION, make_scene  # noqa: E402
from edge.model import Segmentation  # noqa: E402
from edge.perception import create_segmenter  # noqa: E402
from edge.perception.bev import grid_from_config, project  # noqa: E402
from edge.perception.centroids import rocks_v2  # noqa: E402

RESOLUTIONS_M = (0.01, 0.015, 0.02, 0.03)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=77)
    parser.add_argument("--config", help="site config merged over service.toml")
    parser.add_argument("--misregistered", action="store_true",
                        help="also the +-5 deg turn unknown to fusion")
    parser.add_argument("--resolution-scenes", type=int, default=5)
    args = parser.parse_args(argv)
    config = load_config(args.config)
    segmenters = {"geometric": create_segmenter(config, "geometric"),
                  "bev": create_segmenter(config, "bev")}
    stations = dataclasses.replace(EVALUATION, layout_share=1.0)
    conditions = [("clean", {}), ("dust 3 %", {"dust": 0.03}),
                  ("left +5 deg", {"rotate_sensor": ("left", 5.0)}),
                  ("left -5 deg", {"rotate_sensor": ("left", -5.0)}),
                  ("random stations", {"spec": stations})]
    if args.misregistered:
        conditions += [("left +5 deg, not calibrated",
                        {"rotate_sensor": ("left", 5.0), "misregister": True}),
                       ("left -5 deg, not calibrated",
                        {"rotate_sensor": ("left", -5.0), "misregister": True})]
    bev = segmenters["bev"]
    model_mb = Path(bev.model_path).stat().st_size / 1e6
    print(f"machine: {describe_machine()}; scenes per condition: {args.scenes}, seed pairs "
          f"({args.seed}, 0..{args.scenes - 1}); model {bev.card.name} "
          f"({bev.card.sha256[:12]}, {model_mb:.2f} MB, "
          f"{bev.card.input.metres_per_pixel} m/px); times: medians over the scenes")
    print()
    print("| condition | pipeline | one-to-one | mean IoU | ED_XY mm | MAE x / y / z mm "
          "| e_norm x / y / z % | R^2 x / y / z | ms per frame set |")
    print("|" + "---|" * 9)
    for label, options in conditions:
        metrics = {name: PaperMetrics() for name in segmenters}
        times: dict[str, list[dict[str, float]]] = {name: [] for name in segmenters}
        for index in range(args.scenes):
            settings = dict(options)
            spec = settings.pop("spec", EVALUATION)
            scene = make_scene(config, spec, args.seed, index, **settings)
            cloud = scene.cloud
            for name, segmenter in segmenters.items():
                segmentation = segmenter.segment(cloud)
                metrics[name].add(cloud.points_m, segmentation, cloud.truth_ids,
                                  scene.boulder_ids)
                times[name].append(segmentation.timing_ms)
        for name in segmenters:
            print(_row(label, name, metrics[name].summary(), times[name]))
        sys.stdout.flush()
    print()
    _resolution_table(config, bev, args)
    return 0


def _row(label: str, name: str, s: dict[str, float], times: list[dict[str, float]]) -> str:
    def get(key: str, scale: float = 1.0, digits: int = 1) -> str:
        return f"{s[key] * scale:.{digits}f}" if key in s else "-"

    if name == "bev":
        parts = {stage: statistics.median(t[stage] for t in times)
                 for stage in ("bev_projection", "inference", "mapping", "total")}
        timing = (f"{parts['total']:.1f} (projection {parts['bev_projection']:.1f}, "
                  f"inference {parts['inference']:.1f}, mapping {parts['mapping']:.1f})")
    else:
        timing = f"{statistics.median(t['total'] for t in times):.1f}"
    return (f"| {label} | {name} | {s['one_to_one'] * 100:.1f} % "
            f"({int(s['matched'])}/{int(s['boulders'])}) | {get('mean_iou', 1, 3)} "
            f"| {get('ed_xy_m', 1e3)} "
            f"| {get('mae_x_m', 1e3)} / {get('mae_y_m', 1e3)} / {get('mae_z_m', 1e3)} "
            f"| {get('e_norm_x_pct')} / {get('e_norm_y_pct')} / {get('e_norm_z_pct')} "
            f"| {get('r2_x', 1, 4)} / {get('r2_y', 1, 4)} / {get('r2_z', 1, 3)} | {timing} |")


def _resolution_table(config, bev, args: argparse.Namespace) -> None:
    print(f"Resolution (ceiling: the truth's own masks at that pixel size, each pixel the "
          f"id most of its points carry, mapped back to the points, V2 centroids; "
          f"{args.resolution_scenes} clean scenes; "
          f"timing: projection and the shipped network's inference at that image size)")
    print()
    print("| m per pixel | image px | ceiling one-to-one | ceiling mean IoU | ceiling ED_XY mm "
          "| projection ms | inference ms |")
    print("|" + "---|" * 7)
    scenes = [make_scene(config, EVALUATION, args.seed, i) for i in range(args.resolution_scenes)]
    session, name = bev._session, bev._session.get_inputs()[0].name
    multiple = bev.card.input.multiple
    for resolution in RESOLUTIONS_M:
        grid = grid_from_config(config, resolution)
        rows, cols = grid.shape
        metrics = PaperMetrics()
        projection_ms, inference_ms = [], []
        for scene in scenes:
            cloud = scene.cloud
            started = time.perf_counter()
            image = project(cloud.points_m, grid, intensity=cloud.intensity)
            projection_ms.append((time.perf_counter() - started) * 1e3)
            instances = instance_map(image.pixel_of_point, cloud.truth_ids, (rows, cols))
            labels = np.full(len(cloud.points_m), -1, dtype=np.int32)
            inside = image.pixel_of_point >= 0
            labels[inside] = instances.reshape(-1)[image.pixel_of_point[inside]]
            rocks = rocks_v2(cloud.points_m, labels, neighbors=16, std_ratio=1.0,
                             max_points=1500)
            metrics.add(cloud.points_m, Segmentation(labels, rocks), cloud.truth_ids,
                        scene.boulder_ids)
            padded = np.zeros((1, 3, rows + (-rows % multiple), cols + (-cols % multiple)),
                              dtype=np.float32)
            padded[0, :, :rows, :cols] = image.image
            started = time.perf_counter()
            session.run(None, {name: padded})
            inference_ms.append((time.perf_counter() - started) * 1e3)
        s = metrics.summary()
        print(f"| {resolution} | {rows} x {cols} | {s['one_to_one'] * 100:.1f} % "
              f"| {s.get('mean_iou', float('nan')):.3f} "
              f"| {s.get('ed_xy_m', float('nan')) * 1e3:.1f} "
              f"| {statistics.median(projection_ms):.1f} "
              f"| {statistics.median(inference_ms):.1f} |")


if __name__ == "__main__":
    sys.exit(main())
