"""Procedural blasted rocks: angular convex polyhedra with broken flat faces.

Blasted ore is angular, not round: a rock here starts as a rough ellipsoid of
random surface points (long : intermediate : short about 1 : 0.6-0.95 :
0.35-0.7) and is then cut by two to four random fracture planes, which flatten
everything beyond them into broken faces. Its convex hull is the rock. The
same plane cut (`split`) is how a struck boulder breaks into pieces.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d


@dataclass(frozen=True)
class RockMesh:
    """A closed convex triangle mesh in the world frame (metres)."""

    vertices: np.ndarray  # V x 3 float64
    triangles: np.ndarray  # T x 3 int32
    _dims: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_dims", principal_dimensions(self.vertices))

    @property
    def dims_m(self) -> np.ndarray:
        """Extents along the principal axes, largest first: (long, intermediate, short)."""
        return self._dims

    @property
    def centroid_m(self) -> np.ndarray:
        return self.vertices.mean(axis=0)

    def translated(self, offset_m: np.ndarray) -> RockMesh:
        return RockMesh(self.vertices + np.asarray(offset_m, dtype=float), self.triangles)

    def scaled(self, factor: float) -> RockMesh:
        """Shrunk (or grown) about its own centroid; leaves a crack between broken pieces."""
        centre = self.centroid_m
        return RockMesh(centre + (self.vertices - centre) * factor, self.triangles)

    def surface_samples(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """`count` area-uniform surface points plus the vertices (for contact and
        proximity tests)."""
        corners = self.vertices[self.triangles]
        areas = 0.5 * np.linalg.norm(
            np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1
        )
        chosen = rng.choice(len(areas), size=count, p=areas / areas.sum())
        a, b = rng.random((2, count))
        flip = a + b > 1
        a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
        tri = corners[chosen]
        points = (
            tri[:, 0] + a[:, None] * (tri[:, 1] - tri[:, 0]) + b[:, None] * (tri[:, 2] - tri[:, 0])
        )
        return np.vstack([points, self.vertices])

    def to_tensor_mesh(self) -> o3d.t.geometry.TriangleMesh:
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(self.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(self.triangles.astype(np.int32))
        return mesh


def principal_dimensions(points: np.ndarray) -> np.ndarray:
    """Extents of `points` along their principal axes, largest first.

    The sieve rule compares the middle one (the intermediate dimension) with
    the grate opening: a rock passes a square opening on its two smaller axes.
    """
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    projected = centred @ axes.T
    return np.sort(np.ptp(projected, axis=0))[::-1]


def convex_hull(points: np.ndarray) -> RockMesh:
    """The convex hull of `points` (Qhull through Open3D); raises ValueError when flat."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=float)))
    try:
        hull, _ = cloud.compute_convex_hull(joggle_inputs=False)
    except RuntimeError as exc:
        raise ValueError(f"degenerate rock hull: {exc}") from None
    vertices = np.asarray(hull.vertices, dtype=float)
    triangles = np.asarray(hull.triangles, dtype=np.int32)
    if len(triangles) < 4:
        raise ValueError("degenerate rock hull")
    return RockMesh(vertices, triangles)


def _random_rotation(rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """A random yaw with a tilt of at most `max_tilt_deg`: rocks rest on a broad side."""
    yaw = rng.uniform(0, 2 * np.pi)
    tilt = np.radians(rng.uniform(0, max_tilt_deg))
    tilt_axis = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(tilt_axis), np.sin(tilt_axis), 0.0])
    cos_t, sin_t = np.cos(tilt), np.sin(tilt)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    tilt_matrix = np.eye(3) * cos_t + sin_t * cross + (1 - cos_t) * np.outer(axis, axis)
    yaw_matrix = np.array(
        [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    )
    return tilt_matrix @ yaw_matrix


def make_rock(rng: np.random.Generator, size_m: float, *, max_tilt_deg: float = 20.0) -> RockMesh:
    """One angular rock of longest dimension about `size_m`, centred at the origin."""
    semi_axes = 0.5 * size_m * np.array([1.0, rng.uniform(0.6, 0.95), rng.uniform(0.35, 0.7)])
    directions = rng.normal(size=(70, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * semi_axes * rng.uniform(0.88, 1.12, size=(70, 1))
    for _ in range(rng.integers(2, 5)):
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        reach = points @ normal
        cut = reach.max() * rng.uniform(0.45, 0.8)
        beyond = reach > cut
        points[beyond] -= np.outer(reach[beyond] - cut, normal)
    points = points @ _random_rotation(rng, max_tilt_deg).T
    return convex_hull(points - points.mean(axis=0))


def split(rock: RockMesh, point_m: np.ndarray, normal: np.ndarray) -> list[RockMesh]:
    """The two convex pieces of `rock` on either side of a plane (or `rock` itself
    when the plane misses it or a piece would be degenerate)."""
    normal = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    signed = (rock.vertices - np.asarray(point_m, dtype=float)) @ normal
    edges = np.vstack(
        [rock.triangles[:, [0, 1]], rock.triangles[:, [1, 2]], rock.triangles[:, [2, 0]]]
    )
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    s_a, s_b = signed[edges[:, 0]], signed[edges[:, 1]]
    crossing = s_a * s_b < 0
    if not crossing.any():
        return [rock]
    a, b = edges[crossing, 0], edges[crossing, 1]
    weight = (s_a[crossing] / (s_a[crossing] - s_b[crossing]))[:, None]
    on_plane = rock.vertices[a] + weight * (rock.vertices[b] - rock.vertices[a])
    pieces = []
    for side in (signed <= 0, signed >= 0):
        try:
            pieces.append(convex_hull(np.vstack([rock.vertices[side], on_plane])))
        except ValueError:
            return [rock]
    return pieces
