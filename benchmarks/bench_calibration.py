"""Calibration accuracy and time on full-resolution simulated blaze pairs (drivers.sim).

    .venv/bin/python benchmarks/bench_calibration.py [--layouts NAME ...] [--seed S]
                                                     [--repeats N]

For each layout two sim sensors at known poses render the loaded grate
(640 x 480, ~300k valid points each; "empty-" layouts: no rocks, no gravel);
`edge.commands.calibrate.solve` runs
the registration and zero adjustment as `edge calibrate` does, from a rough
pose a few cm / degrees off ("pose") or from features alone ("features").
Reports the relative pose error, the grate top's height error over the grate
corners, the world z tilt, and wall / CPU seconds (medians over --repeats runs:
the result is deterministic, the time on a shared machine is not).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from machine import describe_machine

from calibration.sources import SensorCloud
from drivers.sim import SimWorld
from edge.commands.calibrate import solve
from edge.config import load_config
from edge.geometry import look_at_transform

#: name -> (a position, a look-at, b position, b look-at, coarse start)
LAYOUTS = {
    "opposite-2.6m-pose": ((-1.2, -0.4, 3.0), (0, 0, 0), (1.2, 0.4, 3.0), (0, 0, 0), "pose"),
    "empty-opposite-2.6m-pose": ((-1.2, -0.4, 3.0), (0, 0, 0), (1.2, 0.4, 3.0), (0, 0, 0),
                                 "pose"),
    "same-side-1.1m-features": ((-0.6, -1.2, 3.2), (0, 0.2, 0), (0.5, -1.3, 3.0), (0.2, 0, 0),
                                "features"),
    "side-by-side-1.0m-pose": ((-0.5, -1.6, 3.0), (0, 0, 0), (0.5, -1.6, 3.0), (0, 0, 0), "pose"),
    "corners-3.0m-pose": ((-1.5, -1.5, 3.5), (0, 0, 0), (1.5, -1.5, 3.5), (0, 0, 0), "pose"),
    "corners-3.0m-features": ((-1.5, -1.5, 3.5), (0.2, 0.1, 0), (1.5, -1.5, 3.5), (0, 0, 0),
                              "features"),
}


def _nudged(pose: np.ndarray, degrees: tuple[float, float, float],
            metres: tuple[float, float, float]) -> np.ndarray:
    nudge = np.eye(4)
    nudge[:3, :3] = cv2.Rodrigues(np.radians(np.array(degrees)))[0]
    nudge[:3, 3] = metres
    return pose @ nudge


def _pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    delta = np.linalg.inv(truth) @ estimate
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(delta[:3, 3]) * 1000), float(angle)


def run_layout(name: str, seed: int) -> dict[str, float]:
    a_pos, a_at, b_pos, b_at, coarse = LAYOUTS[name]
    with tempfile.TemporaryDirectory() as folder:
        site = Path(folder) / "site.toml"
        load = "rocks = [0, 0]\ngravel = 0" if name.startswith("empty") else "rocks = [4, 10]"
        site.write_text(f"[sim]\nseed = {seed}\n{load}\n")
        config = load_config(site)
    truth = {"a": look_at_transform(np.array(a_pos), np.array(a_at)),
             "b": look_at_transform(np.array(b_pos), np.array(b_at))}
    world = SimWorld(config)
    clouds = {}
    for sensor, pose in truth.items():
        points = world.render(sensor, pose, seq=0, timestamp_s=0.0).xyz_m.reshape(-1, 3)
        points = points[np.all(np.isfinite(points), axis=1)].astype(np.float64)
        clouds[sensor] = SensorCloud(sensor, "", points, "sim")
    rough = None
    if coarse == "pose":
        rough = {"a": _nudged(truth["a"], (1.0, -1.5, 2.0), (0.03, -0.04, 0.02)),
                 "b": _nudged(truth["b"], (-2.0, 1.0, -1.0), (-0.05, 0.02, 0.04))}
    wall, cpu = time.perf_counter(), time.process_time()
    calibration, _ = solve(clouds, config, rough)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    found = {n: s.transform for n, s in calibration.sensors.items()}
    millimetres, degrees = _pose_error(np.linalg.inv(found["a"]) @ found["b"],
                                       np.linalg.inv(truth["a"]) @ truth["b"])
    true_to_found = found["a"] @ np.linalg.inv(truth["a"])
    (x0, x1), (y0, y1) = config.site.grate.x_range, config.site.grate.y_range
    corners = np.array([[x, y, 0.0, 1.0] for x in (x0, x1) for y in (y0, y1)])
    return {
        "points": float(min(len(c.points_m) for c in clouds.values())),
        "pose_mm": millimetres,
        "pose_deg": degrees,
        "top_mm": float(np.max(np.abs((corners @ true_to_found.T)[:, 2])) * 1000),
        "tilt_deg": float(np.degrees(np.arccos(np.clip(true_to_found[2, 2], -1, 1)))),
        "wall_s": wall,
        "cpu_s": cpu,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--layouts", nargs="+", choices=sorted(LAYOUTS), default=list(LAYOUTS))
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    print(f"machine: {describe_machine()}")
    print(f"{'layout':26s} {'points':>7s} {'pose mm':>8s} {'pose deg':>9s} {'top mm':>7s} "
          f"{'tilt deg':>9s} {'wall s':>7s} {'cpu s':>6s}")
    for name in args.layouts:
        try:
            runs = [run_layout(name, args.seed) for _ in range(args.repeats)]
        except Exception as exc:  # a refused layout is a result too
            print(f"{name:26s} refused: {exc}")
            continue
        result = {key: float(np.median([run[key] for run in runs])) for key in runs[0]}
        print(f"{name:26s} {result['points']:7.0f} {result['pose_mm']:8.3f} "
              f"{result['pose_deg']:9.4f} {result['top_mm']:7.2f} {result['tilt_deg']:9.4f} "
              f"{result['wall_s']:7.1f} {result['cpu_s']:6.1f}")


if __name__ == "__main__":
    main()
