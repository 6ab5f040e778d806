"""The seed 002 geometric boulder segmenter, vectorized on a 20 mm voxel height map.

Stages (all parameters from `[pipeline.geometric]`, the seed's values by default):

1. Radius outlier removal: a point stays when at least `outlier_min_neighbors`
   other points lie within `outlier_radius_m`, counted on the voxel grid (the
   points of every voxel whose centre is within the radius). A voxel holding
   more than that many points keeps all of them without a look-up: its points
   are closer to each other than the radius.
2. Voxels (`voxel_m`): each grid column keeps its top voxel; the column's
   height is the mean z and its normal the mean normal of the points there.
   The sensors look down on the pile, so the top surface carries the
   information the merge condition uses, and neighbour search becomes array
   offsets instead of a KD-tree.
3. Seeds: columns whose normal z >= `seed_normal_z_min` (inclined surfaces
   dropped), local maxima within `seed_radius_m` in the plane (PCL
   LocalMaximum), ordered from the lowest to the highest; then all other
   columns from the highest to the lowest (seed 002, Algorithm 1's index list).
4. Seeded flood fill (Algorithm 1) with the merge condition of Algorithm 2,
   read as intended (the printed dot-product test is inverted): the current
   column c admits a neighbour n within `search_radius_m` (3D) when the angle
   between their normals is below `angle_threshold_deg` and n is lower than c
   (by `height_tolerance_m` slack) if c's normal z exceeds `normal_z_threshold`,
   else lower by `depth_threshold_m`. Because a column is claimed by the first
   index in that list from which it can be reached, the sequential fill equals
   "each column takes the smallest rank among the columns that reach it",
   which is computed by frontier-based min-label propagation over the edge list.
5. Post-processing: clusters whose bounding boxes overlap by more than
   `merge_overlap` of the smaller box, or touch with centroids closer than
   `merge_distance_m`, merge until none do; clusters of fewer than
   `min_cluster_points` columns are dropped.
6. Every input point takes its column's cluster (outliers: -1).
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from edge.config import Config, GeometricConfig
from edge.model import FusedCloud, Rock, Segmentation
from edge.perception.normals import kdtree_normals

_NO_LABEL = np.iinfo(np.int32).max



class GeometricSegmenter:
    """Seed 002 clustering of a fused world-frame cloud into boulders."""

    name = "geometric"

    def __init__(self, config: Config) -> None:
        self._params: GeometricConfig = config.pipeline.geometric
        self._fusion = config.fusion

    def segment(self, cloud: FusedCloud) -> Segmentation:
        """Labels per cloud point, rocks (largest first), normals, stage timings."""
        clock = _Clock()
        points = np.asarray(cloud.points_m, dtype=np.float64).reshape(-1, 3)
        normals = cloud.normals
        if normals is None or len(normals) != len(points):
            normals = kdtree_normals(points, self._fusion.normal_radius_m,
                                     self._fusion.normal_max_neighbors)
            clock.lap("normals")
        labels = np.full(len(points), -1, dtype=np.int32)
        finite = np.isfinite(points).all(axis=1)
        if not finite.any():
            return Segmentation(labels, [], normals, clock.done())
        p = self._params
        margin = int(math.ceil(max(p.outlier_radius_m, p.search_radius_m) / p.voxel_m))
        grid = _VoxelGrid(points, finite, p.voxel_m, margin)
        keep = grid.inliers(p.outlier_radius_m, p.outlier_min_neighbors)
        clock.lap("outliers")
        columns = _Columns(grid, points, normals, keep)
        clock.lap("voxels")
        ranks = columns.priority(p.seed_radius_m, p.seed_normal_z_min)
        clock.lap("seeds")
        roots = _flood_fill(columns, ranks, p)
        clock.lap("flood_fill")
        column_label = _post_process(columns, roots, p)
        clock.lap("post_process")
        point_column = columns.column_of_point
        labelled = point_column >= 0
        labels[labelled] = column_label[point_column[labelled]]
        rocks = rocks_from_labels(points, labels)
        clock.lap("labels")
        return Segmentation(labels, rocks, normals, clock.done())


class _Clock:
    """Stage timings in milliseconds, plus the total."""

    def __init__(self) -> None:
        self._start = self._last = time.perf_counter()
        self.timing_ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timing_ms[stage] = (now - self._last) * 1e3
        self._last = now

    def done(self) -> dict[str, float]:
        self.timing_ms["total"] = (time.perf_counter() - self._start) * 1e3
        return self.timing_ms


class _VoxelGrid:
    """Integer voxel coordinates of the finite points, with a `margin` of empty voxels
    on every side so that neighbour offsets never leave the grid."""

    def __init__(self, points: np.ndarray, finite: np.ndarray, voxel_m: float,
                 margin: int) -> None:
        self.voxel_m = voxel_m
        self.margin = margin
        self.index = np.flatnonzero(finite)
        xyz = points[self.index]
        self.origin = xyz.min(axis=0) - margin * voxel_m
        ijk = ((xyz - self.origin) / voxel_m).astype(np.int64)
        self.shape = tuple(int(n) for n in ijk.max(axis=0) + 1 + margin)
        self.ijk = ijk
        _, ny, nz = self.shape
        self.linear = (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]

    def inliers(self, radius_m: float, min_neighbors: int) -> np.ndarray:
        """Mask over `index`: points with enough neighbours within the radius."""
        if min_neighbors == 0:
            return np.ones(len(self.index), dtype=bool)
        nx, ny, nz = self.shape
        counts = np.bincount(self.linear, minlength=nx * ny * nz)
        keep = counts[self.linear] > min_neighbors  # own voxel suffices (module docstring)
        doubt = np.flatnonzero(~keep)
        if doubt.size == 0:
            return keep
        voxels, which = np.unique(self.linear[doubt], return_inverse=True)
        reach = min(radius_m / self.voxel_m, float(self.margin))
        span = int(math.floor(reach))
        step = np.array([(i * ny + j) * nz + k
                         for i in range(-span, span + 1)
                         for j in range(-span, span + 1)
                         for k in range(-span, span + 1)
                         if i * i + j * j + k * k <= reach * reach], dtype=np.int64)
        around = counts[voxels[:, None] + step[None, :]].sum(axis=1) - 1
        keep[doubt] = around[which] >= min_neighbors
        return keep


class _Columns:
    """The 2.5D height map: one entry per occupied grid column (its top voxel)."""

    def __init__(self, grid: _VoxelGrid, points: np.ndarray, normals: np.ndarray,
                 keep: np.ndarray) -> None:
        nx, ny, _ = grid.shape
        self.shape = (nx, ny)
        self.voxel_m = grid.voxel_m
        ijk = grid.ijk[keep]
        index = grid.index[keep]
        column = ijk[:, 0] * ny + ijk[:, 1]
        top = np.full(nx * ny, -1, dtype=np.int64)
        np.maximum.at(top, column, ijk[:, 2])
        occupied = np.flatnonzero(top >= 0)
        self.flat = occupied  # flat (ix * ny + iy) of each column
        compact = np.full(nx * ny, -1, dtype=np.int64)
        compact[occupied] = np.arange(len(occupied))
        self.compact = compact
        col = compact[column]
        at_top = ijk[:, 2] == top[column]
        count = np.bincount(col[at_top], minlength=len(occupied)).astype(np.float64)
        z = points[index, 2]
        self.height_m = np.bincount(col[at_top], weights=z[at_top],
                                    minlength=len(occupied)) / count
        normal = np.nan_to_num(normals[index[at_top]].astype(np.float64))
        summed = np.stack([np.bincount(col[at_top], weights=normal[:, axis],
                                       minlength=len(occupied)) for axis in range(3)], axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.normal = summed / np.linalg.norm(summed, axis=1, keepdims=True)
        self.ix, self.iy = np.divmod(occupied, ny)
        self.xy_m = (np.column_stack([self.ix, self.iy]) + 0.5) * grid.voxel_m + grid.origin[:2]
        self.column_of_point = np.full(len(points), -1, dtype=np.int64)
        self.column_of_point[index] = col

    def __len__(self) -> int:
        return len(self.flat)

    def priority(self, seed_radius_m: float, seed_normal_z_min: float) -> np.ndarray:
        """Rank of each column in Algorithm 1's index list (0 = processed first)."""
        nx, ny = self.shape
        upright = self.normal[:, 2] >= seed_normal_z_min  # NaN normals are not seeds
        image = np.full(nx * ny, -1e9, dtype=np.float32)
        image[self.flat[upright]] = self.height_m[upright]
        image = image.reshape(nx, ny)
        reach = int(math.floor(seed_radius_m / self.voxel_m))
        size = 2 * reach + 1
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        highest = cv2.dilate(image, disc, borderType=cv2.BORDER_CONSTANT,
                             borderValue=-1e9).reshape(-1)[self.flat]
        seed = upright & (self.height_m.astype(np.float32) >= highest)
        seeds = np.flatnonzero(seed)
        rest = np.flatnonzero(~seed)
        order = np.concatenate([seeds[np.argsort(self.height_m[seeds], kind="stable")],
                                rest[np.argsort(-self.height_m[rest], kind="stable")]])
        ranks = np.empty(len(self), dtype=np.int64)
        ranks[order] = np.arange(len(self))
        return ranks


