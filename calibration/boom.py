"""The boom frame, measured: the rigid world -> boom base transform from touched points.

Each pair is one physical point twice: where it is in the world frame (a grate
corner or bar crossing from the zero adjustment) and where the boom
controller says its tool tip is when it touches that point (boom base frame).
The fit is Kabsch/Umeyama without scale: a rotation and a translation, since
both sides are in metres of the same rigid world. It is refused rather than
trusted when the pairs cannot pin a rigid transform down or disagree with
one:

- fewer than `MIN_PAIRS` pairs, or values that are not finite;
- points that do not span the grate: the world points' extent along their
  second principal axis below `min_span_m` (collinear or bunched points leave
  a rotation unobserved);
- a non-rigid set: the best similarity's scale off 1 by more than
  `MAX_SCALE_ERROR` (millimetres given as metres, a wrong link length in the
  controller), or two points whose distance apart differs between the world
  and the boom by more than `GROSS_ERRORS` residual limits (a point touched
  in the wrong place, or pairs out of order);
- a boom side that only a reflection fits (a left-handed controller frame;
  coplanar points cannot show this: a z-flip of a level plane of points is a
  shift), or a fit that turns the world's up by more than `MAX_TILT_DEG`
  against the boom's z (a z-down controller frame);
- any point's residual above `max_residual_m`.

The CSV file of `edge calibrate boom --pairs FILE` has the header
`world_x,world_y,world_z,boom_x,boom_y,boom_z` (metres, any column order), an
optional `name` column, one touched point a row; rows starting with `#` are
comments.
"""

from __future__ import annotations

import csv
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibration.model import CalibrationError

COLUMNS = ("world_x", "world_y", "world_z", "boom_x", "boom_y", "boom_z")
MIN_PAIRS = 4
MAX_SCALE_ERROR = 0.01
MAX_TILT_DEG = 60.0
#: two points whose distance apart differs by this many residual limits are a gross error
GROSS_ERRORS = 10


class BoomCalibrationError(CalibrationError):
    """Pairs that do not give a trustworthy boom transform; the message says what to do."""


@dataclass(frozen=True)
class PointPairs:
    """Touched points: world frame and boom base frame (N x 3 each, metres), and names."""

    world_m: np.ndarray
    boom_m: np.ndarray
    names: tuple[str, ...]


@dataclass(frozen=True)
class BoomFit:
    """world -> boom base (4 x 4, rigid) and how well the pairs agree with it."""

    transform: np.ndarray
    residuals_m: np.ndarray  # per pair, |T world - boom|
    scale: float  # the best similarity's scale (1 for a rigid set)
    spans_m: tuple[float, float]  # world points' extent along their first two principal axes

    @property
    def rmse_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_m ** 2)))


