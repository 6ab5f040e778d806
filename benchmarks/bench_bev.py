"""BEV benchmark: the learned `bev` pipeline and the geometric one side by side.

Both segment the same fused clouds of scenes none of which was used in training (seed
pairs (--seed, i); `edge train bev` trains on (its seed, 0..) and holds back
(its seed, 1000000..)), drawn like the service's default scenes. Conditions: clean,
3 % dust, and one sensor ("left") turned by +-5 deg about the vertical through the
grate centre (the rotation test of Kern et al. 2024 as a mounting change the calibration knows);
`--misregistered` adds the same turn unknown to fusion (a 5 deg calibration fault);
"random stations": each scene on a station drawn from `[sim.layouts]` (grate kind,
bars, surround, camera heights, baseline, yaw, roll), left out when the config's
`[sim.layouts] vary` draws one for every scene anyway (benchmarks/varied-sim.toml).
Printed per condition and pipeline: one-to-one rate, mean IoU of matched boulders on the
points and on the BEV pixels, Kern et al.'s mean IoU (rock and background pixels),
ED_XY, MAE, e_norm and R^2 per axis (edge.learning.bev_eval), the median CPU time
(process time, all threads) and wall milliseconds per frame set (bev: projection,
inference and mapping); on clean scenes also the bev pipeline with Kern et al.'s V1
and V2 centroids (where not configured) and with every point its pixel's instance (no
3-D refinement below the top layer or along the masks' edges, no isolated points left
out);
`--candidate MODEL.onnx[,KEY=VALUE...]` adds another model (its card beside it), with
those `[pipeline.bev]` keys changed, as a bev row of every condition on the same clouds
(to choose between models or decode settings side by side); then the
resolution table: what the pixel size alone costs (the truth's own masks at that size
mapped back to the points, with and without the 3-D refinement: the ceiling any model at
that size can reach) and the projection and inference time of the shipped network at
that size. `--timing-scenes N` adds the time table: N clean scenes segmented
`--timing-passes` times after a warm pass, the geometric pipeline and the bev one (with
`--threads` onnxruntime threads, default the config's) interleaved scene by scene on
the same clouds; the medians over all those frame sets of the wall time per stage
(bev: projection, inference, mapping: the target's frame set) and of the process time.
`--scenes 0 --resolution-scenes 0` leaves the accuracy tables out, so that nothing else
has run in the process when it is timed (one process per thread count: an onnxruntime
pool left spinning after a run counts in the next session's time).

    .venv/bin/python benchmarks/bench_bev.py --scenes 20 --seed 77
    .venv/bin/python benchmarks/bench_bev.py --scenes 0 --resolution-scenes 0 \
        --timing-scenes 6 --timing-passes 8 --seed 78 --threads 1
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from pydantic import ValidationError

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import describe_machine  # noqa: E402

from edge.config import BevConfig, ConfigError, load_config  # noqa: E402
from edge.learning.bev_data import instance_map  # noqa: E402
from edge.learning.bev_eval import PaperMetrics  # noqa: E402
from edge.learning.scenes import EVALUATION, make_scene  # noqa: E402
from edge.model import Segmentation  # noqa: E402
from edge.perception import create_segmenter  # noqa: E402
from edge.perception.bev import grid_from_config, project  # noqa: E402

RESOLUTIONS_M = (0.01, 0.015, 0.02, 0.03)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=77)
    parser.add_argument("--config", help="site config merged over service.toml")
    parser.add_argument("--misregistered", action="store_true",
                        help="also the +-5 deg turn unknown to fusion")
    parser.add_argument("--resolution-scenes", type=int, default=5,
                        help="scenes of the resolution table (0: no table)")
    parser.add_argument("--condition", action="append", default=None,
                        help="run only this condition (repeatable; e.g. clean)")
    parser.add_argument("--candidate", action="append", default=[],
                        metavar="MODEL.onnx[,KEY=VALUE...]",
                        help="also this model, with these [pipeline.bev] keys changed, "
                             "beside the configured one (repeatable)")
    parser.add_argument("--timing-scenes", type=int, default=0,
                        help="clean scenes of the time table (0: no table)")
    parser.add_argument("--timing-passes", type=int, default=8,
                        help="timed passes over them after a warm one")
    parser.add_argument("--threads", type=int, default=None,
                        help="onnxruntime threads of the timed bev pipeline "
                             "(default: [pipeline.bev] threads)")
    args = parser.parse_args(argv)
    if min(args.scenes, args.resolution_scenes, args.timing_scenes) < 0:
        parser.error("--scenes, --resolution-scenes and --timing-scenes must be >= 0")
    if args.timing_passes < 1 or not 1 <= (args.threads or 1) <= 64:
        parser.error("--timing-passes must be >= 1 and --threads 1..64")
    config = load_config(args.config)
    segmenters = {"geometric": create_segmenter(config, "geometric"),
                  "bev": create_segmenter(config, "bev")}
    try:
        segmenters.update(_candidates(config, args.candidate))
    except (ConfigError, ValueError) as exc:
        parser.error(str(exc))
    variants = {f"bev, {way.upper()} centroids": create_segmenter(
        _bev_config(config, centroids=way), "bev")
        for way in ("v1", "v2") if way != config.pipeline.bev.centroids}
    variants["bev, pixel labels only"] = create_segmenter(
        _bev_config(config, refine_depth_m=0.0, refine_edges=False, min_neighbours=0), "bev")
    stations = dataclasses.replace(EVALUATION, layout_share=1.0)
    conditions = [("clean", {}), ("dust 3 %", {"dust": 0.03}),
                  ("left +5 deg", {"rotate_sensor": ("left", 5.0)}),
                  ("left -5 deg", {"rotate_sensor": ("left", -5.0)})]
    if not config.sim.layouts.vary:  # else every scene is on a drawn station already
        conditions.append(("random stations", {"spec": stations}))
    if args.misregistered:
        conditions += [("left +5 deg, not calibrated",
                        {"rotate_sensor": ("left", 5.0), "misregister": True}),
                       ("left -5 deg, not calibrated",
                        {"rotate_sensor": ("left", -5.0), "misregister": True})]
    if args.condition:
        unknown = set(args.condition) - {label for label, _ in conditions}
        if unknown:
            parser.error(f"unknown condition {sorted(unknown)[0]!r}")
        conditions = [c for c in conditions if c[0] in args.condition]
    bev = segmenters["bev"]
    model_mb = Path(bev.model_path).stat().st_size / 1e6
    print(f"machine: {describe_machine()}; scenes per condition: {args.scenes}, seed pairs "
          f"({args.seed}, 0..{args.scenes - 1}); model {bev.card.name} "
          f"({bev.card.sha256[:12]}, {model_mb:.2f} MB, "
          f"{bev.card.input.metres_per_pixel} m/px); times: medians over the scenes")
    print()
    if args.scenes > 0:
        print("| condition | pipeline | one-to-one | mean IoU points | mean IoU BEV px "
              "| Kern et al. mIoU | ED_XY mm | MAE x / y / z mm | e_norm x / y / z % "
              "| R^2 x / y / z | CPU ms | wall ms per frame set |")
        print("|" + "---|" * 12)
    for label, options in conditions if args.scenes > 0 else []:
        chosen = {**segmenters, **variants} if label == "clean" else segmenters
        metrics = {name: PaperMetrics() for name in chosen}
        times: dict[str, list[dict[str, float]]] = {name: [] for name in chosen}
        for index in range(args.scenes):
            settings = dict(options)
            spec = settings.pop("spec", EVALUATION)
            scene = make_scene(config, spec, args.seed, index, **settings)
            cloud = scene.cloud
            pixels = (project(cloud.points_m, bev.grid).pixel_of_point,
                      bev.grid.shape[0] * bev.grid.shape[1])
            for name, segmenter in chosen.items():
                cpu = time.process_time()
                segmentation = segmenter.segment(cloud)
                cpu_ms = (time.process_time() - cpu) * 1e3
                metrics[name].add(cloud.points_m, segmentation, cloud.truth_ids,
                                  scene.boulder_ids, pixels=pixels)
                times[name].append({**segmentation.timing_ms, "cpu": cpu_ms})
        for name in chosen:
            print(_row(label, name, metrics[name].summary(), times[name]))
        sys.stdout.flush()
    print()
    if args.resolution_scenes > 0:
        _resolution_table(config, bev, args)
    if args.timing_scenes > 0:
        threads = args.threads or config.pipeline.bev.threads
        timed = bev if threads == config.pipeline.bev.threads else create_segmenter(
            _bev_config(config, threads=threads), "bev")
        _time_table(config, segmenters["geometric"], timed, threads, args)
    return 0


def _candidates(config, specs: list[str]) -> dict:
    """Row name -> bev segmenter per `--candidate MODEL.onnx[,KEY=VALUE...]`: the model
    with those `[pipeline.bev]` keys changed (validated like the config file's)."""
    out = {}
    for spec in specs:
        path, *pairs = spec.split(",")
        update: dict[str, object] = {"model": path}
        for pair in pairs:
            key, sep, value = pair.partition("=")
            if not sep:
                raise ValueError(f"--candidate {spec!r}: want KEY=VALUE, got {pair!r}")
            update[key.strip()] = _toml_value(value.strip())
        try:
            bev = BevConfig.model_validate({**config.pipeline.bev.model_dump(), **update})
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(part) for part in first["loc"])
            raise ValueError(f"--candidate {spec!r}: {where}: {first['msg']}") from None
        segmenter = create_segmenter(config.model_copy(update={
            "pipeline": config.pipeline.model_copy(update={"bev": bev})}), "bev")
        changed = "".join(f", {pair.strip()}" for pair in pairs)
        out[f"bev {segmenter.card.sha256[:12]}{changed}"] = segmenter
    return out


