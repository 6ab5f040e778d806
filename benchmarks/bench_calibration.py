"""Calibration on random simulated stations: accepted right, refused, or accepted wrong.

    .venv/bin/python benchmarks/bench_calibration.py [--layouts N] [--first I] [--seed S]
                                  [--pixel-step K] [--out FILE] [--skip-rough | --skip-features]
    .venv/bin/python benchmarks/bench_calibration.py --report FILE...

Each layout is a station drawn by `drivers.sim.layout.sample_layout` from the
benchmark's ranges (grizzly or grid, a flush station floor, an open floor
below or a deck beside; two sensors 3-4.5 m above the bars, 0.8-3 m apart, any
yaw and roll), seen by two sim sensors at full resolution (640 x 480, ~300k
valid points each) with the default load. `edge.commands.calibrate.solve`
runs as `edge calibrate` does, twice: without a rough pose (features), and
from a rough pose with each sensor 5-10 cm and 2.5-5 degrees off its true pose,
turned about its own position (uniform magnitudes, random directions). Per
run: accepted or refused (and why), the relative pose error (at the right
sensor's origin, where a rotation error weighs by the 3-4.5 m lever), the same
error on the grate (the largest distance between where the found and the true
relative pose put a grate corner), the grate top's height error over the grate
corners, the world z tilt, and wall / CPU seconds.

Every scored registration hypothesis is written to --out (JSON) with its
fitness, RMSE, see-through, score and its own pose error, and the grate-top
agreement of both sensors under it: the distributions of right and wrong
solutions the registration's thresholds are chosen from.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from machine import describe_machine

from calibration.calfile import CalibrationError
from calibration.check import world_points
from calibration.registration import grate_top_agreement, pose_difference
from calibration.sources import SensorCloud
from drivers.sim import SimWorld
from drivers.sim.layout import sample_layout
from edge.commands.calibrate import solve
from edge.commands.simulate import sim_poses
from edge.config import Config, load_config

#: the required ranges: sensors 0.8-3 m apart, 3-4.5 m high, any yaw; grids, grizzlies,
#: floors and decks
RANGES = {"sensor_height_m": (3.0, 4.5), "baseline_m": (0.8, 3.0)}
#: a hypothesis this close to the truth converged to it (at the scoring scales)
RIGHT_M, RIGHT_DEG = 0.02, 1.0
#: the targets
GOOD_MM, GOOD_DEG = 2.0, 0.1
WRONG_MM, WRONG_DEG = 5.0, 0.3


def _base_config() -> Config:
    config = load_config()
    sim = config.sim.model_copy(update={
        "process": False,
        "layouts": config.sim.layouts.model_copy(update=RANGES)})
    return config.model_copy(update={"sim": sim})


def _nudged(rng: np.random.Generator, pose: np.ndarray) -> np.ndarray:
    """`pose` (sensor -> world) with the sensor moved 5-10 cm and turned 2.5-5 degrees
    about its own position, in random directions: a rough pose "within 10 cm and 5 deg"
    as a tape and an inclinometer give it. (Turning about the world origin, as before,
    also moved a sensor 4 m up by up to 35 cm.)"""
    axis, offset = rng.normal(size=3), rng.normal(size=3)
    nudged = pose.copy()
    nudged[:3, :3] = cv2.Rodrigues(axis / np.linalg.norm(axis)
                                   * np.radians(rng.uniform(2.5, 5.0)))[0] @ pose[:3, :3]
    nudged[:3, 3] += offset / np.linalg.norm(offset) * rng.uniform(0.05, 0.10)
    return nudged


def _outcome(config: Config, clouds: dict[str, SensorCloud], truth: dict[str, np.ndarray],
             rough: dict[str, np.ndarray] | None, record: list | None) -> dict:
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        calibration, _ = solve(clouds, config, rough, record=record)
    except CalibrationError as exc:
        return {"accepted": False, "reason": str(exc), "wall_s": time.perf_counter() - wall,
                "cpu_s": time.process_time() - cpu}
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    found = {n: s.transform for n, s in calibration.sensors.items()}
    true_relative = np.linalg.inv(truth["left"]) @ truth["right"]
    found_relative = np.linalg.inv(found["left"]) @ found["right"]
    metres, degrees = pose_difference(true_relative, found_relative)
    true_to_found = found["left"] @ np.linalg.inv(truth["left"])
    grate = config.site.grate
    corners = np.array([[x, y, grate.top_z, 1.0] for x in grate.x_range for y in grate.y_range])
    # the grate corners as the right sensor sees them, put into the left's frame by the
    # found and by the true relative pose: the registration's error where the targets are
    in_right = corners @ np.linalg.inv(truth["right"]).T
    on_grate = np.linalg.norm((in_right @ (found_relative - true_relative).T)[:, :3], axis=1)
    return {
        "accepted": True,
        "pose_mm": metres * 1000,
        "pose_deg": degrees,
        "grate_mm": float(on_grate.max() * 1000),
        "top_mm": float(np.max(np.abs((corners @ true_to_found.T)[:, 2])) * 1000),
        "tilt_deg": float(np.degrees(np.arccos(np.clip(true_to_found[2, 2], -1, 1)))),
        "wall_s": wall,
        "cpu_s": cpu,
    }


def _hypothesis_rows(record: list, clouds: dict[str, SensorCloud],
                     truth: dict[str, np.ndarray], config: Config) -> list[dict]:
    """Each scored hypothesis with its own error and the grate-top agreement under it
    (the source moved by the hypothesis into the true world of its partner)."""
    rows = []
    grate = config.site.grate
    for source, target, hypothesis in record:
        true_relative = np.linalg.inv(truth[target]) @ truth[source]
        metres, degrees = pose_difference(true_relative, hypothesis.transform)
        world = {target: world_points(clouds[target].points_m, truth[target]),
                 source: world_points(clouds[source].points_m,
                                      truth[target] @ hypothesis.transform)}
        agreement = grate_top_agreement(world, grate.x_range, grate.y_range)
        rows.append({
            "name": hypothesis.name, "fitness": hypothesis.fitness,
            "rmse_m": hypothesis.rmse_m, "see_through": hypothesis.see_through,
            "overlap": hypothesis.overlap, "rocks": hypothesis.rocks,
            "score": hypothesis.score, "error_m": metres, "error_deg": degrees,
            "right": metres <= RIGHT_M and degrees <= RIGHT_DEG,
            "top_step_m": agreement.step_m if agreement else None,
            "top_tilt_deg": agreement.tilt_deg if agreement else None,
        })
    return rows


def run_layout(seed: int, index: int, skip_rough: bool, pixel_step: int = 1,
               skip_features: bool = False) -> dict:
    config = sample_layout(_base_config(), np.random.default_rng([seed, index, 1]))
    truth = sim_poses(config)
    world = SimWorld(config, seed=[seed, index])
    clouds = {}
    for name, pose in truth.items():
        xyz = world.render(name, pose, seq=0, timestamp_s=0.0).xyz_m
        points = xyz[::pixel_step, ::pixel_step].reshape(-1, 3)
        points = points[np.all(np.isfinite(points), axis=1)].astype(np.float64)
        clouds[name] = SensorCloud(name, "", points, "sim")
    grate, site = config.site.grate, config.sim.site
    positions = {name: pose[:3, 3] for name, pose in truth.items()}
    row = {
        "layout": index, "kind": grate.kind, "surround": site.surround,
        "deck_offset_m": site.deck_offset_m if site.surround == "deck" else None,
        "bar_width_m": grate.bar_width_m, "mesh_m": grate.mesh_m, "floor_z": grate.floor_z,
        "heights_m": [float(p[2]) for p in positions.values()],
        "baseline_m": float(np.linalg.norm(positions["left"][:2] - positions["right"][:2])),
        "points": min(len(c.points_m) for c in clouds.values()),
    }
    record: list = []
    if not skip_features:
        row["features"] = _outcome(config, clouds, truth, None, record)
    row["hypotheses"] = _hypothesis_rows(record, clouds, truth, config)
    if not skip_rough:
        rng = np.random.default_rng([seed, index, 2])
        rough = {name: _nudged(rng, pose) for name, pose in truth.items()}
        row["rough"] = _outcome(config, clouds, truth, rough, None)
    return row


def _verdict(outcome: dict) -> str:
    if not outcome["accepted"]:
        return "refused"
    if outcome["pose_mm"] > WRONG_MM or outcome["pose_deg"] > WRONG_DEG:
        return "WRONG"
    if outcome["pose_mm"] <= GOOD_MM and outcome["pose_deg"] <= GOOD_DEG:
        return "good"
    return "fair"


def _line(outcome: dict) -> str:
    if not outcome["accepted"]:
        return f"refused ({outcome['reason'][:60]}) {outcome['cpu_s']:.1f} cpu s"
    return (f"{_verdict(outcome):7s} {outcome['pose_mm']:6.2f} mm {outcome['pose_deg']:6.3f} deg "
            f"on the grate {outcome.get('grate_mm', float('nan')):5.2f} mm "
            f"top {outcome['top_mm']:5.2f} mm tilt {outcome['tilt_deg']:5.3f} deg "
            f"{outcome['wall_s']:5.1f} wall / {outcome['cpu_s']:5.1f} cpu s")


def summary(rows: list[dict], mode: str) -> str:
    outcomes = [row[mode] for row in rows if mode in row]
    verdicts = [_verdict(o) for o in outcomes]
    accepted = [o for o in outcomes if o["accepted"]]
    cpu = float(np.median([o["cpu_s"] for o in outcomes])) if outcomes else float("nan")
    wall = float(np.median([o["wall_s"] for o in outcomes])) if outcomes else float("nan")
    top_ok = sum(o["top_mm"] <= 3.0 and o["tilt_deg"] <= 0.2 for o in accepted)
    return (f"{mode}: {len(outcomes)} layouts, good {verdicts.count('good')} "
            f"({verdicts.count('good') / max(1, len(outcomes)):.0%}), fair "
            f"{verdicts.count('fair')}, WRONG {verdicts.count('WRONG')}, refused "
            f"{verdicts.count('refused')}; zero adjustment within 3 mm / 0.2 deg in {top_ok} "
            f"of {len(accepted)} accepted; median {wall:.1f} wall / {cpu:.1f} CPU s")


def distributions(rows: list[dict]) -> str:
    """Percentiles (0, 10, 50, 90, 100) of each figure over the right and the wrong
    hypotheses: what the registration's thresholds are chosen from."""
    lines = []
    hypotheses = [h for row in rows for h in row["hypotheses"]]
    for label, right in (("right", True), ("wrong", False)):
        chosen = [h for h in hypotheses if h["right"] == right]
        lines.append(f"{label} hypotheses: {len(chosen)}")
        for key in ("score", "fitness", "see_through", "overlap", "rocks", "rmse_m", "top_step_m",
                    "top_tilt_deg"):
            values = [h[key] for h in chosen if h.get(key) is not None]
            if values:
                cuts = np.percentile(values, [0, 10, 50, 90, 100])
                lines.append(f"  {key:13s} " + " ".join(f"{v:8.4f}" for v in cuts))
    margins = []
    for row in rows:
        ranked = sorted(row["hypotheses"], key=lambda h: -h["score"])
        if len(ranked) > 1:
            margins.append((ranked[0]["score"] - ranked[1]["score"], ranked[0]["right"]))
    for label, right in (("best right", True), ("best wrong", False)):
        values = sorted(round(m, 3) for m, r in margins if r == right)
        lines.append(f"margin to the second solution, {label}: {values}")
    return "\n".join(lines)


