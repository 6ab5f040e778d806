"""Perception benchmark: the geometric pipeline against the Open3D-only baseline, on the
service's frame path and on file clouds, over the varied simulator.

Scenes come from the simulator with `benchmarks/varied-sim.toml` by default (every
rock shape family, sizes, brightness, piles of 1-20 boulders; see docs/simulator.md),
clean and with dust. Per scene both paths see the same frames:

- frame path (the service's): `fuse` of the two organized frames (calibration
  transforms, per-sensor crop, image normals, `pixel_stride`), then the segmenter;
- file path (`edge detect` on a PLY): every valid return of both frames in the world
  frame, as `edge simulate` writes it (about 600 000 points), through `prepare_points`
  (crop) and the segmenter; the Open3D-only baseline (voxel, statistical outlier
  removal, DBSCAN) gets the same cropped cloud.

Printed per condition: boulders clustered one-to-one (edge.perception.scoring), XY
centroid error mean / median, milliseconds (median over the scenes of the fastest of
--repeat runs: the machine is shared; for the frame path also the median process
time of fusion plus segmentation, which load does not stretch) and, for the file
path, the ratio of our time (crop + segmentation) to the baseline's (crop +
baseline); then one-to-one per rock
shape family, and the misses of each path by kind (edge.perception.scoring: merge,
split, partial, none) per rock shape family.

    .venv/bin/python benchmarks/bench_perception.py --scenes 20 --seed 1
"""

from __future__ import annotations

import argparse
import hashlib
import os
import pickle
import statistics
import sys
import time
from collections import defaultdict
from dataclasses import fields
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import describe_machine  # noqa: E402

from drivers.sim import SimWorld  # noqa: E402
from edge.commands.simulate import fuse_truth, scene_config, sim_poses  # noqa: E402
from edge.config import load_config  # noqa: E402
from edge.learning.sample_sets import SIMULATOR_PACKAGE, source_digest  # noqa: E402
from edge.model import Frame, FrameSet  # noqa: E402
from edge.perception import create_segmenter  # noqa: E402
from edge.perception.baseline import Open3DBaseline  # noqa: E402
from edge.perception.fusion import fuse, prepare_points  # noqa: E402
from edge.perception.scoring import MISS_KINDS, Score, score, visible_boulders  # noqa: E402

