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
  a pair costs regardless of how many other jobs share the cores);
- one-to-one per bin: the camera's height above the bars, the pair's baseline,
  the share of the grate's top both cameras see (`grate_in_view`), each boulder's
  range (the median true depth of its pixels in the left picture), its size there
  (small boulders are missed most) and its reflectivity (dark rocks match worst),
  and the pair's misses by kind
  (edge.perception.scoring: merge, split, partial, none) per bin;
- one-to-one also over the boulders in the pair's view (the part of the left picture
  the right camera sees: a boulder mostly outside it can have no stereo depth), and
  the pair's misses against the blaze by cause: outside the pair's view, no depth on the
  rock, lost to dust (one-to-one in clear air), else the scorer's kind.

`--stations varied` draws each scene's station instead (drivers.sim.layout, the
`[sim.layouts]` ranges `edge simulate` and bench_perception draw from: grate,
surround, camera height, yaw, roll, aim and the pair's own baseline from
`stereo_baseline_m`, 0.1-0.5 m where the config leaves it unset), the blaze at the
pair's left camera pose, and the `[stereo]` nearest plane brought within reach of the
station's rock tops (`station_depth_range`, as a site sets `z_min_m`); the default, one
pose, keeps the one-pose table reproducible (its range is the config's).

    .venv/bin/python benchmarks/bench_stereo.py --scenes 10 --seed 1
    .venv/bin/python benchmarks/bench_stereo.py --stations varied \
        --config benchmarks/varied-sim.toml --scenes 20 --seed 1
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_perception import HEIGHT_BANDS  # noqa: E402
from machine import describe_machine  # noqa: E402

from drivers.sim import SimWorld  # noqa: E402
from drivers.sim.layout import scene_layout  # noqa: E402
from drivers.sim.world import sim_pose, stereo_rig  # noqa: E402
from drivers.sim_config import SimSensorConfig  # noqa: E402
from edge.config import Config, StereoConfig, load_config  # noqa: E402
from edge.model import Frame, FrameSet  # noqa: E402
from edge.perception import create_segmenter  # noqa: E402
from edge.perception.fusion import fuse  # noqa: E402
from edge.perception.scoring import MISS_KINDS, Score, score, visible_boulders  # noqa: E402
from edge.stereo.depth import StereoDepth  # noqa: E402

MIN_VISIBLE_POINTS = 300  # a boulder with fewer fused points is not counted
DEPTH_BAND_M = (3.0, 4.5)
BAD_RELATIVE = 0.02
METHODS = ("plane_sweep", "sgbm")
POSE = {"position_m": (0.2, -1.6, 3.4), "look_at_m": (0.0, 0.0, 0.0)}
#: the pair's baselines a drawn station's come from where [sim.layouts] leaves them unset
STEREO_BASELINES_M = (0.1, 0.5)
#: (upper bound, label) of the pair's baseline bins and of a boulder's range bins
BASELINE_BANDS = ((0.2, "0.1-0.2 m"), (0.3, "0.2-0.3 m"), (0.4, "0.3-0.4 m"),
                  (np.inf, "0.4-0.5 m"))
RANGE_BANDS = ((3.0, "< 3 m"), (3.75, "3-3.75 m"), (4.5, "3.75-4.5 m"),
               (5.25, "4.5-5.25 m"), (np.inf, "> 5.25 m"))
REFLECTIVITY_BANDS = ((0.2, "< 0.2"), (0.4, "0.2-0.4"), (np.inf, ">= 0.4"))
#: a boulder's disparity f b / z (full-resolution pixels): what sets the depth's noise
DISPARITY_BANDS = ((20.0, "< 20 px"), (30.0, "20-30 px"), (45.0, "30-45 px"),
                   (np.inf, ">= 45 px"))
#: the share of the grate's top both cameras see (`grate_in_view`): a low or tilted station
#: leaves part of the grate outside the pair's common view
GRATE_VIEW_BANDS = ((0.8, "< 80 %"), (0.9, "80-90 %"), (0.97, "90-97 %"),
                    (np.inf, ">= 97 %"))
#: the grate's top sampled this many points a side for `grate_in_view`
GRATE_VIEW_SAMPLES = 61
#: a boulder's pixels in the left picture: its size against the matching window's
SIZE_BANDS = ((1500, "< 1500 px"), (4000, "1500-4000 px"), (np.inf, ">= 4000 px"))
BINS = ("camera height", "baseline", "grate in view", "range", "disparity", "size",
        "reflectivity")
#: a boulder with a smaller share of its left-picture pixels inside the right picture (by
#: their true disparity), or none in the left picture (the blaze's field of view, 67 x 51
#: degrees, is wider than a camera's 60), is outside the pair's view: no stereo depth can
#: exist for most of it
RIGHT_VIEW_MIN = 0.5
#: a boulder with a smaller valid fraction of depth on its pixels has no depth to cluster
NO_DEPTH_VALID = 0.5
#: the causes of a miss the benchmark tells apart before the scorer's kinds (`_miss_cause`)
MISS_CAUSES = {
    "outside the pair's view": f"not in the left picture, or under {RIGHT_VIEW_MIN:.0%} of "
                               "its pixels in the right one",
    "no depth on the rock": f"depth valid on under {NO_DEPTH_VALID:.0%} of its pixels",
    "dust": "one-to-one in clear air, missed in dust",
}


def stations(config: Config, seed: int | None = None, index: int = 0,
             exposure_s: float | None = None) -> Config:
    """`config` with two sensors at one pose: the stereo pair (fixed at `exposure_s`,
    None: the simulator's auto exposure) and a blaze; at `POSE`, or with a `seed`,
    at the station drawn for scene `index` of it (the site too)."""
    pair = SimSensorConfig(camera="stereo", rate_hz=15.0, exposure_time_s=exposure_s, **POSE)
    if seed is not None:
        layouts = config.sim.layouts
        if layouts.stereo_baseline_m is None:
            layouts = layouts.model_copy(update={"stereo_baseline_m": STEREO_BASELINES_M})
        drawn = scene_layout(config.model_copy(update={
            "sensors": {"pair": pair},
            "sim": config.sim.model_copy(update={"layouts": layouts})}), seed, index)
        config, pair = drawn, drawn.sensors["pair"]
    tof = SimSensorConfig(rate_hz=15.0, position_m=pair.position_m,
                          look_at_m=pair.look_at_m, roll_deg=pair.roll_deg)
    return config.model_copy(update={"sensors": {"pair": pair, "tof": tof},
                                     "stereo": station_depth_range(config, pair)})


def station_depth_range(config: Config, pair: SimSensorConfig) -> StereoConfig:
    """`config`'s `[stereo]` with its nearest plane brought within reach of the station's
    rock tops, as a site sets `z_min_m` for its pair: no nearer than the camera's height
    above the bars less the tallest rock top the simulator can pile there (its largest
    boulder, `[sim] rock_size_m`, resting up to `slump_above_m` higher on the pile).

    Why: the default 2-6 m suits the default station (3.4 m up, boulders up to 1 m); on a
    drawn station 2.5 m up a pile's tops lie at 1.1-2 m, nearer than any plane, and those
    boulders had no depth or a wrong one (tuning seed 2, scene 14: seven boulders at
    1.7-2.0 m, 25-37 % valid, every valid pixel bad). A nearer plane costs planes:
    the sweep's work grows with the disparity range (docs/stereo.md)."""
    height = pair.position_m[2] - config.site.grate.top_z
    reach = config.sim.rock_size_m[1] + config.sim.slump_above_m
    nearest = height - reach
    if not 0 < nearest < config.stereo.z_min_m:
        return config.stereo
    return config.stereo.model_copy(update={"z_min_m": nearest})


def grate_in_view(scene: Config) -> float:
    """The share of the grate's top (`[site.grate]` x and y ranges at `top_z`) that both
    cameras of the scene's pair see: a grid of points projected through each camera's
    lens (its distortion included) and kept where it lands in the picture.

    Why: a station breaks its misses down by what a site chooses when it mounts the pair
    (height, baseline, aim), and the common view over the grate is one of them: a boulder
    outside it has no stereo depth at all (the misses' "outside the pair's view")."""
    grate = scene.site.grate
    xs, ys = np.meshgrid(np.linspace(*grate.x_range, GRATE_VIEW_SAMPLES),
                         np.linspace(*grate.y_range, GRATE_VIEW_SAMPLES))
    points = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, grate.top_z)], axis=1)
    rig = stereo_rig(scene, "pair")
    left = sim_pose(scene, "pair")
    seen = np.ones(len(points), dtype=bool)
    for side, to_world in (("left", left), ("right", left @ rig.right_to_left)):
        to_camera = np.linalg.inv(to_world)
        camera = points @ to_camera[:3, :3].T + to_camera[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            # only rays within the lens's reach: the distortion polynomial folds back
            # far outside the picture
            near = ((camera[:, 2] > 0)
                    & (np.abs(camera[:, 0] / camera[:, 2]) < 1.5 * rig.width / (2 * rig.focal_px))
                    & (np.abs(camera[:, 1] / camera[:, 2]) < 1.5 * rig.height / (2 * rig.focal_px)))
        pixels = np.full((len(points), 2), -1.0)
        if near.any():
            pixels[near] = cv2.projectPoints(camera[near], np.zeros(3), np.zeros(3), rig.matrix,
                                             rig.distortion(side))[0].reshape(-1, 2)
        seen &= (near & (pixels[:, 0] >= 0) & (pixels[:, 0] <= rig.width - 1)
                 & (pixels[:, 1] >= 0) & (pixels[:, 1] <= rig.height - 1))
    return float(seen.mean())


def _band(value: float, bands: tuple[tuple[float, str], ...]) -> str:
    return next(label for top, label in bands if value < top)


def _bins(scene: Config, pair, boulders: set[int], reflectivity: dict[int, float]
          ) -> dict[tuple[str, str], set[int]]:
    """The bins `boulders` fall in: the scene's camera height above the bars, baseline
    and share of the grate in the pair's view, each boulder's range in the left
    picture, its disparity and its size (pixels) there and its reflectivity."""
    height = scene.sensors["pair"].position_m[2] - scene.site.grate.top_z
    groups = {("camera height", _band(height, HEIGHT_BANDS)): set(boulders),
              ("baseline", _band(scene.sensors["pair"].baseline_m, BASELINE_BANDS)):
              set(boulders),
              ("grate in view", _band(grate_in_view(scene), GRATE_VIEW_BANDS)): set(boulders)}
    for boulder in boulders:
        depth = pair.truth_depth_m[pair.truth_ids == boulder]
        depth = depth[np.isfinite(depth)]
        label = _band(float(np.median(depth)), RANGE_BANDS) if len(depth) else "not in view"
        groups.setdefault(("range", label), set()).add(boulder)
        disparity = (stereo_rig(scene, "pair").focal_px * scene.sensors["pair"].baseline_m
                     / float(np.median(depth))) if len(depth) else 0.0
        groups.setdefault(("disparity", _band(disparity, DISPARITY_BANDS)
                           if len(depth) else "not in view"), set()).add(boulder)
        groups.setdefault(("size", _band(len(depth), SIZE_BANDS) if len(depth)
                           else "not in view"), set()).add(boulder)
        groups.setdefault(("reflectivity", _band(reflectivity[boulder], REFLECTIVITY_BANDS)),
                          set()).add(boulder)
    return groups


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--dust", type=float, nargs="+", default=[0.0, 0.03])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--config", help="site config merged over service.toml")
    parser.add_argument("--stations", choices=("one", "varied"), default="one",
                        help="one pose for every scene, or a station drawn per scene "
                             "from [sim.layouts] (default: %(default)s)")
    parser.add_argument("--exposure-s", type=float, default=None,
                        help="the pair's exposure time, fixed (default: its auto exposure; "
                             "0.004: the simulator's fixed exposure)")
    parser.add_argument("--boulders", metavar="FILE",
                        help="write one JSON line per boulder, dust level and cloud: its "
                             "station, range, reflectivity, grey level, the depth's valid and "
                             "bad fractions on it and its outcome (for breaking misses down)")
    parser.add_argument("--oracle-cut", choices=("contacts", "outlines"),
                        help="diagnosis: cluster the pair's cloud without its pixels near the "
                             "simulator's true outlines (contacts: where two rocks meet, "
                             "gravel included; outlines: every rock's, the background's too)")
    parser.add_argument("--oracle-cut-px", type=int, default=2,
                        help="--oracle-cut's reach from an outline, pixels (default: "
                             "%(default)s)")
    args = parser.parse_args(argv)
    if args.oracle_cut_px < 0:
        parser.error(f"--oracle-cut-px must be >= 0, got {args.oracle_cut_px}")
    boulder_lines: list[str] = []
    config = load_config(args.config)
    segmenter = create_segmenter(stations(config))
    engines: dict[tuple[float, str], StereoDepth] = {}
    rows = []
    for dust in args.dust:
        stats = {name: {"error_m": [], "relative": [], "bad": 0, "valid": 0, "rock": 0,
                        "rectify_ms": [], "depth_ms": [], "cpu_ms": [],
                        "score": Score(0, 0, (), ()), "bins": {}, "boulders": [],
                        "by_boulder": {}}
                 for name in (*METHODS, "tof")}
        for index in range(args.scenes):
            scene = stations(config, args.seed if args.stations == "varied" else None, index,
                             args.exposure_s)
            pose = sim_pose(scene, "pair")
            world = SimWorld(scene, seed=(args.seed, index))
            reflectivity = {rock.id: rock.reflectivity for rock in world.truth_rocks()
                            if not rock.gravel}
            boulders = set(reflectivity)
            pair = world.render("pair", pose, seq=index, timestamp_s=0.0, dust=dust)
            tof = world.render("tof", pose, seq=index, timestamp_s=0.0, dust=dust)
            groups = _bins(scene, pair, boulders, reflectivity)
            seen, tof_score = _one_to_one(tof, scene, segmenter, boulders,
                                          MIN_VISIBLE_POINTS, groups, stats["tof"],
                                          absent_missed=False)
            outcomes = {"tof": _outcomes(tof_score, seen)}
            measures: dict[str, dict[int, dict]] = {}
            for name in METHODS:
                entry = stats[name]
                key = (scene.sensors["pair"].baseline_m, scene.stereo.z_min_m, name)
                if key not in engines:
                    engines[key] = StereoDepth(
                        stereo_rig(scene, "pair").calibration("pair"),
                        scene.stereo.model_copy(update={"method": name}))
                engine = engines[key]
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
                clustered = (frame if args.oracle_cut is None else cut_true_outlines(
                    frame, args.oracle_cut, args.oracle_cut_px))
                _, pair_score = _one_to_one(clustered, scene, segmenter, seen, 1, groups,
                                            entry, absent_missed=True)
                outcomes[name] = _outcomes(pair_score, seen)
                measures[name] = _boulder_depth(frame, result, seen, engine.geometry)
                for boulder in seen:
                    entry["boulders"].append((outcomes[name].get(boulder, "ok"),
                                              measures[name][boulder]))
                    entry["by_boulder"][(index, boulder)] = (
                        outcomes[name].get(boulder, "ok"), outcomes["tof"].get(boulder, "ok"),
                        measures[name][boulder])
            for boulder in seen:
                stats["tof"]["boulders"].append((outcomes["tof"].get(boulder, "ok"),
                                                 measures[METHODS[0]][boulder]))
            if args.boulders:
                for boulder in sorted(seen):
                    line = {"seed": args.seed, "scene": index, "dust": dust,
                            "boulder": boulder, "reflectivity": reflectivity[boulder],
                            "baseline_m": scene.sensors["pair"].baseline_m,
                            "height_m": scene.sensors["pair"].position_m[2]
                            - scene.site.grate.top_z,
                            "grate_in_view": grate_in_view(scene),
                            **measures[METHODS[0]][boulder]["common"],
                            **{f"{name}_{key}": value for name in METHODS
                               for key, value in measures[name][boulder]["own"].items()},
                            **{f"{name}_outcome": outcomes[name].get(boulder, "ok")
                               for name in (*METHODS, "tof")}}
                    boulder_lines.append(json.dumps(line) + "\n")
        rows.append((dust, stats))
    if args.boulders:
        Path(args.boulders).write_text("".join(boulder_lines))
    _print(rows, args)
    return 0


