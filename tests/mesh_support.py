"""Synthetic rock meshes (Open3D) the planning tests sample their clouds from."""

from __future__ import annotations

import numpy as np
import open3d as o3d

#: a 0.8 m profile: a plateau at 0.4 m on its low-x half, a slope up to 0.7 m on the other
SLOPED_PROFILE_XZ = ((0.0, 0.0), (0.8, 0.0), (0.8, 0.7), (0.4, 0.4), (0.0, 0.4))


def box(size_m, centre_xy=(0.0, 0.0), base_z: float = 0.0) -> o3d.geometry.TriangleMesh:
    """An axis-aligned box of `size_m` (x, y, z) centred on `centre_xy`, its base at `base_z`."""
    mesh = o3d.geometry.TriangleMesh.create_box(*size_m)
    return mesh.translate((centre_xy[0] - size_m[0] / 2, centre_xy[1] - size_m[1] / 2, base_z))


def prism(profile_xz, depth_m: float) -> o3d.geometry.TriangleMesh:
    """The polygon `profile_xz` (star-shaped from its first vertex) extruded along y from
    y = 0 to `depth_m`, faces outward."""
    n = len(profile_xz)
    front = [(x, 0.0, z) for x, z in profile_xz]
    back = [(x, depth_m, z) for x, z in profile_xz]
    triangles = []
    for i in range(n):
        j = (i + 1) % n
        triangles += [(i, n + j, j), (i, n + i, n + j)]
    for i in range(1, n - 1):
        triangles += [(0, i, i + 1), (n, n + i + 1, n + i)]
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array(front + back, dtype=float)),
        o3d.utility.Vector3iVector(np.array(triangles)),
    )
