"""Perception benchmark: the geometric pipeline against the Open3D-only baseline.

Scenes come from the simulator (two blaze-101 sensors of service.toml, piles
with overlap), clean and with dust; both segmenters run in this process on the
same fused clouds. Printed per condition: boulders clustered one-to-one (the
Lampinen & Mattila 2021 criterion, see edge.perception.scoring), XY centroid error mean/median and
MAE per axis (Kern et al. 2024), milliseconds per fused frame set (median over the
scenes of the fastest of --repeat runs, since the machine may be shared), and
the ratio of our segmentation time to the baseline's.

    .venv/bin/python benchmarks/bench_perception.py --scenes 20 --seed 1
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import describe_machine  # noqa: E402

from drivers.sim import SimWorld  # noqa: E402
from edge.config import load_config  # noqa: E402
from edge.model import FrameSet  # noqa: E402
from edge.perception import create_segmenter  # noqa: E402
from edge.perception.baseline import Open3DBaseline  # noqa: E402
from edge.perception.fusion import fuse  # noqa: E402
from edge.perception.scoring import Score, score  # noqa: E402
from edge.poses import sensor_transforms  # noqa: E402

MIN_VISIBLE_POINTS = 300  # a boulder with fewer fused points is not counted


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--dust", type=float, nargs="+", default=[0.0, 0.03])
    parser.add_argument("--repeat", type=int, default=3,
                        help="runs per scene and stage; the fastest counts (the machine is shared)")
    parser.add_argument("--config", help="site config merged over service.toml")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    transforms = sensor_transforms(config)
    ours = create_segmenter(config)
    baseline = Open3DBaseline(config)
    rows = []
    for dust in args.dust:
        scores = {"ours": Score(0, 0, (), ()), "baseline": Score(0, 0, (), ())}
        times: dict[str, list[float]] = {"fusion": [], "ours": [], "baseline": []}
        points = []
        for index in range(args.scenes):
            world = SimWorld(config, seed=(args.seed, index))
            boulders = {rock.id for rock in world.truth_rocks() if not rock.gravel}
            frames = {name: world.render(name, transform, seq=index, timestamp_s=0.0,
                                         dust=dust)
                      for name, transform in transforms.items()}
            raw = sum(int(np.isfinite(f.xyz_m[..., 2]).sum()) for f in frames.values())
            frame_set = FrameSet(index, frames)
            cloud, elapsed = _fastest(partial(fuse, frame_set, transforms, config), args.repeat)
            times["fusion"].append(elapsed)
            points.append((raw, len(cloud.points_m)))
            for name, segmenter in (("ours", ours), ("baseline", baseline)):
                segmentation, elapsed = _fastest(partial(segmenter.segment, cloud), args.repeat)
                times[name].append(elapsed)
                scores[name] = scores[name] + score(cloud.points_m, segmentation.labels,
                                                    cloud.truth_ids, boulders,
                                                    MIN_VISIBLE_POINTS)
        rows.append((dust, scores, times, points))
    _print(rows, args)
    return 0


def _fastest(run, repeat: int):
    """(result, milliseconds of the fastest of `repeat` runs)."""
    best = float("inf")
    for _ in range(max(repeat, 1)):
        started = time.perf_counter()
        result = run()
        best = min(best, (time.perf_counter() - started) * 1e3)
    return result, best


def _print(rows: list, args: argparse.Namespace) -> None:
    print(f"machine: {describe_machine()}, scenes per condition: "
          f"{args.scenes}, seed {args.seed}, times: median over scenes of the fastest of "
          f"{args.repeat} runs")
    header = ("| dust | pipeline | one-to-one | XY err mean / median (mm) | MAE x / y / z (mm) "
              "| median ms per frame set | ratio to baseline |")
    print(header)
    print("|" + "---|" * 7)
    for dust, scores, times, points in rows:
        fusion = statistics.median(times["fusion"])
        base = statistics.median(times["baseline"])
        for name in ("ours", "baseline"):
            s = scores[name]
            xy = np.array(s.xy_errors_m) * 1e3
            mae = (np.mean(np.array(s.axis_errors_m), axis=0) * 1e3 if s.axis_errors_m
                   else [np.nan] * 3)
            seg = statistics.median(times[name])
            ratio = f"{seg / base:.2f}" if name == "ours" else "1.00"
            label = "geometric" if name == "ours" else "open3d baseline"
            print(f"| {dust:.2f} | {label} | {s.rate * 100:.1f}% ({s.correct}/{s.boulders}) "
                  f"| {_mean(xy):.1f} / {_median(xy):.1f} "
                  f"| {mae[0]:.1f} / {mae[1]:.1f} / {mae[2]:.1f} "
                  f"| {seg:.1f} seg + {fusion:.1f} fusion = {seg + fusion:.1f} | {ratio} |")
        raw = statistics.median(r for r, _ in points)
        fused = statistics.median(f for _, f in points)
        print(f"|  | points | raw valid {raw:.0f}, fused {fused:.0f} (medians) | | | | |")


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _median(values: np.ndarray) -> float:
    return float(np.median(values)) if len(values) else float("nan")



if __name__ == "__main__":
    sys.exit(main())
