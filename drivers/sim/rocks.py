"""Procedural blasted rocks: angular convex polyhedra with broken flat faces.

Blasted ore is angular, not round: a rock here starts as a rough ellipsoid of
random surface points (long : intermediate : short about 1 : 0.6-0.95 :
0.35-0.7) and is then cut by two to four random fracture planes, which flatten
everything beyond them into broken faces. Its convex hull is the rock. A rock
lies on the face nearest its centre of mass, the one face it is always stable
on. The same plane cut (`split`) is how a struck boulder breaks into pieces.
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


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector `a` to unit vector `b` (Rodrigues)."""
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(a @ b)
    if sin < 1e-9:
        if cos > 0:
            return np.eye(3)
        other = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(a, other)
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    axis /= sin
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) * cos + sin * cross + (1 - cos) * np.outer(axis, axis)


def volume_centroid(rock: RockMesh) -> np.ndarray:
    """Centre of mass of the solid (uniform density), from its surface triangles."""
    corners = rock.vertices[rock.triangles]
    reference = rock.vertices.mean(axis=0)
    volumes = np.einsum("ij,ij->i", corners[:, 0] - reference,
                        np.cross(corners[:, 1] - reference, corners[:, 2] - reference))
    centres = (corners.sum(axis=1) + reference) / 4.0
    return (volumes[:, None] * centres).sum(axis=0) / volumes.sum()


def resting_rotation(rock: RockMesh, rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """How the rock lies on flat ground: on the face nearest its centre of mass (the
    face that is always stable), at a random yaw and a small random tilt (uneven
    support)."""
    centre = volume_centroid(rock)
    corners = rock.vertices[rock.triangles]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    outward = np.einsum("ij,ij->i", normals, corners.mean(axis=1) - centre)
    normals[outward < 0] *= -1
    distance = np.einsum("ij,ij->i", normals, corners[:, 0] - centre)
    down = _rotation_between(normals[int(np.argmin(distance))], np.array([0.0, 0.0, -1.0]))
    yaw = rng.uniform(0, 2 * np.pi)
    yaw_matrix = np.array(
        [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    )
    tilt_direction = rng.uniform(0, 2 * np.pi)
    tilt = np.radians(rng.uniform(0, max_tilt_deg))
    tilted = np.array([np.sin(tilt) * np.cos(tilt_direction),
                       np.sin(tilt) * np.sin(tilt_direction), -np.cos(tilt)])
    return _rotation_between(np.array([0.0, 0.0, -1.0]), tilted) @ yaw_matrix @ down


def make_rock(rng: np.random.Generator, size_m: float, *, max_tilt_deg: float = 5.0) -> RockMesh:
    """One angular rock of longest dimension about `size_m`, lying on its most stable
    face, centred at the origin."""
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
    rock = convex_hull(points)
    points = rock.vertices @ resting_rotation(rock, rng, max_tilt_deg).T
    return RockMesh(points - points.mean(axis=0), rock.triangles)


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
