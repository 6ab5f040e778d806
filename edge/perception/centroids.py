"""Rock centroids from instance masks mapped back to points: both ways of Kern et al. 2024,
and the plain mean.

V1: the points of all masks together are clustered by K-means (OpenCV) with K the number
of masks, started from the masks' own labels; the clusters become the rocks. V2: each
mask's points are a rock, its centroid the mean of the points that pass
statistical outlier removal (a point goes when its mean distance to its `neighbors`
nearest neighbours exceeds the mask's mean of those distances by `std_ratio` standard
deviations; Kern et al. chose 16 and 1; `sor_inliers`, compiled). SOR runs on an even
subset of at most `max_points` points per mask, which bounds its cost per rock.

Mean (`rocks_mean`, the default of `[pipeline.bev] centroids`): V2 without the outlier
removal. SOR drops the points of sparse neighbourhoods, and on a ToF pile those are
mostly real points, a flank seen at a grazing angle or by one sensor only, so it moves
the centroid towards the densely seen top; the masks' edges are refined in 3-D
(`mask_refine`) before, which is what SOR was there to clean. The figures (tuning
seeds) are in docs/learned.md.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

from edge.model import Rock
from edge.perception.cells import cell_index
from edge.perception.geometric import rocks_from_labels

#: SOR's neighbour search cell: blaze points on the grate lie 5-10 mm apart, so the 27
#: cells around a point hold more than 16 neighbours, at about a hundred distances
SOR_CELL_M = 0.02
KMEANS_ITERATIONS = 20
KMEANS_EPSILON_M = 1e-4


def rocks_mean(points_m: np.ndarray, labels: np.ndarray) -> list[Rock]:
    """One rock per label (renumbered largest first in place), the mean of its points."""
    return rocks_from_labels(points_m, labels)


def rocks_v2(points_m: np.ndarray, labels: np.ndarray, *, neighbors: int, std_ratio: float,
             max_points: int) -> list[Rock]:
    """V2: one rock per label (renumbered largest first in place), SOR centroids."""
    rocks = rocks_from_labels(points_m, labels)
    out = []
    for rock in rocks:
        members = rock.point_indices
        if len(members) > max_points:
            members = members[np.linspace(0, len(members) - 1, max_points).astype(np.int64)]
        centroid = rock.centroid_m
        if len(members) > neighbors + 1:
            subset = np.ascontiguousarray(points_m[members], dtype=np.float64)
            keep = sor_inliers(subset, neighbors, std_ratio, SOR_CELL_M)
            if keep.any():
                centroid = subset[keep].mean(axis=0)
        out.append(Rock(rock.id, centroid, rock.extent_m, rock.n_points, rock.point_indices))
    return out


@numba.njit(cache=True, nogil=True)
def sor_inliers(points: np.ndarray, neighbors: int, std_ratio: float, cell_m: float
                ) -> np.ndarray:  # pragma: no cover - compiled
    """Statistical outlier removal (PCL's, Open3D's): a point is an outlier when its mean
    distance to its `neighbors` nearest points exceeds the mean of that over all points
    by `std_ratio` standard deviations. Neighbours are searched in the 3 x 3 x 3 cells
    of `cell_m` around a point (a denser neighbourhood than that is what SOR keeps; a
    point with fewer candidates there averages what it has, and one with none is an
    outlier). Open3D's version took 0.1-1 s per frame set on these machines. Each
    cell's points are found through a table over the points' bounding box in cells (one
    rock's: some 10^4-10^5 entries)."""
    n = points.shape[0]
    cells, dims = cell_index(points, cell_m)
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    order = np.argsort(keys)
    # where each cell's points start in `order` (a cell's are those up to the next
    # cell's start): a lookup per neighbouring cell, not a binary search (27 a point
    # were most of SOR's time)
    first = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    for i in range(n):
        first[keys[i] + 1] += 1
    for k in range(1, first.shape[0]):
        first[k] += first[k - 1]
    mean_distance = np.empty(n)
    best = np.empty(neighbors)
    for i in range(n):
        found = 0
        worst = 0.0  # the largest of the `neighbors` best so far, once there are that many
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    cx, cy, cz = cells[i, 0] + dx, cells[i, 1] + dy, cells[i, 2] + dz
                    if cx < 0 or cy < 0 or cz < 0 or cx >= dims[0] or cy >= dims[1] \
                            or cz >= dims[2]:
                        continue
                    key = (cx * dims[1] + cy) * dims[2] + cz
                    for at in range(first[key], first[key + 1]):
                        j = order[at]
                        if j == i:
                            continue
                        d = np.sqrt((points[i, 0] - points[j, 0]) ** 2
                                    + (points[i, 1] - points[j, 1]) ** 2
                                    + (points[i, 2] - points[j, 2]) ** 2)
                        if found < neighbors:
                            best[found] = d
                            found += 1
                            if found == neighbors:
                                worst = best.max()
                        elif d < worst:
                            best[np.argmax(best)] = d
                            worst = best.max()
        mean_distance[i] = best[:found].mean() if found else np.inf
    finite = mean_distance[np.isfinite(mean_distance)]
    if finite.shape[0] == 0:
        return np.zeros(n, dtype=np.bool_)
    limit = finite.mean() + std_ratio * finite.std()
    return mean_distance <= limit


def rocks_v1(points_m: np.ndarray, labels: np.ndarray) -> list[Rock]:
    """V1: K-means over all mask points with K = the number of masks (labels rewritten
    in place to the clusters, then renumbered largest first); centroids are the means."""
    chosen = np.flatnonzero(labels >= 0)
    count = int(labels.max()) + 1 if len(chosen) else 0
    if count >= 2 and len(chosen) > count:
        data = np.ascontiguousarray(points_m[chosen], dtype=np.float32)
        start = np.ascontiguousarray(labels[chosen], dtype=np.int32).reshape(-1, 1)
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, KMEANS_ITERATIONS,
                    KMEANS_EPSILON_M)
        _, clusters, _ = cv2.kmeans(data, count, start, criteria, 1,
                                    cv2.KMEANS_USE_INITIAL_LABELS)
        labels[chosen] = clusters.reshape(-1)
    return rocks_from_labels(points_m, labels)
