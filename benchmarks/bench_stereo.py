"""Stereo benchmark: plane-sweep and SGBM depth side by side on simulated pairs.

Scenes come from the simulator: a stereo pair (baseline 0.3 m, 640 x 480) and,
as the reference, a blaze-101 at the same pose, over piles of 1-12 boulders
seen from 3.4 m up (rock surfaces at about 3-4.5 m). Per method and dust level:

- depth against the simulator's truth on rock pixels whose true depth is
  3-4.5 m: median absolute error (mm and % of the depth), bad pixels (error
  above 2 % of the depth, among the valid ones) and the valid fraction;
- boulders clustered one-to-one by the geometric pipeline on the pair's cloud
  alone (edge.perception.scoring, as bench_perception), and on the blaze's: the
  boulders the blaze sees on at least MIN_VISIBLE_POINTS fused points, for both
  (a boulder the pair's cloud has no point of is a miss, not a boulder fewer);
- milliseconds per pair for rectification and for depth (median over the
  scenes of the median of --repeat runs: the machine is shared), and the
  processor time of both (this process's CPU seconds, all its threads: what
  a pair costs regardless of how many other jobs share the cores).

    .venv/bin/python benchmarks/bench_stereo.py --scenes 10 --seed 1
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
from edge.config import Config, load_config  # noqa: E402
from edge.model import FrameSet  # noqa: E402
from edge.perception import create_segmenter  # noqa: E402
from edge.perception.fusion import fuse  # noqa: E402
from edge.perception.scoring import Score, score  # noqa: E402
from edge.stereo.depth import StereoDepth  # noqa: E402

MIN_VISIBLE_POINTS = 300  # a boulder with fewer fused points is not counted
DEPTH_BAND_M = (3.0, 4.5)
BAD_RELATIVE = 0.02
METHODS = ("plane_sweep", "sgbm")
POSE = {"position_m": (0.2, -1.6, 3.4), "look_at_m": (0.0, 0.0, 0.0)}


def stations(config: Config) -> Config:
    """`config` with two sensors at one pose: the stereo pair and a blaze."""
    sensors = {"pair": SimSensorConfig(camera="stereo", rate_hz=15.0, **POSE),
               "tof": SimSensorConfig(rate_hz=15.0, **POSE)}
    return config.model_copy(update={"sensors": sensors})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--dust", type=float, nargs="+", default=[0.0, 0.03])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--config", help="site config merged over service.toml")
    args = parser.parse_args(argv)
    config = stations(load_config(args.config))
    pose = sim_pose(config, "pair")
    calibration = stereo_rig(config, "pair").calibration("pair")
    depth = {method: StereoDepth(calibration, config.stereo.model_copy(
        update={"method": method})) for method in METHODS}
    segmenter = create_segmenter(config)
    rows = []
    for dust in args.dust:
        stats = {name: {"error_m": [], "relative": [], "bad": 0, "valid": 0, "rock": 0,
                        "rectify_ms": [], "depth_ms": [], "cpu_ms": [],
                        "score": Score(0, 0, (), ())}
                 for name in (*METHODS, "tof")}
        for index in range(args.scenes):
            world = SimWorld(config, seed=(args.seed, index))
            boulders = {rock.id for rock in world.truth_rocks() if not rock.gravel}
            pair = world.render("pair", pose, seq=index, timestamp_s=0.0, dust=dust)
            tof = world.render("tof", pose, seq=index, timestamp_s=0.0, dust=dust)
            tof_score, seen = _one_to_one(tof, config, segmenter, boulders, MIN_VISIBLE_POINTS)
            for name in METHODS:
                entry = stats[name]
                engine = depth[name]
                frame, result = engine.with_depth(pair)
                images = (pair.images["left"], pair.images["right"])
                entry["rectify_ms"].append(_median_ms(
                    lambda e=engine, i=images: e.rectifier.rectify_pair(*i), args.repeat))
                entry["depth_ms"].append(_median_ms(
                    lambda e=engine, r=result: e.disparity(r.left, r.right), args.repeat))
                entry["cpu_ms"].append(_median_ms(lambda e=engine, i=images: e.compute(*i),
                                                  args.repeat, clock=time.process_time))
                truth = frame.truth_depth_m
                with np.errstate(invalid="ignore"):
                    rock = ((frame.truth_ids >= 0) & (truth >= DEPTH_BAND_M[0])
                            & (truth <= DEPTH_BAND_M[1]))
                valid = rock & np.isfinite(result.depth_m)
                error = np.abs(result.depth_m[valid] - truth[valid])
                entry["error_m"].extend(error.tolist())
                entry["relative"].extend((error / truth[valid]).tolist())
                entry["bad"] += int((error > BAD_RELATIVE * truth[valid]).sum())
                entry["valid"] += int(valid.sum())
                entry["rock"] += int(rock.sum())
                result, scored = _one_to_one(frame, config, segmenter, seen, 1)
                unseen = tuple((boulder, "none") for boulder in sorted(seen - scored))
                entry["score"] += result + Score(len(unseen), 0, (), (), unseen)
            stats["tof"]["score"] += tof_score
        rows.append((dust, stats))
    _print(rows, args)
    return 0


def _one_to_one(frame, config: Config, segmenter, boulders: set[int], min_points: int
                ) -> tuple[Score, set[int]]:
    """The score of `frame`'s cloud alone over the `boulders` with `min_points` in it,
    and those boulders."""
    transforms = {frame.sensor: sim_pose(config, frame.sensor)}
    cloud = fuse(FrameSet(0, {frame.sensor: frame}), transforms, config)
    segmentation = segmenter.segment(cloud)
    result = score(cloud.points_m, segmentation.labels, cloud.truth_ids, boulders,
                   min_points)
    ids, counts = np.unique(cloud.truth_ids, return_counts=True)
    scored = {int(i) for i, n in zip(ids, counts, strict=True)
              if int(i) in boulders and n >= min_points}
    return result, scored


def _median_ms(run, repeat: int, clock=time.perf_counter) -> float:
    times = []
    for _ in range(max(repeat, 1)):
        started = clock()
        run()
        times.append((clock() - started) * 1e3)
    return statistics.median(times)


def _print(rows: list, args: argparse.Namespace) -> None:
    print(f"machine: {describe_machine()}; scenes per condition: {args.scenes}, seed "
          f"{args.seed}; rock pixels with true depth {DEPTH_BAND_M[0]}-{DEPTH_BAND_M[1]} m; "
          f"times: median over scenes of the median of {args.repeat} runs, 640 x 480")
    print("| dust | depth | median abs error (mm) | median error / depth | bad pixels "
          "(> 2 %) | rock pixels valid | one-to-one | rectify ms | depth ms | total ms "
          "| CPU ms |")
    print("|" + "---|" * 11)
    for dust, stats in rows:
        for name in METHODS:
            entry = stats[name]
            s = entry["score"]
            rectify = statistics.median(entry["rectify_ms"])
            depth = statistics.median(entry["depth_ms"])
            cpu = statistics.median(entry["cpu_ms"])
            print(f"| {dust:.2f} | {name} | {np.median(entry['error_m']) * 1e3:.1f} "
                  f"| {np.median(entry['relative']) * 100:.2f} % "
                  f"| {entry['bad'] / max(entry['valid'], 1) * 100:.1f} % "
                  f"| {entry['valid'] / max(entry['rock'], 1) * 100:.1f} % "
                  f"| {s.rate * 100:.1f} % ({s.correct}/{s.boulders}) "
                  f"| {rectify:.1f} | {depth:.1f} | {rectify + depth:.1f} | {cpu:.1f} |")
        s = stats["tof"]["score"]
        print(f"| {dust:.2f} | blaze-101 (reference) | | | | "
              f"| {s.rate * 100:.1f} % ({s.correct}/{s.boulders}) | | | | |")


if __name__ == "__main__":
    sys.exit(main())
