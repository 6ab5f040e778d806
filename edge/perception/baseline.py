"""The Open3D-only reference the benchmark compares against: 20 mm voxels,
statistical outlier removal, DBSCAN (the Euclidean clustering family that
Lampinen & Mattila 2021 benchmark as the weakest). Not a production pipeline; its fixed
parameters follow the paper's leaf size.
"""

from __future__ import annotations

import time

import numpy as np
import open3d as o3d

from edge.config import Config
from edge.model import FusedCloud, Segmentation
from edge.perception.geometric import rocks_from_labels

STATISTICAL_NEIGHBORS = 20
STATISTICAL_STD_RATIO = 2.0
DBSCAN_EPS_VOXELS = 2.5  # neighbour distance in leaf sizes (50 mm at 20 mm)
DBSCAN_MIN_POINTS = 10


class Open3DBaseline:
    """voxel_down_sample -> remove_statistical_outlier -> cluster_dbscan, labels carried
    back to every point by its nearest kept voxel (Open3D's nearest-neighbour search)."""

    name = "open3d-baseline"

    def __init__(self, config: Config) -> None:
        self._voxel_m = config.pipeline.geometric.voxel_m

    def segment(self, cloud: FusedCloud) -> Segmentation:
        started = time.perf_counter()
        points = np.asarray(cloud.points_m, dtype=np.float64)
        labels = np.full(len(points), -1, dtype=np.int32)
        if len(points):
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            down = pcd.voxel_down_sample(self._voxel_m)
            kept, _ = down.remove_statistical_outlier(STATISTICAL_NEIGHBORS,
                                                      STATISTICAL_STD_RATIO)
            if len(kept.points):
                voxel_labels = np.asarray(kept.cluster_dbscan(
                    eps=DBSCAN_EPS_VOXELS * self._voxel_m, min_points=DBSCAN_MIN_POINTS))
                search = o3d.core.nns.NearestNeighborSearch(
                    o3d.core.Tensor(np.asarray(kept.points)))
                search.knn_index()
                nearest, distance2 = search.knn_search(o3d.core.Tensor(points), 1)
                nearest = nearest.numpy().reshape(-1)
                near = distance2.numpy().reshape(-1) <= (2 * self._voxel_m) ** 2
                labels[near] = voxel_labels[nearest[near]]
        rocks = rocks_from_labels(points, labels)
        total_ms = (time.perf_counter() - started) * 1e3
        return Segmentation(labels, rocks, cloud.normals, {"total": total_ms})