def _edges(columns: _Columns, p: GeometricConfig) -> tuple[np.ndarray, np.ndarray]:
    """(source, target) column pairs where Algorithm 2 lets the source admit the target."""
    nx, ny = columns.shape
    voxel = columns.voxel_m
    reach = p.search_radius_m / voxel
    span = int(math.floor(reach))
    offsets = np.array([(i, j) for i in range(-span, span + 1) for j in range(-span, span + 1)
                        if (i or j) and i * i + j * j <= reach * reach], dtype=np.int64)
    if len(offsets) == 0:
        empty = np.empty(0, dtype=np.int64)
        return empty, empty
    padded = np.full((nx + 2 * span, ny + 2 * span), -1, dtype=np.int64)
    padded[span:span + nx, span:span + ny] = columns.compact.reshape(nx, ny)
    neighbour = padded[columns.ix[:, None] + span + offsets[None, :, 0],
                       columns.iy[:, None] + span + offsets[None, :, 1]]
    source = np.broadcast_to(np.arange(len(columns))[:, None], neighbour.shape)
    present = neighbour >= 0
    source, target = source[present], neighbour[present]
    planar_m2 = ((offsets[:, 0] ** 2 + offsets[:, 1] ** 2) * voxel * voxel)
    planar_m2 = np.broadcast_to(planar_m2[None, :], present.shape)[present]
    height = columns.height_m
    drop = height[source] - height[target]
    normal = columns.normal
    cosine = np.einsum("ij,ij->i", normal[source], normal[target])
    steep = ~(normal[source, 2] > p.normal_z_threshold)
    lower = np.where(steep, drop > p.depth_threshold_m, drop > -p.height_tolerance_m)
    admit = ((planar_m2 + drop * drop <= p.search_radius_m ** 2)
             & (cosine > math.cos(math.radians(p.angle_threshold_deg)))
             & lower)
    return source[admit], target[admit]


