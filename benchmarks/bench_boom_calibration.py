"""Boom calibration accuracy: the rigid fit of `edge calibrate boom` against random true
boom poses, side by side with the baselines, and the refusal of bad point sets.

    python benchmarks/bench_boom_calibration.py [--trials N] [--seed S]

Each trial draws a grate (2..4 m a side), a true world -> boom base pose (any
yaw, up to 3 deg tilt, the base 2..6 m from the grate centre and 0.5..2.5 m
up) and the live procedure's nine touch points (a 3 x 3 grid on the bar tops;
`--points 5`: corners and centre), and adds noise to the boom side: "5 mm" is
5 mm RMS per touched point (2.9 mm per axis), "5 mm/axis" is 5 mm per axis
(8.7 mm RMS). Errors: the translation (the world origin, i.e. the grate
centre, in the boom frame), the rotation angle, and the largest position
error anywhere on the grate and up to 1.5 m above it (its corners).
Baselines, in the same run: the identity the service shipped with before
(`boom_transform` unset), and an affine least-squares fit (12 parameters, no
rigidity), which absorbs non-rigid sets and, from points all on the grate's
plane, cannot recover the z axis at all. Bad sets (scaled, sheared, pairs out
of order, one point 3 cm off, collinear, bunched, three pairs) must all be
refused. Nothing here was tuned: the 10 mm residual limit is the requirement's
default and the other limits are module constants fixed before this
benchmark existed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import describe_machine  # noqa: E402

from calibration.boom import BoomCalibrationError, PointPairs, fit_boom  # noqa: E402

MAX_RESIDUAL_M = 0.010
#: touch points in half-sides of the grate (set by --points)
POINTS: list[tuple[float, float]] = []
FIVE = [(-1, -1), (1, -1), (1, 1), (-1, 1), (0, 0)]
NINE = [(x, y) for y in (-1, 0, 1) for x in (-1, 0, 1)]


def _random_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    half = rng.uniform(1.0, 2.0, 2)
    world = np.array([(x, y, 0.0) for x, y in POINTS]) * [half[0], half[1], 1.0]
    tilt_axis = rng.normal(size=3)
    tilt_axis[2] = 0
    tilt = np.radians(rng.uniform(0, 3)) * tilt_axis / np.linalg.norm(tilt_axis)
    rotation = cv2.Rodrigues(np.array([0, 0, rng.uniform(0, 2 * np.pi)]))[0] @ \
        cv2.Rodrigues(tilt)[0]
    distance, bearing = rng.uniform(2, 6), rng.uniform(0, 2 * np.pi)
    base = np.array([distance * np.cos(bearing), distance * np.sin(bearing),
                     rng.uniform(0.5, 2.5)])  # boom base in the world
    pose = np.eye(4)
    pose[:3, :3] = rotation.T
    pose[:3, 3] = -rotation.T @ base  # world -> boom
    return world, pose, float(min(half))  # min span = half the smaller side


def _apply(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def _errors(estimate: np.ndarray, truth: np.ndarray, world: np.ndarray
            ) -> tuple[float, float, float]:
    probe = np.vstack([world, world + [0, 0, 1.5]])
    worst = float(np.linalg.norm(_apply(estimate, probe) - _apply(truth, probe), axis=1).max())
    delta = estimate[:3, :3] @ truth[:3, :3].T
    cosine = np.clip((np.trace(delta) - 1) / 2, -1, 1)
    # errors in how the true frame is placed: rotation part of a non-rigid estimate included
    return float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3])), \
        float(np.degrees(np.arccos(cosine))), worst


def _affine(world: np.ndarray, boom: np.ndarray) -> np.ndarray:
    design = np.c_[world, np.ones(len(world))]
    solution, *_ = np.linalg.lstsq(design, boom, rcond=None)
    transform = np.eye(4)
    transform[:3, :] = solution.T
    return transform


def accuracy(rng: np.random.Generator, trials: int, sigma_axis_m: float) -> dict[str, object]:
    rows: dict[str, list[tuple[float, float, float]]] = {"rigid": [], "identity": [],
                                                        "affine": []}
    refused, times = 0, []
    for _ in range(trials):
        world, pose, span = _random_case(rng)
        boom = _apply(pose, world) + rng.normal(0, sigma_axis_m, world.shape)
        pairs = PointPairs(world, boom, tuple(f"p{i}" for i in range(len(world))))
        rows["identity"].append(_errors(np.eye(4), pose, world))
        rows["affine"].append(_errors(_affine(world, boom), pose, world))
        started = time.perf_counter()
        try:
            fit = fit_boom(pairs, max_residual_m=MAX_RESIDUAL_M, min_span_m=span)
        except BoomCalibrationError:
            refused += 1
            continue
        finally:
            times.append(time.perf_counter() - started)
        rows["rigid"].append(_errors(fit.transform, pose, world))
    summary: dict[str, object] = {"refused": refused / trials,
                                  "fit_ms": 1000 * float(np.median(times))}
    for name, values in rows.items():
        table = np.array(values)
        within = (table[:, 0] < 0.005) & (table[:, 1] < 0.2)
        summary[name] = {
            "translation_mm": (1000 * np.median(table[:, 0]), 1000 * table[:, 0].max()),
            "rotation_deg": (np.median(table[:, 1]), table[:, 1].max()),
            "worst_mm": (1000 * np.median(table[:, 2]), 1000 * table[:, 2].max()),
            "within": float(within.mean()),
        }
    return summary


def _bad_sets(rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    world, pose, span = _random_case(rng)
    boom = _apply(pose, world) + rng.normal(0, 0.005 / np.sqrt(3), world.shape)
    centre = boom.mean(axis=0)
    shear = np.eye(3)
    shear[0, 1] = 0.03
    off = boom.copy()
    off[2] += [0.03, 0, 0]
    line = np.c_[np.linspace(-1.5, 1.5, len(world)), np.zeros((len(world), 2))]
    return {
        "scaled 2 %": (world, (boom - centre) * 1.02 + centre, span),
        "scaled 0.98": (world, (boom - centre) * 0.98 + centre, span),
        "sheared 3 %": (world, (boom - centre) @ shear.T + centre, span),
        "pairs out of order": (world, boom[[1, 0, *range(2, len(boom))]], span),
        "one point 3 cm off": (world, off, span),
        "collinear": (line, _apply(pose, line), span),
        "bunched (0.2 of the grate)": (world * 0.2, _apply(pose, world * 0.2), span),
        "three pairs": (world[:3], boom[:3], span),
    }


def refusals(rng: np.random.Generator, trials: int) -> dict[str, float]:
    counts: dict[str, int] = {}
    for _ in range(trials):
        for name, (world, boom, span) in _bad_sets(rng).items():
            pairs = PointPairs(world, boom, tuple(f"p{i}" for i in range(len(world))))
            try:
                fit_boom(pairs, max_residual_m=MAX_RESIDUAL_M, min_span_m=span)
            except BoomCalibrationError:
                counts[name] = counts.get(name, 0) + 1
    return {name: counts.get(name, 0) / trials for name in _bad_sets(rng)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=500)
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--points", type=int, choices=(5, 9), default=9,
                        help="9: a 3 x 3 grid (the live procedure's); 5: corners and centre")
    args = parser.parse_args()
    POINTS[:] = FIVE if args.points == 5 else NINE
    print(f"machine: {describe_machine()}; seed {args.seed}, {args.trials} trials each, "
          f"{args.points} touch points")
    for label, sigma in (("5 mm RMS", 0.005 / np.sqrt(3)), ("5 mm/axis", 0.005)):
        summary = accuracy(np.random.default_rng(args.seed), args.trials, sigma)
        print(f"\nnoise {label}: rigid fit refused {summary['refused']:.1%} "
              f"(a residual above {MAX_RESIDUAL_M * 1000:.0f} mm), fit {summary['fit_ms']:.2f} "
              f"ms median")
        print("| method | translation mm (median / max) | rotation deg (median / max) | "
              "worst on grate mm (median / max) | within 5 mm and 0.2 deg |")
        print("|---|---|---|---|---|")
        for name in ("rigid", "affine", "identity"):
            row = summary[name]
            assert isinstance(row, dict)
            t, r, w = row["translation_mm"], row["rotation_deg"], row["worst_mm"]
            print(f"| {name} | {t[0]:.2f} / {t[1]:.2f} | {r[0]:.3f} / {r[1]:.3f} | "
                  f"{w[0]:.2f} / {w[1]:.2f} | {row['within']:.1%} |")
    print("\nbad point sets refused (5 mm RMS noise):")
    for name, fraction in refusals(np.random.default_rng(args.seed + 1000),
                                   max(args.trials // 5, 20)).items():
        print(f"  {name}: {fraction:.0%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