def read_pairs(path: str | Path) -> PointPairs:
    """The pairs of a CSV file (module docstring); CalibrationError naming file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read: {exc}") from None
    lines = [(number, line) for number, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise CalibrationError(f"{path}: empty; want the header {','.join(COLUMNS)}")
    rows = list(csv.reader(line for _, line in lines))
    header = [cell.strip() for cell in rows[0]]
    missing = [column for column in COLUMNS if column not in header]
    unknown = [column for column in header if column not in (*COLUMNS, "name")]
    if missing or unknown or len(set(header)) != len(header):
        raise CalibrationError(
            f"{path}:{lines[0][0]}: header must name the columns {','.join(COLUMNS)} "
            f"(and optionally name); missing {missing or 'none'}, unknown {unknown or 'none'}")
    world, boom, names = [], [], []
    for (number, _), row in zip(lines[1:], rows[1:], strict=True):
        if len(row) != len(header):
            raise CalibrationError(f"{path}:{number}: {len(row)} values, the header has "
                                   f"{len(header)}")
        cells = dict(zip(header, (cell.strip() for cell in row), strict=True))
        try:
            values = [float(cells[column]) for column in COLUMNS]
        except ValueError:
            raise CalibrationError(f"{path}:{number}: not a number in {row}") from None
        if not all(math.isfinite(value) for value in values):
            raise CalibrationError(f"{path}:{number}: values must be finite, got {row}")
        world.append(values[:3])
        boom.append(values[3:])
        names.append(cells.get("name") or f"row {number}")
    return PointPairs(np.array(world).reshape(-1, 3), np.array(boom).reshape(-1, 3),
                      tuple(names))


def _principal_spans(points: np.ndarray) -> tuple[float, float]:
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    extents = np.ptp(centred @ axes.T, axis=0)
    return float(extents[0]), float(extents[1]) if len(extents) > 1 else 0.0


def _similarity(world: np.ndarray, boom: np.ndarray) -> tuple[np.ndarray, float]:
    """Umeyama (1991): the proper rotation and the scale of the best similarity."""
    world_c, boom_c = world - world.mean(axis=0), boom - boom.mean(axis=0)
    u, singular, vt = np.linalg.svd(boom_c.T @ world_c / len(world))
    sign = np.ones(3)
    sign[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    rotation = u @ np.diag(sign) @ vt
    variance = float(np.mean(np.sum(world_c ** 2, axis=1)))
    return rotation, float(singular @ sign) / variance


def fit_boom(pairs: PointPairs, *, max_residual_m: float, min_span_m: float) -> BoomFit:
    """The rigid world -> boom transform of `pairs`, or BoomCalibrationError (module
    docstring) saying what is wrong and what to do."""
    world, boom = np.asarray(pairs.world_m, float), np.asarray(pairs.boom_m, float)
    count = len(world)
    if count < MIN_PAIRS:
        raise BoomCalibrationError(f"{count} point pairs; need at least {MIN_PAIRS} touched "
                                   f"points spread over the grate")
    if not (np.all(np.isfinite(world)) and np.all(np.isfinite(boom))):
        raise BoomCalibrationError("a point pair holds a value that is not finite")
    spans = _principal_spans(world)
    if spans[1] < min_span_m:
        shape = "collinear" if spans[1] < 0.05 * max(spans[0], 1e-9) else "bunched"
        raise BoomCalibrationError(
            f"the points do not span the grate ({shape}: {spans[0]:.2f} m x {spans[1]:.2f} m); "
            f"touch points at least {min_span_m:.2f} m apart in both directions (the "
            f"corners)")
    _check_mirror(world, boom, max_residual_m)
    rotation, scale = _similarity(world, boom)
    scaled = abs(scale - 1.0) > MAX_SCALE_ERROR
    similar = _residuals(world * scale, boom, rotation).max() <= max_residual_m * max(scale, 1)
    if scaled and similar:
        raise BoomCalibrationError(
            f"non-rigid point set: the boom side is {scale:.4f} times the size of the world "
            f"side; check the controller's units (mm vs m) and link lengths")
    _check_distances(pairs, world, boom, GROSS_ERRORS * max_residual_m)
    if scaled:
        raise BoomCalibrationError(
            f"non-rigid point set: the boom side is {scale:.4f} times the size of the world "
            f"side and fits no rigid transform; check the pairs")
    tilt = math.degrees(math.acos(float(np.clip(rotation[2, 2], -1.0, 1.0))))
    if tilt > MAX_TILT_DEG:
        raise BoomCalibrationError(
            f"the fit tilts the world's up {tilt:.0f} deg from the boom's z axis: the "
            f"controller's frame looks left-handed or z-down; fix its axes")
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = boom.mean(axis=0) - rotation @ world.mean(axis=0)
    residuals = _residuals(world, boom, rotation)
    bad = [f"{pairs.names[i]} {residuals[i] * 1000:.1f} mm" for i in np.flatnonzero(
        residuals > max_residual_m)]
    if bad:
        raise BoomCalibrationError(
            f"residual above {max_residual_m * 1000:.1f} mm at {', '.join(bad)}: touch "
            f"{'that point' if len(bad) == 1 else 'those points'} again, on the exact spot")
    return BoomFit(transform, residuals, scale, spans)


def _residuals(world: np.ndarray, boom: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    moved = (world - world.mean(axis=0)) @ rotation.T + boom.mean(axis=0)
    return np.linalg.norm(moved - boom, axis=1)


def _check_mirror(world: np.ndarray, boom: np.ndarray, max_residual_m: float) -> None:
    """A boom side that only a reflection fits: the controller's frame is left-handed."""
    world_c, boom_c = world - world.mean(axis=0), boom - boom.mean(axis=0)
    u, _, vt = np.linalg.svd(boom_c.T @ world_c)
    if np.linalg.det(u @ vt) > 0:
        return
    proper, _ = _similarity(world, boom)
    if (_residuals(world, boom, u @ vt).max() <= max_residual_m
            < _residuals(world, boom, proper).max()):
        raise BoomCalibrationError(
            "the boom side is a mirror image of the world side: the controller's frame is "
            "left-handed (an axis flipped); fix its axes")


def _check_distances(pairs: PointPairs, world: np.ndarray, boom: np.ndarray,
                     limit_m: float) -> None:
    worst, which = 0.0, (0, 0)
    for i, j in itertools.combinations(range(len(world)), 2):
        error = abs(float(np.linalg.norm(world[i] - world[j]) - np.linalg.norm(boom[i] - boom[j])))
        if error > worst:
            worst, which = error, (i, j)
    if worst > limit_m:
        i, j = which
        raise BoomCalibrationError(
            f"non-rigid point set: {pairs.names[i]} and {pairs.names[j]} are "
            f"{np.linalg.norm(world[i] - world[j]):.3f} m apart in the world but "
            f"{np.linalg.norm(boom[i] - boom[j]):.3f} m at the boom; one was touched in the "
            f"wrong place, or the pairs are out of order")