def _flood_fill(columns: _Columns, ranks: np.ndarray, p: GeometricConfig) -> np.ndarray:
    """Rank of the column whose cluster claims each column (its root)."""
    source, target = _edges(columns, p)
    order = np.argsort(source, kind="stable")
    source, target = source[order], target[order]
    starts = np.searchsorted(source, np.arange(len(columns) + 1))
    label = ranks.copy()
    frontier = np.arange(len(columns))
    while frontier.size:
        begin, count = starts[frontier], starts[frontier + 1] - starts[frontier]
        total = int(count.sum())
        if total == 0:
            break
        shift = np.repeat(begin - np.concatenate([[0], np.cumsum(count)[:-1]]), count)
        edge = shift + np.arange(total)
        src, dst = source[edge], target[edge]
        offered = label[src]
        better = offered < label[dst]
        if not better.any():
            break
        dst, offered = dst[better], offered[better]
        np.minimum.at(label, dst, offered)
        frontier = np.unique(dst)
    # Ranks -> column index of the root, so clusters can be named by a column.
    by_rank = np.empty(len(columns), dtype=np.int64)
    by_rank[ranks] = np.arange(len(columns))
    return by_rank[label]


def _post_process(columns: _Columns, roots: np.ndarray, p: GeometricConfig) -> np.ndarray:
    """Cluster index per column after the merges, -1 where the cluster is too small.

    Boxes are the clusters' top surfaces padded by half a voxel: the columns'
    lower points are the flanks seen from the side, and boxes down to the grate
    would make every pair of neighbours overlap in z.
    """
    _, member = np.unique(roots, return_inverse=True)
    voxel = columns.voxel_m
    cells = np.column_stack([columns.xy_m, columns.height_m])
    while True:
        count = int(member.max()) + 1
        lo = np.full((count, 3), np.inf)
        hi = np.full((count, 3), -np.inf)
        for axis in range(3):
            np.minimum.at(lo[:, axis], member, cells[:, axis] - voxel / 2)
            np.maximum.at(hi[:, axis], member, cells[:, axis] + voxel / 2)
        size = np.bincount(member, minlength=count).astype(np.float64)
        centroid = np.stack([np.bincount(member, weights=cells[:, axis], minlength=count)
                             for axis in range(3)], axis=1) / size[:, None]
        first, second = _x_overlaps(lo[:, 0], hi[:, 0])
        overlap = np.minimum(hi[first], hi[second]) - np.maximum(lo[first], lo[second])
        touch = (overlap >= 0).all(axis=1)
        first, second, overlap = first[touch], second[touch], overlap[touch]
        volume = np.prod(hi - lo, axis=1)
        shared = np.prod(overlap, axis=1)
        smaller = np.minimum(volume[first], volume[second])
        close = (np.linalg.norm(centroid[first] - centroid[second], axis=1)
                 < p.merge_distance_m)
        merge = (shared > p.merge_overlap * smaller) | close
        if not merge.any():
            break
        group = _components(count, first[merge], second[merge])
        _, renumbered = np.unique(group, return_inverse=True)
        member = renumbered[member]
    size = np.bincount(member)
    big = size >= p.min_cluster_points
    renumber = np.full(len(size), -1, dtype=np.int32)
    renumber[big] = np.arange(int(big.sum()), dtype=np.int32)
    return renumber[member]


