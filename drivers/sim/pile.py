"""Stacking rocks into a pile: each rock falls straight down until it touches
the grate, the station floor or a rock already lying there.

A rigid drop without tipping is enough for what the cameras need (rocks on
bars and on each other, overlapping and occluding): the contact distance is
the shortest vertical gap between the falling rock and the support, measured
both ways with Open3D ray casts (down from the rock's surface samples, up from
the support's), so neither a rock corner nor a bar edge can pass through the
other. A vertical ray from inside the rock's footprint can only meet a mesh
whose footprint overlaps it, so the support scene holds only those.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import open3d as o3d

from drivers.sim.rocks import RockMesh

CONTACT_GAP_M = 0.001
_DOWN = np.array([0.0, 0.0, -1.0], dtype=np.float32)
_UP = np.array([0.0, 0.0, 1.0], dtype=np.float32)


def _scene(meshes: Sequence[RockMesh]) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(mesh.to_tensor_mesh())
    return scene


def _vertical_hits(
    scene: o3d.t.geometry.RaycastingScene, origins: np.ndarray, direction: np.ndarray
) -> np.ndarray:
    if len(origins) == 0:
        return np.empty(0)
    rays = np.empty((len(origins), 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = direction
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()


def drop_distance(
    rock: RockMesh,
    rock_samples: np.ndarray,
    support: o3d.t.geometry.RaycastingScene,
    support_samples: np.ndarray,
) -> float:
    """How far `rock` falls before touching the support (inf when nothing is below)."""
    down = _vertical_hits(support, rock_samples, _DOWN)
    lo, hi = rock.vertices[:, :2].min(axis=0), rock.vertices[:, :2].max(axis=0)
    below = support_samples[
        np.all((support_samples[:, :2] >= lo) & (support_samples[:, :2] <= hi), axis=1)
        & (support_samples[:, 2] < rock.vertices[:, 2].max())
    ]
    up = _vertical_hits(_scene([rock]), below, _UP)
    return float(min(down.min(initial=np.inf), up.min(initial=np.inf)))


class Pile:
    """The support a new rock can land on: fixed parts plus the rocks placed so far."""

    def __init__(self, fixed: Sequence[RockMesh], fixed_samples: np.ndarray) -> None:
        self._meshes: list[RockMesh] = []
        self._footprints: list[np.ndarray] = []  # per mesh: [[x, y] min, [x, y] max]
        #: per mesh: its surface samples (the fixed parts share `fixed_samples`)
        self._samples: list[np.ndarray | None] = []
        self._fixed_samples = np.asarray(fixed_samples, dtype=float)
        for mesh in fixed:
            self._add_mesh(mesh, None)

    def _add_mesh(self, mesh: RockMesh, samples: np.ndarray | None) -> None:
        self._meshes.append(mesh)
        self._footprints.append(np.array([mesh.vertices[:, :2].min(axis=0),
                                          mesh.vertices[:, :2].max(axis=0)]))
        self._samples.append(samples)

    def land(self, rock: RockMesh, samples: np.ndarray) -> tuple[RockMesh, np.ndarray] | None:
        """`rock` (and its samples) moved down until it rests on the pile; None when
        nothing is below it. The pile itself is unchanged (see `add`)."""
        lo, hi = rock.vertices[:, :2].min(axis=0), rock.vertices[:, :2].max(axis=0)
        footprints = np.array(self._footprints)
        under = np.flatnonzero(np.all(footprints[:, 0] <= hi, axis=1)
                               & np.all(footprints[:, 1] >= lo, axis=1))
        if under.size == 0:
            return None
        support_samples = np.vstack([self._fixed_samples] + [
            self._samples[i] for i in under if self._samples[i] is not None])
        distance = drop_distance(rock, samples, _scene([self._meshes[i] for i in under]),
                                 support_samples)
        if not np.isfinite(distance):
            return None
        offset = np.array([0.0, 0.0, -max(distance - CONTACT_GAP_M, 0.0)])
        return rock.translated(offset), samples + offset

    def add(self, rock: RockMesh, samples: np.ndarray) -> None:
        """Make a placed rock part of the support for the rocks that follow."""
        self._add_mesh(rock, np.asarray(samples, dtype=float))