MIN_VISIBLE_POINTS = 300  # a boulder with fewer points in the scored cloud is not counted
DEFAULT_CONFIG = Path(__file__).with_name("varied-sim.toml")
PATHS = ("frame", "file")
PIPELINES = ("geometric", "baseline")
#: (upper bound above the bars in metres, label) of the camera height bands
HEIGHT_BANDS = ((3.3, "2.5-3.3 m"), (4.2, "3.3-4.2 m"), (np.inf, "4.2-5 m"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--dust", type=float, nargs="+", default=[0.0, 0.03])
    parser.add_argument("--repeat", type=int, default=3,
                        help="runs per scene and stage; the fastest counts (the machine is shared)")
    parser.add_argument("--config", default=str(DEFAULT_CONFIG),
                        help="site config merged over service.toml (default: %(default)s)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the Open3D baseline (accuracy runs)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="keep each scene's rendered frames and truth here and reuse "
                             "them (a rerun of the same seed skips the simulator)")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    ours = create_segmenter(config)
    baseline = Open3DBaseline(config)
    rows = []
    for dust in args.dust:
        scores: dict[tuple[str, str], Score] = defaultdict(lambda: Score(0, 0, (), ()))
        groups: dict[tuple[str, ...], Score] = defaultdict(lambda: Score(0, 0, (), ()))
        times: dict[str, list[float]] = defaultdict(list)
        points: dict[str, list[int]] = defaultdict(list)
        for index in range(args.scenes):
            scene = scene_config(config, args.seed, index)  # the drawn station, [sim.layouts]
            transforms = sim_poses(scene)
            frames, truth = _scene(scene, args.seed, index, dust, transforms, args.cache)
            family_of = {rock: shape for rock, (shape, gravel) in truth.items() if not gravel}
            boulders = set(family_of)
            variant = _variant(scene, family_of)
            # the service's path
            cloud, elapsed = _fastest(partial(fuse, FrameSet(index, frames), transforms, scene),
                                      args.repeat, times["frame fusion cpu"])
            times["frame fusion"].append(elapsed)
            segmentation, elapsed = _fastest(partial(ours.segment, cloud), args.repeat,
                                             times["frame geometric cpu"])
            times["frame geometric"].append(elapsed)
            points["frame"].append(len(cloud.points_m))
            _add(scores, groups, ("frame", "geometric"), cloud.points_m, segmentation.labels,
                 cloud.truth_ids, boulders, variant)
            # a file cloud
            file_points, file_truth = fuse_truth(frames, transforms)
            points["file input"].append(len(file_points))
            runs = [("geometric", ours)] + ([] if args.no_baseline else [("baseline", baseline)])
            for name, segmenter in runs:
                (prepared, segmentation), elapsed = _fastest(
                    partial(_file_path, segmenter, file_points, scene), args.repeat)
                times[f"file {name}"].append(elapsed)
                _add(scores, groups, ("file", name), prepared.points_m, segmentation.labels,
                     file_truth[prepared.source[:, 1]], boulders, variant)
            points["file"].append(len(prepared.points_m))
        rows.append((dust, dict(scores), dict(groups), dict(times), dict(points)))
    _print(rows, args)
    return 0


def _scene(scene, seed: int, index: int, dust: float, transforms: dict,
           cache: Path | None) -> tuple[dict, dict[int, tuple[str, bool]]]:
    """Scene `index`'s frames per sensor and its rocks' (shape family, gravel) by id,
    from the simulator or from `cache` (pickles this benchmark wrote: trusted input),
    named after everything they depend on: the sections of the scene's config the
    simulator reads (`[sim]`, `[sensors]`, `[site]`), the simulator's source, the
    sensors' poses and the `Frame` fields, so another station, a changed simulator or a
    changed `Frame` simulates anew instead of reading a
    stale or unreadable pickle, while a segmenter or fusion setting changed between two
    runs reuses the frames. Two runs rendering the same scene at once each write their
    own file and rename it into place."""
    path = None
    if cache is not None:
        rendered_from = {section: scene.model_dump(mode="json")[section]
                         for section in ("sim", "sensors", "site")}
        depends = (rendered_from, source_digest(SIMULATOR_PACKAGE),
                   [f.name for f in fields(Frame)],
                   {name: np.asarray(t).round(9).tolist() for name, t in transforms.items()},
                   seed, index, dust)
        key = hashlib.sha256(repr(depends).encode()).hexdigest()[:16]
        path = cache / f"{seed}_{index}_{dust:.2f}_{key}.pkl"
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    world = SimWorld(scene, seed=(seed, index))
    truth = {rock.id: (rock.shape, rock.gravel) for rock in world.truth_rocks()}
    frames = {name: world.render(name, transform, seq=index, timestamp_s=0.0, dust=dust)
              for name, transform in transforms.items()}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".{os.getpid()}.part")
        partial.write_bytes(pickle.dumps((frames, truth)))
        partial.replace(path)  # atomic: a run beside this one never reads half a pickle
    return frames, truth


def _file_path(segmenter, points: np.ndarray, config):
    prepared = prepare_points(points, config)
    return prepared, segmenter.segment(prepared)


def _variant(scene, family_of: dict[int, str]) -> dict[tuple[str, str], set[int]]:
    """The site variant groups a scene's boulders fall in: its grate kind, what lies
    around and below the grate, its cameras' mean height above the bars, and each
    boulder's shape family."""
    grate = scene.site.grate
    heights = [sensor.position_m[2] - grate.top_z for sensor in scene.sensors.values()
               if sensor.driver == "sim"]
    height = float(np.mean(heights))
    band = next(label for top, label in HEIGHT_BANDS if height < top)
    everyone = set(family_of)
    groups = {("grate", grate.kind): everyone, ("surround", scene.sim.site.surround): everyone,
              ("camera height", band): everyone}
    for family in set(family_of.values()):
        groups[("rock shape", family)] = {rock for rock, name in family_of.items()
                                          if name == family}
    return groups


def _add(scores: dict, groups: dict, key: tuple[str, str], points: np.ndarray,
         labels: np.ndarray, truth_ids: np.ndarray, boulders: set[int],
         variant: dict[tuple[str, str], set[int]]) -> None:
    result = score(points, labels, truth_ids, boulders, MIN_VISIBLE_POINTS)
    scores[key] = scores[key] + result
    counted = visible_boulders(truth_ids, boulders, MIN_VISIBLE_POINTS)
    for group, ids in variant.items():  # a merge across two groups fails in both
        groups[(*key, *group)] = groups[(*key, *group)] + result.among(ids & counted)


def _fastest(run, repeat: int, cpu: list[float] | None = None):
    """(result, milliseconds of the fastest of `repeat` runs); with `cpu`, the process
    time of the fastest in CPU terms is appended to it (a loaded machine stretches the
    wall time, not the CPU time a run needs)."""
    best, best_cpu = float("inf"), float("inf")
    for _ in range(max(repeat, 1)):
        started, started_cpu = time.perf_counter(), time.process_time()
        result = run()
        best = min(best, (time.perf_counter() - started) * 1e3)
        best_cpu = min(best_cpu, (time.process_time() - started_cpu) * 1e3)
    if cpu is not None:
        cpu.append(best_cpu)
    return result, best


def _print(rows: list, args: argparse.Namespace) -> None:
    print(f"machine: {describe_machine()}; config {args.config}, seed {args.seed}, "
          f"{args.scenes} scenes per condition; times: median over scenes of the fastest "
          f"of {args.repeat} runs")
    print("| dust | path | pipeline | one-to-one | XY err mean / median (mm) "
          "| median ms | ratio to baseline |")
    print("|" + "---|" * 7)
    for dust, scores, _, times, points in rows:
        base = (statistics.median(times["file baseline"]) if "file baseline" in times
                else float("nan"))
        for path, name in ((p, n) for p in PATHS for n in PIPELINES):
            if (path, name) not in scores:
                continue
            s = scores[(path, name)]
            xy = np.array(s.xy_errors_m) * 1e3
            if path == "frame":
                fusion = statistics.median(times["frame fusion"])
                seg = statistics.median(times["frame geometric"])
                cpu = statistics.median(np.add(times["frame fusion cpu"],
                                               times["frame geometric cpu"]))
                ms = (f"{seg:.1f} seg + {fusion:.1f} fusion = {seg + fusion:.1f} "
                      f"(CPU {cpu:.1f})")
                ratio = ""
            else:
                ms_value = statistics.median(times[f"file {name}"])
                ms, ratio = f"{ms_value:.1f} crop + seg", f"{ms_value / base:.2f}"
            print(f"| {dust:.2f} | {path} | {name} | {s.rate * 100:.1f}% ({s.correct}/"
                  f"{s.boulders}) | {_mean(xy):.1f} / {_median(xy):.1f} | {ms} | {ratio} |")
        print(f"|  | points | median: frame path {statistics.median(points['frame']):.0f} "
              f"fused; file {statistics.median(points['file input']):.0f} in, "
              f"{statistics.median(points['file']):.0f} cropped | | | | |")
    print()
    print("one-to-one per site variant (geometric):")
    print("| variant | " + " | ".join(f"{path} dust {dust:.2f}" for dust, *_ in rows
                                      for path in PATHS) + " |")
    print("|" + "---|" * (1 + 2 * len(rows)))
    names = sorted({key[2:] for _, _, groups, _, _ in rows for key in groups})
    for group in names:
        cells = []
        for _, _, groups, _, _ in rows:
            for path in PATHS:
                s = groups.get((path, "geometric", *group))
                cells.append(f"{s.rate * 100:.1f}% ({s.correct}/{s.boulders})" if s else "-")
        print(f"| {group[0]}: {group[1]} | " + " | ".join(cells) + " |")
    print()
    print("misses by kind per rock shape family (geometric; " + ", ".join(MISS_KINDS) + "):")
    print("| rock shape | " + " | ".join(f"{path} dust {dust:.2f}" for dust, *_ in rows
                                         for path in PATHS) + " |")
    print("|" + "---|" * (1 + 2 * len(rows)))
    for group in (name for name in names if name[0] == "rock shape"):
        cells = []
        for _, _, groups, _, _ in rows:
            for path in PATHS:
                s = groups.get((path, "geometric", *group))
                kinds = [kind for _, kind in s.misses] if s else []
                cells.append(" / ".join(str(kinds.count(kind)) for kind in MISS_KINDS))
        print(f"| {group[1]} | " + " | ".join(cells) + " |")


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _median(values: np.ndarray) -> float:
    return float(np.median(values)) if len(values) else float("nan")


if __name__ == "__main__":
    sys.exit(main())