def _x_overlaps(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i, j) of intervals that overlap, by sort and sweep: no C x C matrix."""
    order = np.argsort(lo, kind="stable")
    lo_sorted = lo[order]
    end = np.searchsorted(lo_sorted, hi[order], side="right")  # candidates: (k, end)
    start = np.arange(len(lo)) + 1
    count = np.maximum(end - start, 0)
    total = int(count.sum())
    left = np.repeat(np.arange(len(lo)), count)
    right = np.arange(total) - np.repeat(np.cumsum(count) - count, count) + start[left]
    return order[left], order[right]


def _components(count: int, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Connected components of `count` nodes joined by the edge pairs (min node label)."""
    label = np.arange(count)
    while True:
        low = np.minimum(label[first], label[second])
        new = label.copy()
        np.minimum.at(new, first, low)
        np.minimum.at(new, second, low)
        new = new[new]  # pointer jumping: a label is a node of the same component
        if np.array_equal(new, label):
            return label
        label = new


def rocks_from_labels(points: np.ndarray, labels: np.ndarray) -> list[Rock]:
    """One Rock per label, ordered largest first (labels are renumbered to match)."""
    valid = labels >= 0
    if not valid.any():
        return []
    count = np.bincount(labels[valid])
    order = np.argsort(-count, kind="stable")
    order = order[count[order] > 0]
    renumber = np.full(len(count), -1, dtype=np.int32)
    renumber[order] = np.arange(len(order), dtype=np.int32)
    labels[valid] = renumber[labels[valid]]
    members = np.flatnonzero(valid)
    # A stable sort of small integers is a radix sort in numpy: linear in the points.
    key = labels[members].astype(np.int16 if len(order) < 2**15 else np.int32)
    members = members[np.argsort(key, kind="stable")]
    bounds = np.concatenate([[0], np.cumsum(count[order])])
    xyz = points[members]
    low = np.minimum.reduceat(xyz, bounds[:-1], axis=0)
    high = np.maximum.reduceat(xyz, bounds[:-1], axis=0)
    mean = np.add.reduceat(xyz, bounds[:-1], axis=0) / np.diff(bounds)[:, None]
    return [Rock(id=rock, centroid_m=mean[rock], extent_m=high[rock] - low[rock],
                 n_points=int(bounds[rock + 1] - bounds[rock]),
                 point_indices=members[bounds[rock]:bounds[rock + 1]])
            for rock in range(len(order))]