def cut_true_outlines(frame: Frame, kind: str, reach_px: int) -> Frame:
    """`frame` without points (NaN) within `reach_px` of the simulator's true outlines in
    its picture (`truth_ids`, on the rectified grid): `contacts` where two rocks meet
    (gravel included), `outlines` every rock's edge, against the background too.

    Why: a diagnosis of where the pair's one-to-one is lost. If the pair's misses are its
    depth at the outlines (the matching window smooths the valley between touching rocks
    and spreads a nearer rock's depth over a farther one's edge), the cloud without those
    pixels clusters as the blaze's does; if they are the depth inside the rocks, it does
    not. No product can do this: the outlines are the truth's."""
    ids = np.asarray(frame.truth_ids, dtype=np.float32)
    box = np.ones((3, 3), np.uint8)
    highest, lowest = cv2.dilate(ids, box), cv2.erode(ids, box)
    outline = highest != lowest
    if kind == "contacts":
        outline &= lowest >= 0
    size = 2 * reach_px + 1
    near = cv2.dilate(outline.astype(np.uint8), np.ones((size, size), np.uint8)) > 0
    xyz = np.array(frame.xyz_m, dtype=np.float32, copy=True)
    xyz[near] = np.nan
    return replace(frame, xyz_m=xyz)


def _outcomes(result: Score, boulders: set[int]) -> dict[int, str]:
    """Each missed boulder of `boulders` -> its miss kind (the others were one-to-one)."""
    return {boulder: kind for boulder, kind in result.misses if boulder in boulders}


