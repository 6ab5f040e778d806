"""Rock centroids from instance masks mapped back to points, both ways of Kern et al. 2024.

V1: the points of all masks together are clustered by K-means (OpenCV) with K the number
of masks, started from the masks' own labels; the clusters become the rocks. V2 (the
default): each mask's points are a rock, its centroid the mean of the points that pass
statistical outlier removal (a point goes when its mean distance to its `neighbors`
nearest neighbours exceeds the mask's mean of those distances by `std_ratio` standard
deviations; Kern et al. chose 16 and 1). SOR runs on an even subset of at most
`max_points` points per mask: the centroid of a thousand points moves by well under a
millimetre for the rest, at a fraction of the neighbour searches.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from edge.model import Rock
from edge.perception.geometric import rocks_from_labels

KMEANS_ITERATIONS = 20
KMEANS_EPSILON_M = 1e-4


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
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m[members]))
            _, inliers = cloud.remove_statistical_outlier(nb_neighbors=neighbors,
                                                          std_ratio=std_ratio)
            if len(inliers):
                centroid = points_m[members[np.asarray(inliers)]].mean(axis=0)
        out.append(Rock(rock.id, centroid, rock.extent_m, rock.n_points, rock.point_indices))
    return out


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
