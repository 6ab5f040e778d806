"""Plane fit by RANSAC (Niu et al. 2019: the surface normal), vectorized over all hypotheses.

Niu et al. 2019 fit the best plane to the points nearest the break point with
RANSAC, so that a chip, an edge or a neighbour's face among them does not
tilt the normal. Hypotheses are drawn from a fixed-seed generator so the same
input gives the same normal (plans must be reproducible offline).
"""

from __future__ import annotations

import functools

import numba
import numpy as np

#: hypotheses with a triangle area below this (square metres, doubled) are degenerate
_MIN_CROSS = 1e-9

#: compiled loops (release the GIL, cached on disk)
_jit = numba.njit(cache=True, nogil=True)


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
    picks = np.argsort(rng.random((iterations, count)), axis=1)[:, :3].astype(np.int64)
    picks.flags.writeable = False
    return picks


@_jit
def _hypothesis_planes(points_m: np.ndarray, picks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The planes (unit normal, offset) through the three points of each hypothesis (`picks`,
    H x 3 indices), in order, without the degenerate ones (twice the triangle's area at most
    `_MIN_CROSS`). One compiled loop instead of a dozen small numpy steps."""
    normals = np.empty((picks.shape[0], 3))
    offsets = np.empty(picks.shape[0])
    usable = 0
    for hypothesis in range(picks.shape[0]):
        a = points_m[picks[hypothesis, 0]]
        b = points_m[picks[hypothesis, 1]]
        c = points_m[picks[hypothesis, 2]]
        u0, u1, u2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        v0, v1, v2 = c[0] - a[0], c[1] - a[1], c[2] - a[2]
        n0, n1, n2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0  # u x v
        # dot products summed as numpy's einsum sums 3 terms, (x0 y0 + x2 y2) + x1 y1
        length = np.sqrt((n0 * n0 + n2 * n2) + n1 * n1)
        if not length > _MIN_CROSS:
            continue
        n0, n1, n2 = n0 / length, n1 / length, n2 / length
        normals[usable, 0], normals[usable, 1], normals[usable, 2] = n0, n1, n2
        offsets[usable] = -((n0 * a[0] + n2 * a[2]) + n1 * a[1])
        usable += 1
    return normals[:usable], offsets[:usable]


def ransac_plane(
    points_m: np.ndarray, distance_m: float, iterations: int, seed: int = 0
) -> tuple[np.ndarray, float, np.ndarray]:
    """Best plane of `points_m` (K x 3, K >= 3): (unit normal, z >= 0; offset d; inlier mask).

    The plane with most points within `distance_m` wins, then it is refitted by
    least squares on its inliers.
    """
    if len(points_m) < 3:
        raise ValueError("a plane needs at least 3 points")
    points = np.ascontiguousarray(points_m, dtype=np.float64)
    normals, offsets = _hypothesis_planes(points, _hypotheses(iterations, len(points), seed))
    if not len(normals):
        normal, offset = fit_plane(points)
        return normal, offset, np.ones(len(points), dtype=bool)
    # K x hypotheses by numpy's matrix product (BLAS), as the inlier tests were tuned with:
    # a compiled loop rounds the distances differently and flips near-ties at distance_m
    distances = np.abs(points @ normals.T + offsets)
    inliers = distances <= distance_m
    best = int(np.argmax(inliers.sum(axis=0)))
    mask = inliers[:, best]
    if mask.sum() >= 3:
        normal, offset = fit_plane(np.compress(mask, points, axis=0))
    else:
        normal, offset = normals[best], float(offsets[best])
        if normal[2] < 0:
            normal, offset = -normal, -offset
    return normal, offset, mask