def _boulder_depth(frame, result, boulders: set[int], geometry) -> dict[int, dict]:
    """Per boulder, on its pixels of the rectified left picture: "common" (its pixel
    count, range, mean grey level, the grey levels' spread over it and the share of its
    pixels the right camera sees, their true disparity inside the right picture) and
    "own" (the depth's valid fraction and bad fraction, error above BAD_RELATIVE of the
    depth)."""
    out = {}
    truth = frame.truth_depth_m
    grey = result.left.astype(np.float32)
    columns = np.broadcast_to(np.arange(truth.shape[1], dtype=np.float32), truth.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        in_right = columns - geometry.focal_px * geometry.baseline_m / truth >= 0
    for boulder in boulders:
        mask = frame.truth_ids == boulder
        pixels = int(mask.sum())
        depth = result.depth_m[mask]
        true = truth[mask]
        valid = np.isfinite(depth) & np.isfinite(true)
        error = np.abs(depth[valid] - true[valid])
        out[boulder] = {
            "common": {"pixels": pixels,
                       "range_m": float(np.nanmedian(true)) if pixels else float("nan"),
                       "grey": float(grey[mask].mean()) if pixels else float("nan"),
                       "grey_std": float(grey[mask].std()) if pixels else float("nan"),
                       "right_view": float(in_right[mask].mean()) if pixels else 0.0},
            "own": {"valid": float(valid.sum() / max(pixels, 1)),
                    "bad": float((error > BAD_RELATIVE * true[valid]).sum()
                                 / max(int(valid.sum()), 1))}}
    return out


def _one_to_one(frame, config: Config, segmenter, boulders: set[int], min_points: int,
                groups: dict[tuple[str, str], set[int]], entry: dict,
                absent_missed: bool) -> tuple[set[int], Score]:
    """Score `frame`'s cloud alone over the `boulders` with `min_points` in it, into
    `entry`'s overall score and its per-bin scores (`groups`: bin -> boulder ids);
    returns those boulders. With `absent_missed`, a boulder of `boulders` with fewer
    points is a miss ("none") instead of a boulder fewer. A bin takes its boulders'
    outcomes in the whole cloud's score (a merge with a boulder of another bin is a
    miss in both), not a score of its boulders alone. Also returns the cloud's score."""
    transforms = {frame.sensor: sim_pose(config, frame.sensor)}
    cloud = fuse(FrameSet(0, {frame.sensor: frame}), transforms, config)
    segmentation = segmenter.segment(cloud)
    scored = visible_boulders(cloud.truth_ids, boulders, min_points)
    result = score(cloud.points_m, segmentation.labels, cloud.truth_ids, boulders,
                   min_points)
    absent = tuple((b, "none") for b in sorted(boulders - scored)) if absent_missed else ()
    result += Score(len(absent), 0, (), (), absent)
    entry["score"] += result
    counted = boulders if absent_missed else scored
    for group, ids_in in groups.items():
        entry["bins"][group] = (entry["bins"].get(group, Score(0, 0, (), ()))
                                + result.among(ids_in & counted))
    return scored, result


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
          f"times: median over scenes of the median of {args.repeat} runs, 640 x 480; "
          f"config {args.config or 'service.toml'}, stations {args.stations}, exposure "
          f"{args.exposure_s or 'auto'}"
          + (f"; DIAGNOSIS: the pair's cloud cut within {args.oracle_cut_px} px of the true "
             f"{args.oracle_cut} (--oracle-cut)" if args.oracle_cut else ""))
    print("| dust | depth | median abs error (mm) | median error / depth | bad pixels "
          "(> 2 %) | rock pixels valid | one-to-one | one-to-one in the pair's view "
          "| rectify ms | depth ms | total ms | CPU ms |")
    print("|" + "---|" * 12)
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
                  f"| {_in_view(entry['boulders'])} "
                  f"| {rectify:.1f} | {depth:.1f} | {rectify + depth:.1f} | {cpu:.1f} |")
        s = stats["tof"]["score"]
        print(f"| {dust:.2f} | blaze-101 (reference) | | | | "
              f"| {s.rate * 100:.1f} % ({s.correct}/{s.boulders}) "
              f"| {_in_view(stats['tof']['boulders'])} | | | | |")
    print()
    print("one-to-one per bin (camera height above the bars, the pair's baseline, the "
          "share of the grate's top both cameras see, the boulder's range, disparity and "
          "size in the left picture, its reflectivity):")
    names = (*METHODS, "tof")
    print("| bin | " + " | ".join(f"{'blaze-101' if n == 'tof' else n} dust {dust:.2f}"
                                  for dust, _ in rows for n in names) + " |")
    print("|" + "---|" * (1 + len(names) * len(rows)))
    keys = sorted({key for _, stats in rows for key in stats["tof"]["bins"]},
                  key=lambda k: (BINS.index(k[0]), _order(k)))
    for key in keys:
        cells = []
        for _, stats in rows:
            for name in names:
                s = stats[name]["bins"].get(key)
                cells.append(f"{s.rate * 100:.1f} % ({s.correct}/{s.boulders})"
                             if s and s.boulders else "-")
        if any(cell != "-" for cell in cells):
            print(f"| {key[0]}: {key[1]} | " + " | ".join(cells) + " |")
    print()
    print("the pair's misses by kind per bin (" + ", ".join(MISS_KINDS) + "):")
    print("| bin | " + " | ".join(f"{n} dust {dust:.2f}" for dust, _ in rows
                                  for n in METHODS) + " |")
    print("|" + "---|" * (1 + len(METHODS) * len(rows)))
    for key in keys:
        cells = []
        for _, stats in rows:
            for name in METHODS:
                s = stats[name]["bins"].get(key)
                kinds = [kind for _, kind in s.misses] if s else []
                cells.append(" / ".join(str(kinds.count(kind)) for kind in MISS_KINDS))
        if any(stats["tof"]["bins"][key].boulders for _, stats in rows
               if key in stats["tof"]["bins"]):
            print(f"| {key[0]}: {key[1]} | " + " | ".join(cells) + " |")
    _print_depth_by_outcome(rows)


