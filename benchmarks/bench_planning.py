"""Planning benchmark: make_plan time per frame set and its break points against the truth.

Frame sets come from the simulator (the sensors and poses of service.toml),
go through fusion and the configured segmenter as in the service, and then
through make_plan. Printed:

- milliseconds per frame set of fusion and segmentation (one run each, for
  scale), and of make_plan and its own stages (Plan.timing_ms): median over
  the scenes of the fastest of --repeat runs (the machine may be shared), plus
  the median and p90 over all runs and make_plan's CPU time
  (time.process_time), which waiting for a busy core does not inflate; the
  first scene is planned once untimed before, and that first call's time is
  printed apart (it loads the compiled loops from numba's cache, or compiles
  them: the service does it in its start-up warm-up);
- how the targets agree with the simulator's truth rocks (each segmented rock
  stands for the truth rock most of its points belong to): the share of
  targets whose truth rock is oversize, of visible oversize truth rocks that
  got a target, of break points on their truth rock (the nearest fused point
  within 3 cm belongs to it), the break point's depth below the truth rock's
  top and its horizontal distance from the truth rock's centroid.

    .venv/bin/python benchmarks/bench_planning.py --scenes 12 --seed 1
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
from edge.config import load_config  # noqa: E402
from edge.model import FrameSet, FusedCloud, Plan  # noqa: E402
from edge.perception import create_segmenter  # noqa: E402
from edge.perception.fusion import fuse  # noqa: E402
from edge.planning import make_plan  # noqa: E402
from edge.poses import sensor_transforms  # noqa: E402

MIN_VISIBLE_POINTS = 300  # an oversize truth rock with fewer fused points is not expected
ON_ROCK_M = 0.03  # a break point this close to one of its truth rock's points is on it
STAGES = ("planning_points", "planning_measure", "planning_break_points")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=5,
                        help="make_plan runs per scene; the fastest counts (shared machine)")
    parser.add_argument("--config", help="site config merged over service.toml")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    transforms = sensor_transforms(config)
    segmenter = create_segmenter(config)
    fastest: dict[str, list[float]] = {"fusion": [], "segmentation": [], "planning": []}
    fastest.update({stage: [] for stage in STAGES})
    every_run: list[float] = []
    cpu: list[float] = []
    rocks = []
    agreement = _Agreement()
    first_call_ms = float("nan")
    for index in range(args.scenes):
        world = SimWorld(config, seed=(args.seed, index))
        frames = {name: world.render(name, transform, seq=index, timestamp_s=1.0)
                  for name, transform in transforms.items()}
        started = time.perf_counter()
        cloud = fuse(FrameSet(index, frames), transforms, config)
        fused = time.perf_counter()
        segmentation = segmenter.segment(cloud)
        fastest["fusion"].append((fused - started) * 1e3)
        fastest["segmentation"].append((time.perf_counter() - fused) * 1e3)
        if index == 0:
            first_call_started = time.perf_counter()
            make_plan(cloud, segmentation, config)
            first_call_ms = (time.perf_counter() - first_call_started) * 1e3
        runs = []
        for _ in range(max(args.repeat, 1)):
            cpu_started = time.process_time()
            plan = make_plan(cloud, segmentation, config)
            cpu.append((time.process_time() - cpu_started) * 1e3)
            runs.append(plan.timing_ms)
        every_run += [timing["planning"] for timing in runs]
        best = min(runs, key=lambda timing: timing["planning"])
        for stage in ("planning", *STAGES):
            fastest[stage].append(best[stage])
        rocks.append((len(plan.rocks), sum(plan.oversize)))
        agreement.add(cloud, plan, world)
    _print(args, fastest, every_run, cpu, rocks, agreement)
    print(f"first make_plan call (loads or compiles the compiled loops): {first_call_ms:.0f} ms")
    return 0


class _Agreement:
    """Targets against the simulator's truth rocks, summed over scenes."""

    def __init__(self) -> None:
        self.targets = self.on_oversize = self.on_rock = 0
        self.expected = self.found = 0
        self.depth_m: list[float] = []
        self.offset_m: list[float] = []
        self.normal_z: list[float] = []

    def add(self, cloud: FusedCloud, plan: Plan, world: SimWorld) -> None:
        if cloud.truth_ids is None:
            raise SystemExit("the simulator's cloud carries no truth ids")
        truth = {rock.id: rock for rock in world.truth_rocks()}
        ids = cloud.truth_ids
        stands_for = {}
        for rock in plan.rocks:
            owners = ids[np.asarray(rock.point_indices)]
            owners = owners[owners >= 0]
            if len(owners):
                stands_for[rock.id] = int(np.bincount(owners).argmax())
        aimed = set()
        for target in plan.targets:
            self.targets += 1
            self.normal_z.append(float(target.normal[2]))
            truth_id = stands_for.get(target.rock_id)
            if truth_id is None:
                continue
            rock = truth[truth_id]
            aimed.add(truth_id)
            self.on_oversize += rock.oversize
            own = cloud.points_m[ids == truth_id]
            gap_m = np.linalg.norm(own - target.break_point_m, axis=1).min()
            self.on_rock += bool(gap_m <= ON_ROCK_M)
            self.depth_m.append(float(rock.bounds_m[1, 2] - target.break_point_m[2]))
            self.offset_m.append(float(np.linalg.norm(target.break_point_m[:2]
                                                      - rock.centroid_m[:2])))
        visible = np.bincount(ids[ids >= 0], minlength=max(truth) + 1)
        for truth_id, rock in truth.items():
            if rock.oversize and visible[truth_id] >= MIN_VISIBLE_POINTS:
                self.expected += 1
                self.found += truth_id in aimed


def _print(args: argparse.Namespace, fastest: dict[str, list[float]], every_run: list[float],
           cpu: list[float], rocks: list[tuple[int, int]], agreement: _Agreement) -> None:
    print(f"machine: {describe_machine()}; {args.scenes} scenes, seed "
          f"{args.seed}; rocks per frame set median {statistics.median(r for r, _ in rocks)}, "
          f"oversize {statistics.median(o for _, o in rocks)}")
    print(f"| stage | ms per frame set (median of scenes; planning: fastest of {args.repeat}, "
          "fusion and segmentation: one run) |")
    print("|---|---:|")
    for stage, times in fastest.items():
        print(f"| {stage} | {statistics.median(times):.2f} |")
    print(f"| planning, median of all runs | {statistics.median(every_run):.2f} "
          f"(p90 {np.percentile(every_run, 90):.2f}) |")
    print(f"| planning, CPU median of all runs | {statistics.median(cpu):.2f} |")
    a = agreement
    print(f"targets {a.targets}: on an oversize truth rock {_share(a.on_oversize, a.targets)}, "
          f"break point on its truth rock {_share(a.on_rock, a.targets)}; oversize truth rocks "
          f"with >= {MIN_VISIBLE_POINTS} visible points that got a target "
          f"{_share(a.found, a.expected)}")
    print(f"break point below its truth rock's top p10/p50/p90 (m): {_percentiles(a.depth_m)}; "
          f"horizontal distance to its centroid: {_percentiles(a.offset_m)}; "
          f"normal z p10/p50: {_percentiles(a.normal_z, (10, 50))}")


def _share(part: int, whole: int) -> str:
    return f"{part}/{whole} ({100.0 * part / whole:.0f}%)" if whole else "0/0"


def _percentiles(values: list[float], at: tuple[int, ...] = (10, 50, 90)) -> str:
    if not values:
        return "none"
    return " / ".join(f"{v:.3f}" for v in np.percentile(values, at))



if __name__ == "__main__":
    sys.exit(main())
