"""Rock shape families: what a real grizzly gets besides tidy blasted blocks.

`make_shape(family, rng, size_m)` builds one rock of longest dimension about
`size_m`, centred at the origin, in the pose it lands in (the pile drops it
without tipping):

- `faceted`: blasted rock, a rough ellipsoid cut by 2-4 fracture planes
  (`rocks.make_rock`), on its most stable face;
- `slab`: 1 : 0.6-0.95 : 0.15-0.3, one or two broken faces, flat (tilt <= 10 deg);
- `elongated`: 1 : 0.3-0.5 : 0.25-0.45, broken ends, on its most stable face;
- `cobble`: a smooth ellipsoid 1 : 0.7-0.95 : 0.5-0.8 with no broken face, on its
  most stable face;
- `tipped`: a faceted rock on an edge or a point, one corner straight up: no flat top;
- `irregular`: a lumpy closed surface with hollows (a displaced sphere, as a scan of
  a real boulder looks), 0-2 broken faces, turned any way.

Every family but `irregular` is convex. Their extents follow the same
`size_m`, so the sieve rule (intermediate dimension > opening) decides which
are oversize: a slab or an elongated rock of the same length is more often
one that passes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import get_args

import numpy as np
import open3d as o3d

from drivers.sim.rocks import RockMesh, convex_hull, make_rock, resting_rotation
from edge.config import RockShape

#: the families `[sim] rock_shapes` may weigh, in the order their weights are drawn
SHAPE_FAMILIES: tuple[str, ...] = get_args(RockShape)
#: icosphere subdivision of the irregular family (642 vertices, 1280 triangles)
_SPHERE_SUBDIVISIONS = 3


def choose_family(rng: np.random.Generator, weights: Mapping[str, float]) -> str:
    """A family drawn with the given relative weights; one family with any weight is
    returned without a draw (so a single-family config keeps the random stream of the
    faceted-only simulator)."""
    names = [name for name in SHAPE_FAMILIES if weights.get(name, 0.0) > 0]
    if len(names) == 1:
        return names[0]
    p = np.array([weights[name] for name in names], dtype=float)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def make_shape(family: str, rng: np.random.Generator, size_m: float,
               *, max_tilt_deg: float = 5.0) -> RockMesh:
    """One rock of `family` (SHAPE_FAMILIES), longest dimension about `size_m`,
    centred at the origin, in its resting pose."""
    return _BUILDERS[family](rng, size_m, max_tilt_deg)


def _faceted(rng: np.random.Generator, size_m: float, max_tilt_deg: float) -> RockMesh:
    return make_rock(rng, size_m, max_tilt_deg=max_tilt_deg)


def _cut(points: np.ndarray, rng: np.random.Generator, cuts: int,
         reach: tuple[float, float]) -> np.ndarray:
    """`points` with everything beyond `cuts` random planes (at `reach` of the furthest
    point along each) projected onto them: broken faces."""
    for _ in range(cuts):
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        along = points @ normal
        cut = along.max() * rng.uniform(*reach)
        beyond = along > cut
        points[beyond] -= np.outer(along[beyond] - cut, normal)
    return points


def _hull_rock(rng: np.random.Generator, semi_axes: np.ndarray, count: int, jitter: float,
               cuts: int, max_tilt_deg: float) -> RockMesh:
    """The convex hull of `count` jittered points on an ellipsoid, cut `cuts` times,
    lying on its most stable face."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * semi_axes * rng.uniform(1 - jitter, 1 + jitter, size=(count, 1))
    rock = convex_hull(_cut(points, rng, cuts, (0.5, 0.85)))
    return _centred(rock.vertices @ resting_rotation(rock, rng, max_tilt_deg).T, rock.triangles)


def _slab(rng: np.random.Generator, size_m: float, max_tilt_deg: float) -> RockMesh:
    semi = 0.5 * size_m * np.array([1.0, rng.uniform(0.6, 0.95), rng.uniform(0.15, 0.3)])
    return _hull_rock(rng, semi, 60, 0.08, int(rng.integers(1, 3)), max(max_tilt_deg, 10.0))