def _print_depth_by_outcome(rows: list) -> None:
    """The depth on the pair's found boulders against each kind of missed one: whether
    a miss is the matching's (few valid pixels, many bad ones) or the segmenter's."""
    print()
    print("the depth on the pair's boulders by outcome (count; medians over the boulders "
          "of the valid fraction, the bad fraction, the mean grey level):")
    print("| dust | depth | " + " | ".join(("found", *MISS_KINDS)) + " |")
    print("|" + "---|" * (2 + 1 + len(MISS_KINDS)))
    for dust, stats in rows:
        for name in METHODS:
            cells = []
            for kind in ("ok", *MISS_KINDS):
                got = [m for outcome, m in stats[name]["boulders"] if outcome == kind]
                if not got:
                    cells.append("0")
                    continue
                valid = np.median([m["own"]["valid"] for m in got]) * 100
                bad = np.median([m["own"]["bad"] for m in got]) * 100
                grey = np.median([m["common"]["grey"] for m in got])
                cells.append(f"{len(got)}; {valid:.0f} % / {bad:.1f} % / {grey:.0f}")
            print(f"| {dust:.2f} | {name} | " + " | ".join(cells) + " |")
    print()
    print("the pair's misses against the blaze by kind, on the boulders the blaze clusters "
          "one-to-one (all the pair's misses in brackets): " + "; ".join(
              f"{kind}: {meaning}" for kind, meaning in MISS_CAUSES.items()) + "; then "
          "the scorer's kinds")
    kinds = (*MISS_CAUSES, *MISS_KINDS)
    print("| dust | depth | boulders | blaze one-to-one | one-to-one | "
          + " | ".join(kinds) + " |")
    print("|" + "---|" * (5 + len(kinds)))
    clear = rows[0][1] if rows[0][0] == 0.0 else None
    for dust, stats in rows:
        for name in METHODS:
            got = stats[name]["by_boulder"]
            before = clear[name]["by_boulder"] if clear is not None and dust > 0 else {}
            causes = {key: _miss_cause(outcome, measure, before.get(key, (None,))[0])
                      for key, (outcome, _, measure) in got.items() if outcome != "ok"}
            blaze_found = {key for key, (_, tof, _) in got.items() if tof == "ok"}
            cells = [f"{sum(key in blaze_found for key, c in causes.items() if c == kind)} "
                     f"({sum(c == kind for c in causes.values())})" for kind in kinds]
            found = sum(outcome == "ok" for outcome, _, _ in got.values())
            print(f"| {dust:.2f} | {name} | {len(got)} | {len(blaze_found)} | {found} | "
                  + " | ".join(cells) + " |")


