"""Plane fit by RANSAC (seed 000's surface normal), vectorized over all hypotheses.

Seed 000 fits the best plane to the points nearest the break point with
RANSAC, so that a chip, an edge or a neighbour's face among them does not
tilt the normal. Hypotheses are drawn from a fixed-seed generator so the same
input gives the same normal (plans must be reproducible offline).
"""

from __future__ import annotations

import functools

import numpy as np

#: hypotheses with a triangle area below this (square metres, doubled) are degenerate
_MIN_CROSS = 1e-9


def fit_plane(points_m: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through `points_m`: (unit normal with z >= 0, offset d), n.x + d = 0."""
    centre = np.array([column.mean() for column in points_m.T])  # faster than mean(axis=0)
    _, _, vt = np.linalg.svd(points_m - centre, full_matrices=False)
    normal = vt[-1]
    if normal[2] < 0:
        normal = -normal
    return normal, float(-normal @ centre)


@functools.cache
def _hypotheses(iterations: int, count: int, seed: int) -> np.ndarray:
    """Three distinct point indices (< count) per hypothesis, the same for the same arguments
    (cached: drawing them cost as much as testing them)."""
    rng = np.random.default_rng(seed)
    picks = np.argsort(rng.random((iterations, count)), axis=1)[:, :3]
    picks.flags.writeable = False
    return picks


def ransac_plane(
    points_m: np.ndarray, distance_m: float, iterations: int, seed: int = 0
) -> tuple[np.ndarray, float, np.ndarray]:
    """Best plane of `points_m` (K x 3, K >= 3): (unit normal, z >= 0; offset d; inlier mask).

    The plane with most points within `distance_m` wins, then it is refitted by
    least squares on its inliers.
    """
    if len(points_m) < 3:
        raise ValueError("a plane needs at least 3 points")
    picks = _hypotheses(iterations, len(points_m), seed)
    a, b, c = (np.take(points_m, picks[:, i], axis=0) for i in range(3))
    u, v = b - a, c - a
    normals = np.column_stack(  # u x v, column by column (np.cross is slow on small arrays)
        (
            u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1],
            u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
            u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0],
        )
    )
    lengths = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    usable = lengths > _MIN_CROSS
    if not usable.any():
        normal, offset = fit_plane(points_m)
        return normal, offset, np.ones(len(points_m), dtype=bool)
    normals = normals[usable] / lengths[usable, None]
    offsets = -np.einsum("ij,ij->i", normals, a[usable])
    distances = np.abs(points_m @ normals.T + offsets)  # K x hypotheses
    inliers = distances <= distance_m
    best = int(np.argmax(inliers.sum(axis=0)))
    mask = inliers[:, best]
    if mask.sum() >= 3:
        normal, offset = fit_plane(points_m[mask])
    else:
        normal, offset = normals[best], float(offsets[best])
        if normal[2] < 0:
            normal, offset = -normal, -offset
    return normal, offset, mask