def _elongated(rng: np.random.Generator, size_m: float, max_tilt_deg: float) -> RockMesh:
    semi = 0.5 * size_m * np.array([1.0, rng.uniform(0.3, 0.5), rng.uniform(0.25, 0.45)])
    return _hull_rock(rng, semi, 70, 0.1, int(rng.integers(1, 4)), max_tilt_deg)


def _cobble(rng: np.random.Generator, size_m: float, max_tilt_deg: float) -> RockMesh:
    semi = 0.5 * size_m * np.array([1.0, rng.uniform(0.7, 0.95), rng.uniform(0.5, 0.8)])
    return _hull_rock(rng, semi, 240, 0.02, 0, max_tilt_deg)


def _tipped(rng: np.random.Generator, size_m: float, max_tilt_deg: float) -> RockMesh:
    """A faceted rock turned so that one of its outer corners points straight up (at a
    random yaw): it rests on whatever edge or point is then lowest."""
    rock = make_rock(rng, size_m, max_tilt_deg=0.0)
    centred = rock.vertices - rock.vertices.mean(axis=0)
    reach = np.linalg.norm(centred, axis=1)
    outer = np.flatnonzero(reach >= np.quantile(reach, 0.5))
    up = centred[int(rng.choice(outer))]
    return _centred(centred @ _yawed(rng, _rotation_to_z(up / np.linalg.norm(up))).T,
                    rock.triangles)


def _irregular(rng: np.random.Generator, size_m: float, max_tilt_deg: float) -> RockMesh:
    """A lumpy closed surface: an icosphere whose radius varies with a few random
    low-frequency waves (bumps up to about a fifth of the radius) and one or two
    hollows (18-30 % of the radius deep), every other one with a waist between two
    lobes, scaled to rock proportions, with 0-2 broken faces, turned any way."""
    sphere = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_loop(
        _SPHERE_SUBDIVISIONS)
    directions = np.asarray(sphere.vertices, dtype=float)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radius = np.ones(len(directions))
    for frequency in (1.5, 2.5, 4.0):
        for _ in range(2):
            wave = rng.normal(size=3)
            wave *= frequency / np.linalg.norm(wave)
            amplitude = rng.uniform(0.03, 0.11) / np.sqrt(frequency)
            radius += amplitude * np.sin(directions @ wave + rng.uniform(0, 2 * np.pi))
    for _ in range(int(rng.integers(1, 3))):  # hollows: where a piece broke out
        centre = rng.normal(size=3)
        centre /= np.linalg.norm(centre)
        width = rng.uniform(0.3, 0.45)  # radians
        angle = np.arccos(np.clip(directions @ centre, -1.0, 1.0))
        radius -= rng.uniform(0.18, 0.3) * np.exp(-0.5 * (angle / width) ** 2)
    if rng.random() < 0.5:  # a waist: two lobes, as a boulder grown from two pieces
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        radius -= rng.uniform(0.15, 0.25) * np.exp(-0.5 * ((directions @ axis) / 0.15) ** 2)
    semi = 0.5 * size_m * np.array([1.0, rng.uniform(0.55, 0.9), rng.uniform(0.4, 0.75)])
    points = _cut(directions * radius[:, None] * semi, rng, int(rng.integers(0, 3)),
                  (0.6, 0.9))
    rotation = _random_rotation(rng)
    return _centred(points @ rotation.T, np.asarray(sphere.triangles, dtype=np.int32))


def _centred(vertices: np.ndarray, triangles: np.ndarray) -> RockMesh:
    return RockMesh(vertices - vertices.mean(axis=0), np.asarray(triangles, dtype=np.int32))


def _rotation_to_z(direction: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit `direction` to +z."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(direction, z)
    sin, cos = np.linalg.norm(axis), float(direction @ z)
    if sin < 1e-9:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    axis /= sin
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) * cos + sin * cross + (1 - cos) * np.outer(axis, axis)


def _yawed(rng: np.random.Generator, rotation: np.ndarray) -> np.ndarray:
    yaw = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ rotation


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


_BUILDERS: dict[str, Callable[[np.random.Generator, float, float], RockMesh]] = {
    "faceted": _faceted,
    "slab": _slab,
    "elongated": _elongated,
    "cobble": _cobble,
    "tipped": _tipped,
    "irregular": _irregular,
}