def _miss_cause(outcome: str, measure: dict, clear_outcome: str | None) -> str:
    """Why the pair missed a boulder (`MISS_CAUSES`, the first that holds), else the
    scorer's kind of miss: `clear_outcome` is the same boulder's outcome in clear air
    (None: this is clear air, or it was not run)."""
    if measure["common"]["right_view"] < RIGHT_VIEW_MIN:
        return "outside the pair's view"
    if measure["own"]["valid"] < NO_DEPTH_VALID:
        return "no depth on the rock"
    if clear_outcome == "ok":
        return "dust"
    return outcome


def _in_view(boulders: list[tuple[str, dict]]) -> str:
    """One-to-one over the `boulders` (outcome, measures) that lie mostly in the right
    camera's view (`RIGHT_VIEW_MIN` of their pixels, by their true disparity): those a
    stereo pair can have depth for, its field of view as a blaze's is its own."""
    inside = [outcome for outcome, m in boulders if m["common"]["right_view"] >= RIGHT_VIEW_MIN]
    found = sum(outcome == "ok" for outcome in inside)
    return f"{found / max(len(inside), 1) * 100:.1f} % ({found}/{len(inside)})"


def _order(key: tuple[str, str]) -> int:
    bands = {"camera height": HEIGHT_BANDS, "baseline": BASELINE_BANDS,
             "grate in view": GRATE_VIEW_BANDS, "range": RANGE_BANDS, "disparity": DISPARITY_BANDS,
             "size": SIZE_BANDS,
             "reflectivity": REFLECTIVITY_BANDS}[key[0]]
    labels = [label for _, label in bands]
    return labels.index(key[1]) if key[1] in labels else len(labels)


if __name__ == "__main__":
    sys.exit(main())