def _toml_value(text: str) -> object:
    """A TOML value written on the command line; a bare word is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _bev_config(config, **update):
    """`config` with `[pipeline.bev]` keys replaced."""
    bev = config.pipeline.bev.model_copy(update=update)
    return config.model_copy(update={"pipeline": config.pipeline.model_copy(
        update={"bev": bev})})


def _row(label: str, name: str, s: dict[str, float], times: list[dict[str, float]]) -> str:
    def get(key: str, scale: float = 1.0, digits: int = 1) -> str:
        return f"{s[key] * scale:.{digits}f}" if key in s else "-"

    cpu = statistics.median(t["cpu"] for t in times)
    if name.startswith("bev"):
        parts = {stage: statistics.median(t[stage] for t in times)
                 for stage in ("bev_projection", "inference", "mapping", "total")}
        timing = (f"{parts['total']:.1f} (projection {parts['bev_projection']:.1f}, "
                  f"inference {parts['inference']:.1f}, mapping {parts['mapping']:.1f})")
    else:
        timing = f"{statistics.median(t['total'] for t in times):.1f}"
    return (f"| {label} | {name} | {s['one_to_one'] * 100:.1f} % "
            f"({int(s['matched'])}/{int(s['boulders'])}) | {get('mean_iou', 1, 3)} "
            f"| {get('mask_iou_px', 1, 3)} | {get('paper_miou', 1, 3)} "
            f"| {get('ed_xy_m', 1e3)} "
            f"| {get('mae_x_m', 1e3)} / {get('mae_y_m', 1e3)} / {get('mae_z_m', 1e3)} "
            f"| {get('e_norm_x_pct')} / {get('e_norm_y_pct')} / {get('e_norm_z_pct')} "
            f"| {get('r2_x', 1, 4)} / {get('r2_y', 1, 4)} / {get('r2_z', 1, 3)} "
            f"| {cpu:.1f} | {timing} |")


def _time_table(config, geometric, bev, threads: int, args: argparse.Namespace) -> None:
    """Wall and process time per frame set of both pipelines on the same clean clouds,
    interleaved scene by scene (a change in the machine's speed meets both), medians
    over `--timing-passes` passes after a warm one (which compiles and fills caches)."""
    clouds = [make_scene(config, EVALUATION, args.seed, i).cloud
              for i in range(args.timing_scenes)]
    sizes = sorted(len(cloud.points_m) for cloud in clouds)
    pipelines = {"geometric": geometric, "bev": bev}
    times: dict[str, list[dict[str, float]]] = {name: [] for name in pipelines}
    load_before = os.getloadavg()
    for timed in [False] + [True] * args.timing_passes:
        for cloud in clouds:
            for name, segmenter in pipelines.items():
                cpu, started = time.process_time(), time.perf_counter()
                segmentation = segmenter.segment(cloud)
                wall_ms = (time.perf_counter() - started) * 1e3
                if timed:
                    times[name].append({**segmentation.timing_ms, "wall": wall_ms,
                                        "cpu": (time.process_time() - cpu) * 1e3})
    load = " before, ".join(" ".join(f"{v:.1f}" for v in loads)
                            for loads in (load_before, os.getloadavg()))
    print(f"Time per frame set: {len(clouds)} clean scenes of seed {args.seed} "
          f"({sizes[0]}-{sizes[-1]} points), {args.timing_passes} passes after a warm one "
          f"({len(times['bev'])} frame sets per pipeline), the two interleaved scene by "
          f"scene; bev with {threads} onnxruntime thread(s), geometric with "
          f"{config.pipeline.geometric.threads}; load average {load} after; medians, ms")
    print()
    print("| pipeline | wall per frame set | projection | inference | mapping "
          "| wall p90 | CPU (process time) |")
    print("|" + "---|" * 7)
    for name, rows in times.items():
        def median(key: str, rows: list[dict[str, float]] = rows) -> str:
            return f"{statistics.median(t[key] for t in rows):.1f}" if key in rows[0] else "-"

        wall = sorted(t["wall"] for t in rows)
        print(f"| {name} | {median('wall')} | {median('bev_projection')} "
              f"| {median('inference')} | {median('mapping')} "
              f"| {wall[min(len(wall) - 1, int(0.9 * len(wall)))]:.1f} | {median('cpu')} |")
    print()


def _resolution_table(config, bev, args: argparse.Namespace) -> None:
    print(f"Resolution (ceiling: the truth's own masks at that pixel size, each pixel the "
          f"id most of its points carry, mapped back to the points with the 3-D refinement "
          f"as configured (in brackets: without), centroids as configured; "
          f"{args.resolution_scenes} clean scenes; "
          f"timing: projection and the shipped network's inference at that image size)")
    print()
    print("| m per pixel | image px | ceiling one-to-one | ceiling mean IoU points "
          "(pixel labels only) | ceiling ED_XY mm | projection ms | inference ms |")
    print("|" + "---|" * 7)
    scenes = [make_scene(config, EVALUATION, args.seed, i) for i in range(args.resolution_scenes)]
    session, name = bev._session, bev._session.get_inputs()[0].name
    multiple = bev.card.input.multiple
    for resolution in RESOLUTIONS_M:
        grid = grid_from_config(config, resolution)
        rows, cols = grid.shape
        metrics, plain = PaperMetrics(), PaperMetrics()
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
            for scores, refined in (
                    (plain, labels.copy()),
                    (metrics, bev.points_labels(cloud.points_m, instances, image.pixel_of_point,
                                                image.top_point).copy())):
                rocks = bev.rocks(cloud.points_m, refined)
                scores.add(cloud.points_m, Segmentation(refined, rocks), cloud.truth_ids,
                           scene.boulder_ids)
            padded = np.zeros((1, 3, rows + (-rows % multiple), cols + (-cols % multiple)),
                              dtype=np.float32)
            padded[0, :, :rows, :cols] = image.image
            started = time.perf_counter()
            session.run(None, {name: padded})
            inference_ms.append((time.perf_counter() - started) * 1e3)
        s, p = metrics.summary(), plain.summary()
        print(f"| {resolution} | {rows} x {cols} | {s['one_to_one'] * 100:.1f} % "
              f"| {s.get('mean_iou', float('nan')):.3f} "
              f"({p.get('mean_iou', float('nan')):.3f}) "
              f"| {s.get('ed_xy_m', float('nan')) * 1e3:.1f} "
              f"| {statistics.median(projection_ms):.1f} "
              f"| {statistics.median(inference_ms):.1f} |")


if __name__ == "__main__":
    sys.exit(main())