def report(files: list[Path]) -> None:
    """Summary and distributions of chunk files written by --out."""
    rows = sorted((row for f in files for row in json.loads(f.read_text())["rows"]),
                  key=lambda row: row["layout"])
    for row in rows:
        for mode in ("features", "rough"):
            if mode in row:
                print(f"{row['layout']:3d} {row['kind']:7s} {row['surround']:7s} "
                      f"{mode + ':':9s} {_line(row[mode])}")
    for mode in ("features", "rough"):
        if any(mode in row for row in rows):
            print(summary(rows, mode))
    print(distributions(rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layouts", type=int, default=40)
    parser.add_argument("--first", type=int, default=0, help="first layout index")
    parser.add_argument("--seed", type=int, default=2027)
    parser.add_argument("--out", type=Path, help="JSON file for every row and hypothesis")
    parser.add_argument("--skip-rough", action="store_true", help="features runs only")
    parser.add_argument("--skip-features", action="store_true", help="rough-pose runs only")
    parser.add_argument("--report", type=Path, nargs="+",
                        help="only summarise these --out files (chunks run in parallel)")
    parser.add_argument("--pixel-step", type=int, default=1,
                        help="every Nth row and column of the frames (2: quarter resolution)")
    args = parser.parse_args()
    if args.report:
        report(args.report)
        return
    print(f"machine: {describe_machine()}", flush=True)
    rows = []
    for index in range(args.first, args.first + args.layouts):
        row = run_layout(args.seed, index, args.skip_rough, args.pixel_step, args.skip_features)
        rows.append(row)
        where = (f"{row['kind']:7s} {row['surround']:7s} h {row['heights_m'][0]:.1f}/"
                 f"{row['heights_m'][1]:.1f} b {row['baseline_m']:.1f}")
        for mode in ("features", "rough"):
            if mode in row:
                print(f"{index:3d} {where}  {mode + ':':9s} {_line(row[mode])}", flush=True)
        if args.out:
            args.out.write_text(json.dumps({"seed": args.seed, "machine": describe_machine(),
                                            "pixel_step": args.pixel_step, "rows": rows},
                                           indent=1) + "\n")
    for mode in ("features", "rough"):
        if any(mode in row for row in rows):
            print(summary(rows, mode))
    print(f"machine at the end: {describe_machine()}")


if __name__ == "__main__":
    main()
