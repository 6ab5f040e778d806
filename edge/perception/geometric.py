"""The Lampinen & Mattila 2021 geometric boulder segmenter on the 20 mm voxel grid.

Stages (all parameters from `[pipeline.geometric]`, the paper's values by default):

1. Radius outlier removal: a point stays when at least `outlier_min_neighbors`
   other points lie within `outlier_radius_m`, counted on the voxel grid (the
   points of every voxel whose centre is within the radius). A voxel holding
   more than that many points keeps all of them without a look-up: its points
   are closer to each other than the radius.
2. Voxels (`voxel_m`): one node per occupied voxel, at the centroid and with the
   mean normal of its inlier points (PCL VoxelGrid); a cloud without normals (a file,
   ToF frames by default) gets them fitted on the voxel grid (`_Voxels.surface_normals`).
   A dense index over the grid turns the neighbour search into array offsets instead
   of a KD-tree.
3. Seeds: voxels whose normal z >= `seed_normal_z_min` (inclined surfaces
   dropped), local maxima within `seed_radius_m` in the plane (PCL
   LocalMaximum), ordered from the lowest to the highest; then all other voxels
   from the highest to the lowest (Lampinen & Mattila 2021, Algorithm 1's index list). Beyond
   the paper (`seed_plane_margin_m`, inf = the paper's rule): outside the 3 x 3 columns around a
   voxel, a higher voxel suppresses it only when it lies at most that margin above
   the voxel's tangent plane (and, `seed_plane_mutual`, the voxel at most that margin
   above the higher one's), so a rock stacked on or against a boulder does not take
   the boulder's seed away.
4. Seeded flood fill (Algorithm 1) with the merge condition of Algorithm 2,
   read as intended (the printed dot-product test is inverted): the current
   voxel c admits a neighbour n within `search_radius_m` when the angle between
   their normals is below `angle_threshold_deg` and n is lower than c (with
   `height_tolerance_m` of slack) if c's normal z exceeds `normal_z_threshold`,
   else lower by `depth_threshold_m`. Not in the paper: nor across a concave bend,
   where the two normals turn towards each other by more than
   `fill_concavity_deg` (the valley between touching boulders, which the
   angle test alone lets the fill run down through), nor onto a voxel whose
   normal and the cluster's seed voxel's turn towards each other by more than
   `fill_seed_concavity_deg` (a convex boulder lies below every tangent plane of
   its own, so a voxel in the seed voxel's concave outlook is another rock's, even
   where the smoothed normals of a shallow seam let the step-by-step test pass).
   Run as the literal, sequential Algorithm 1 (compiled: `geometric_kernels.seeded_flood_fill`),
   breadth-first over adjacency lists of the voxels within the search radius.
5. Post-processing: clusters whose bounding boxes overlap by more than
   `merge_overlap` of the smaller box, or touch with centroids closer than
   `merge_distance_m`, merge pairwise (each round a cluster joins only its best
   partner) until none do; clusters of fewer than `min_cluster_points` voxels
   are dropped. Beyond the paper (both switchable back to it): a merge also needs
   a common boundary that is not mostly a concave valley (`merge_max_concave`,
   `convexity_tolerance_deg`), and clusters under `min_cluster_points` are
   fragments that skip the merges and join the nearest kept cluster voxel by
   voxel (`fragment_rounds`); only those that touch none are dropped. Clusters
   sharing a long (`merge_min_contacts`), nearly valley-free
   (`merge_seam_max_concave`) seam merge even where the box rules would not; the
   centroid-distance rule needs a seam of `merge_distance_min_contacts` pairs.
   With voxel normals, last, a concave rock's lobes join along a long seam whose
   voxels kept their normals and that runs below the larger lobe's top
   (`edge.perception.lobes`, `lobe_min_seam_ratio`).
6. Every input point takes its voxel's cluster (outliers: -1).
"""

from __future__ import annotations

import functools
import math
import threading
import time

import cv2
import numpy as np

from edge.config import Config, GeometricConfig
from edge.model import FILE_SENSORS, FusedCloud, Rock, Segmentation
from edge.perception import geometric_kernels as kernels
from edge.perception import lobes, node_ranges

#: boxes no side of which is longer than this many voxels are paired by grid buckets
SMALL_BOX_VOXELS = 4
#: a voxel normal needs this many occupied voxels within the normal radius (a plane's
#: worth: fewer are a speck of dust or a flying pixel)
NORMAL_MIN_VOXELS = 4
#: the dense per-voxel arrays cost 8 bytes per cell: refuse grids beyond ~0.3 GB
MAX_GRID_CELLS = 40_000_000


class GeometricSegmenter:
    """Lampinen & Mattila 2021 clustering of a fused world-frame cloud into boulders."""

    name = "geometric"

    def __init__(self, config: Config) -> None:
        self._params: GeometricConfig = config.pipeline.geometric
        self._fusion = config.fusion
        #: the per-voxel loops on `threads` threads (`node_ranges`)
        self._ranges = node_ranges.shared(self._params.threads)
        #: the buffers every call reuses, one call at a time (`_Workspace`)
        self.workspace = _Workspace()
        self._one_call = threading.Lock()

    def segment(self, cloud: FusedCloud) -> Segmentation:
        """Labels per cloud point, rocks (largest first), normals, stage timings. Calls
        from several threads take turns (they share the segmenter's `workspace`)."""
        with self._one_call:
            return self._segment(cloud)

    def _segment(self, cloud: FusedCloud) -> Segmentation:
        clock = _Clock()
        points = np.asarray(cloud.points_m, dtype=np.float64).reshape(-1, 3)
        normals = cloud.normals
        if normals is not None and len(normals) != len(points):
            normals = None
        labels = np.full(len(points), -1, dtype=np.int32)
        low, high, finite = kernels.finite_bounds(points)
        if finite == 0:  # NaN/inf anywhere in every row
            if normals is None:
                normals = np.full((len(points), 3), np.nan, dtype=np.float32)
            return Segmentation(labels, [], normals, clock.done())
        p = self._params
        margin = int(math.ceil(max(p.outlier_radius_m, p.search_radius_m,
                                   self._fusion.normal_radius_m) / p.voxel_m))
        grid = _VoxelGrid(points, (low, high), p.voxel_m, margin, self.workspace)
        grid.inliers(p.outlier_radius_m, p.outlier_min_neighbors)
        clock.lap("outliers")
        voxels = _Voxels(grid, points, normals, self._ranges)
        clock.lap("voxels")
        image_normals = normals is not None
        if normals is None:  # a file, or ToF frames (`voxel_normals`): on the voxel grid
            fusion = self._fusion
            noise_m = (fusion.normal_noise_m if cloud.sensors == FILE_SENSORS
                       else fusion.frame_normal_noise_m)
            voxels.surface_normals(fusion.normal_radius_m, fusion.normal_max_variation,
                                   noise_m)
            normals = voxels.point_normals()
            clock.lap("normals")
        order = voxels.priority(p.seed_radius_m, p.seed_normal_z_min,
                                p.seed_plane_margin_m,
                                p.seed_plane_mutual)
        clock.lap("seeds")
        voxels.neighbours(p.search_radius_m)
        roots = voxels.flood_fill(order, p)
        clock.lap("flood_fill")
        voxel_label = _post_process(voxels, roots, p, voxels.contacts, image_normals)
        if not image_normals and math.isfinite(p.lobe_min_seam_ratio):
            voxel_label = lobes.merge_lobes(
                voxel_label, *voxels.contacts, np.isnan(voxels.normal[:, 0]),
                voxels.position_m[:, 2], p.lobe_max_creased, p.lobe_min_seam_ratio,
                p.lobe_min_seam_depth_m, p.lobe_max_seam_depth_m)
        clock.lap("post_process")
        node = voxels.node_of_point
        labelled = node >= 0
        labels[labelled] = voxel_label[node[labelled]]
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


class _Workspace:
    """The buffers a segmenter's calls reuse: the dense per-voxel arrays of the grid
    (`_VoxelGrid`) and what the per-voxel loops that `node_ranges` spreads over threads
    write (`_Voxels.surface_normals`, `_Voxels.neighbours`), their scratch included.

    Allocated by the calling thread, grown only when a cloud needs more room than any
    before (to exactly that), never shrunk: a helper thread allocates nothing, and once
    the largest cloud has been seen (the service's warm-up segments a worst-case frame
    set: `edge.warm_up`) nothing here grows again. Each getter hands out a prefix view,
    reset where its contract says so; one call at a time (`GeometricSegmenter.segment`)."""

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def capacity(self) -> dict[str, int]:
        """Elements each buffer holds (what a test or the warm-up reads)."""
        return {name: buffer.size for name, buffer in self._buffers.items()}

    def array(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """The `shape` prefix of buffer `name` (contents left from the last call)."""
        size = math.prod(shape)
        buffer = self._buffers.get(name)
        if buffer is None or buffer.size < size or buffer.dtype != dtype:
            buffer = np.empty(size, dtype=dtype)
            self._buffers[name] = buffer
        return buffer[:size].reshape(shape)

    def filled(self, name: str, shape: tuple[int, ...], dtype: type,
               value: float) -> np.ndarray:
        """`array`, every element set to `value`."""
        view = self.array(name, shape, dtype)
        view.fill(value)
        return view


class _VoxelGrid:
    """Integer voxel coordinates of the finite points, with a `margin` of empty voxels
    on every side so that neighbour offsets never leave the grid. `bounds`: the finite
    points' per-axis (minimum, maximum), `geometric_kernels.finite_bounds`; the dense
    arrays live in `workspace` (default: one of its own)."""

    def __init__(self, points: np.ndarray, bounds: tuple[np.ndarray, np.ndarray],
                 voxel_m: float, margin: int, workspace: _Workspace | None = None) -> None:
        self.workspace = _Workspace() if workspace is None else workspace
        self.voxel_m = voxel_m
        self.margin = margin
        low, high = bounds
        self.origin = low - margin * voxel_m
        top = ((high - self.origin) / voxel_m).astype(np.int64)
        self.shape = tuple(int(top[axis]) + 1 + margin for axis in range(3))
        nx, ny, nz = self.shape
        if nx * ny * nz > MAX_GRID_CELLS:
            span = high - low
            raise ValueError(
                f"geometric: the cloud spans {span[0]:.1f} x {span[1]:.1f} x {span[2]:.1f} m, "
                f"too large for {voxel_m} m voxels; crop it ([site.grate], "
                f"fusion.max_height_m) or raise pipeline.geometric.voxel_m")
        cells = nx * ny * nz
        self.counts = self.workspace.filled("counts", (cells,), np.int32, 0)  # points per voxel
        self.index, self.linear = kernels.bin_points(points, self.origin, voxel_m, ny, nz,
                                                     self.counts)

    def offsets(self, radius_m: float, half: bool = False,
                nearest_first: bool = False) -> np.ndarray:
        """Linear offsets of the voxels whose grid distance is within the radius (at most
        the margin), in (i, j, k) order; `half`: only those after (0, 0, 0), each
        neighbour pair once; `nearest_first`: ordered by grid distance instead (a search
        that may stop early looks at the likeliest cells first)."""
        _, ny, nz = self.shape
        ball = _ball(min(radius_m / self.voxel_m, float(self.margin)), half)
        if nearest_first:
            ball = ball[np.argsort((ball ** 2).sum(axis=1), kind="stable")]
        return (ball[:, 0] * ny + ball[:, 1]) * nz + ball[:, 2]

    def inliers(self, radius_m: float, min_neighbors: int) -> np.ndarray:
        """Mask over `index`: points with enough neighbours within the radius. The verdict
        is per voxel; `counts` of rejected voxels are set to zero."""
        verdict = self.workspace.filled("verdict", (len(self.counts),), np.int8, 0)
        return kernels.radius_inliers(self.linear, self.counts,
                                      self.offsets(radius_m, nearest_first=True),
                                      min_neighbors, verdict)


@functools.lru_cache(maxsize=8)
def _ball(reach: float, half: bool) -> np.ndarray:
    """(i, j, k) grid steps (K x 3) within `reach` cells, in (i, j, k) order; `half`:
    only those after (0, 0, 0). Cached: the radii are the config's, the same every cloud."""
    span = int(math.floor(reach))
    steps = [(i, j, k) for i in range(-span, span + 1) for j in range(-span, span + 1)
             for k in range(-span, span + 1) if i * i + j * j + k * k <= reach * reach
             and (not half or (i, j, k) > (0, 0, 0))]
    ball = np.array(steps, dtype=np.int64).reshape(-1, 3)
    ball.flags.writeable = False
    return ball


class _Voxels:
    """The voxel-grid cloud the clustering works on: one node per occupied voxel (centroid
    and mean normal of its inlier points), with a dense index for neighbour offsets."""

    def __init__(self, grid: _VoxelGrid, points: np.ndarray, normals: np.ndarray,
                 ranges: node_ranges.NodeRanges | None = None) -> None:
        self.grid = grid
        self.workspace = grid.workspace
        self.ranges = node_ranges.shared(1) if ranges is None else ranges
        self.voxel_m = grid.voxel_m
        self.grid_shape = grid.shape
        self.compact = self.workspace.filled("compact", (len(grid.counts),), np.int32, -1)
        self.linear, node = kernels.voxel_nodes(grid.linear, grid.counts, self.compact)
        given = (np.zeros((len(points), 3), dtype=np.float32) if normals is None
                 else np.asarray(normals, dtype=np.float32))
        self.position_m, self.normal = kernels.voxel_means(points, given, grid.index, node,
                                                           len(self.linear))
        # One contiguous float32 row per axis for the neighbour tests.
        self.position32 = np.ascontiguousarray(self.position_m.T, dtype=np.float32)
        self.normal32 = np.ascontiguousarray(self.normal.T, dtype=np.float32)
        self.unmasked_normal = self.normal  # before surface_normals' variation test
        self.column = self.linear // grid.shape[2]  # flat (ix * ny + iy) of the grid column
        self.node_of_point = np.full(len(points), -1, dtype=np.int64)
        self.node_of_point[grid.index] = node

    def __len__(self) -> int:
        return len(self.linear)

    def surface_normals(self, radius_m: float, max_variation: float, noise_m: float) -> None:
        """Voxel normals from the voxel grid itself, for a cloud that came without any
        (a file, or ToF frames: `pipeline.geometric.voxel_normals`): the least principal
        axis of the voxel centroids within `radius_m`,
        weighted by their inlier counts (`kernels.voxel_normals`). Where the voxels
        around a voxel leave their plane by more than `max_variation` (surface
        variation: a bend over a rock's rim, a step down between two rocks) the voxel
        gets no normal, as image normals get none across a depth edge, so the fill does
        not run from one rock onto the next (`point_normals` has them per point).

        Per voxel, not per point: one 3 x 3 covariance per voxel, where Open3D's
        estimate_normals searches a KD-tree per cropped point (0.1-0.45 s on a
        600 000-point fused cloud). On ToF frames too, in place of their 5 x 5 image
        normals: fitted over 50 mm they bend smoothly through the hollows and waists of
        one boulder, where the image normals' seams there read as valleys and left a
        piece of it in another cluster (tuning seeds 2, 3, 5, 7 of the varied simulator,
        frame path: one-to-one 711 -> 712 / 711 -> 715 of 724, clean / dust 0.03, mean
        XY error 14.1 -> 9.4 mm)."""
        terms = kernels.voxel_terms(self.position_m,
                                    self.grid.counts[self.linear].astype(np.float64))
        space = self.workspace
        estimated = space.array("normals", (len(self), 3), np.float32)
        variation = space.array("variation", (len(self),), np.float32)
        steps = self.grid.offsets(radius_m)
        parts = self.ranges.parts(len(self))
        around = space.array("around", (parts, len(steps)), np.int64)
        moments = space.array("moments", (parts, 3, 3), np.float64)
        summed = space.array("summed", (parts, 10), np.float64)
        self.ranges.run(lambda part, first, last: kernels.voxel_normals(
            self.linear, self.compact, steps, terms, NORMAL_MIN_VOXELS, noise_m ** 2, first,
            last, estimated, variation, around, moments, summed, part),
            len(self))
        normal = estimated.astype(np.float64)
        self.unmasked_normal = normal.copy()
        if max_variation < 1.0:
            normal[variation > max_variation] = np.nan
        self.normal = normal
        self.normal32 = np.ascontiguousarray(normal.T, dtype=np.float32)

    def point_normals(self) -> np.ndarray:
        """Each point's voxel normal (NaN for outliers and masked voxels): what the
        planner's flat patches read for a cloud that came without normals."""
        # node -1 (an outlier) takes the NaN row appended last
        table = np.vstack([self.normal.astype(np.float32), np.full((1, 3), np.nan, np.float32)])
        return table[self.node_of_point]

    def priority(self, seed_radius_m: float, seed_normal_z_min: float,
                 plane_margin_m: float = math.inf, mutual: bool = False) -> np.ndarray:
        """Algorithm 1's index list: the voxels in the order the fill takes them.

        With a finite `plane_margin_m`, a higher upright voxel within the radius
        keeps a voxel from being a seed only when it lies at most that far above the
        voxel's tangent plane (`mutual`: and the voxel at most that far above its own;
        `_unshadowed_seeds`)."""
        nx, ny, _ = self.grid_shape
        height = self.position_m[:, 2]
        upright = self.normal[:, 2] >= seed_normal_z_min  # NaN normals are not seeds
        image = np.full(nx * ny, -1e9, dtype=np.float32)
        np.maximum.at(image, self.column[upright], height[upright].astype(np.float32))
        reach = int(math.floor(seed_radius_m / self.voxel_m))
        size = 2 * reach + 1
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        highest = cv2.dilate(image.reshape(nx, ny), disc, borderType=cv2.BORDER_CONSTANT,
                             borderValue=-1e9).reshape(-1)[self.column]
        seed = upright & (height.astype(np.float32) >= highest)
        if math.isfinite(plane_margin_m):
            seed[_unshadowed_seeds(self, upright & ~seed, upright, disc, plane_margin_m,
                                   mutual)] = True
        seeds = np.flatnonzero(seed)
        rest = np.flatnonzero(~seed)
        return np.concatenate([seeds[np.argsort(height[seeds], kind="stable")],
                               rest[np.argsort(-height[rest], kind="stable")]])

    def neighbours(self, radius_m: float) -> None:
        """Pairs of voxels whose centroids are within the radius: `contacts` (each pair
        once) and the adjacency lists (`start`, `adjacent`) the flood fill walks."""
        steps = self.grid.offsets(radius_m, half=True)
        room = len(self) * len(steps)  # every node's every step: the most there can be
        found_first = self.workspace.array("pair_first", (room,), np.int32)
        found_second = self.workspace.array("pair_second", (room,), np.int32)
        # per range: (its first node, pairs found), written by whichever thread ran it
        found = self.workspace.filled("pairs_found", (self.ranges.parts(len(self)), 2),
                                      np.int64, 0)
        radius2 = np.float32(radius_m ** 2)

        def pairs(part: int, first_node: int, last_node: int) -> None:
            found[part, 0] = first_node
            found[part, 1] = kernels.neighbour_pairs(
                self.linear, self.compact, steps, self.position32, radius2, first_node,
                last_node, found_first, found_second)

        self.ranges.run(pairs, len(self))
        kept = [slice(int(start) * len(steps), int(start) * len(steps) + int(count))
                for start, count in found]
        first = np.concatenate([found_first[part] for part in kept])
        second = np.concatenate([found_second[part] for part in kept])
        self.start, self.adjacent = kernels.adjacency(first, second, len(self))
        self.contacts = (first, second)

    def flood_fill(self, order: np.ndarray, p: GeometricConfig) -> np.ndarray:
        """Index of the voxel whose cluster claims each voxel (its root): Algorithm 1 in
        the `order` of `priority` over the `neighbours` lists, Algorithm 2's merge condition
        read as intended (module docstring), and no step across a concave bend of more
        than `fill_concavity_deg` between neighbours or `fill_seed_concavity_deg`
        between the candidate and the cluster's seed."""
        concave = (2.0 * math.sin(math.radians(p.fill_concavity_deg) / 2)
                   if p.fill_concavity_deg < 180 else -1.0)
        return kernels.seeded_flood_fill(
            order, self.start, self.adjacent, self.position32, self.normal32,
            np.float32(2.0 - 2.0 * math.cos(math.radians(p.angle_threshold_deg))),
            np.float32(concave), np.float32(p.normal_z_threshold),
            np.float32(p.depth_threshold_m), np.float32(p.height_tolerance_m),
            np.float32(2.0 * math.sin(math.radians(p.fill_seed_concavity_deg) / 2)
                       if p.fill_seed_concavity_deg < 180 else -1.0))


def _unshadowed_seeds(voxels: _Voxels, candidate: np.ndarray, upright: np.ndarray,
                      disc: np.ndarray, margin_m: float, mutual: bool = False) -> np.ndarray:
    """Voxels among `candidate` that are the highest upright voxel of the 3 x 3 grid
    columns around them and that no higher upright voxel in the rest of the `disc` of
    columns suppresses, where only one at most `margin_m` above the candidate's
    tangent plane suppresses and, with `mutual`, only one whose own tangent plane the
    candidate lies at most `margin_m` above.

    A convex boulder lies below the tangent plane at every point of its surface, so a
    higher voxel well above that plane belongs to something else: a rock stacked on or
    leaning against this one. The local-maximum test of Lampinen & Mattila 2021 lets
    such a neighbour take the lower boulder's seed away, and the neighbour's fill then
    runs down onto the seedless boulder. Next to the candidate (3 x 3 columns) the
    plain test stays: a voxel in the valley between two rocks, whose normal is mixed,
    is no seed. Compared, as the local-maximum test does, with the highest upright
    voxel of each column.

    Two voxels of one convex surface each lie below the other's tangent plane; one
    plane alone passes a neighbour's flank that slopes down towards a flat top at about
    its height (it lies on the top's plane, while the top lies far above the flank's).
    `mutual` asks both (tuning seed 223 scene 7: a slab's flank 0-7 mm higher, on the
    faceted rock's flat top's plane, the top 53-72 mm above the flank voxels' planes,
    took the rock's seed, and the slab's fill ran down over the whole rock).
    """
    nx, ny, _ = voxels.grid_shape
    reach = disc.shape[0] // 2
    di, dj = np.nonzero(disc)
    di, dj = di - reach, dj - reach
    inner = (np.abs(di) <= 1) & (np.abs(dj) <= 1)
    keep = kernels.unshadowed_seeds(
        np.flatnonzero(candidate), np.flatnonzero(upright), voxels.column, voxels.position_m,
        voxels.normal, nx, ny, di[inner], dj[inner], di[~inner], dj[~inner], margin_m,
        mutual)
    return np.flatnonzero(keep)


def _post_process(voxels: _Voxels, roots: np.ndarray, p: GeometricConfig,
                  contacts: tuple[np.ndarray, np.ndarray], image_normals: bool
                  ) -> np.ndarray:
    """Cluster index per voxel after the merges, -1 where the cluster is too small.
    `image_normals`: the voxels' normals came with the cloud (organized frames), so their
    seams' pairs vote in the convex-lead rule (`_merge_clusters`).

    With `fragment_rounds` 0 this is the paper's rule: every cluster takes part in the box
    merges and those still under `min_cluster_points` are dropped. Otherwise the
    clusters under `min_cluster_points` (rims whose normals were dropped at a depth
    edge, dust, slivers) are fragments: they take no part in the merges and each of
    their voxels joins the nearest voxel of a kept cluster within `search_radius_m`,
    over at most `fragment_rounds` rounds, so that a boulder's rim stays with it
    instead of being dropped or dragging a neighbour's box into a merge.
    """
    member = _dense(roots)
    size = np.bincount(member)
    first, second = contacts
    if p.fragment_rounds == 0:
        label = _merge(voxels.position_m, voxels.normal, member, first, second,
                       voxels.voxel_m, p, np.isfinite(voxels.normal[:, 0]) & image_normals)
        kept = np.bincount(label) >= p.min_cluster_points
        label = np.where(kept[label], label, -1)
    else:
        core = size[member] >= p.min_cluster_points
        label = np.full(len(member), -1, dtype=np.int64)
        if core.any():
            compact = _dense(member[core])
            label[core] = compact
            label = kernels.attach_fragments(voxels.position_m, label, first, second,
                                             p.fragment_rounds)
            # Seams read the core's normals and a masked rim's unmasked ones; the voxels
            # of slivers and specks (fragments with normals of their own) are left out.
            seam_normal = np.where(core[:, None], voxels.normal, np.where(
                np.isnan(voxels.normal[:, :1]), voxels.unmasked_normal, np.nan))
            own = core & np.isfinite(voxels.normal[:, 0]) & image_normals
            merged = _merge_clusters(voxels.position_m[core], compact, voxels.position_m,
                                     seam_normal, own, label, first, second, voxels.voxel_m, p)
            label = np.where(label >= 0, merged[np.maximum(label, 0)], -1)
    kept = label >= 0
    label[kept] = _dense(label[kept])
    return label.astype(np.int32)


def _dense(ids: np.ndarray) -> np.ndarray:
    """Non-negative ids renumbered 0, 1, ... in their order (np.unique's inverse, by a
    presence table instead of a sort)."""
    present = np.zeros(int(ids.max()) + 1 if ids.size else 0, dtype=bool)
    present[ids] = True
    return (np.cumsum(present) - 1)[ids]


def _merge(cells: np.ndarray, normal: np.ndarray, member: np.ndarray, first: np.ndarray,
           second: np.ndarray, voxel: float, p: GeometricConfig,
           own: np.ndarray | None = None) -> np.ndarray:
    """Merged cluster per voxel (`_merge_rounds`), the seams read from the `first`/`second`
    voxel pairs between the clusters' own voxels; the convex lead from the pairs of `own`
    voxels (default: those with a normal)."""
    count = int(member.max()) + 1
    own = np.isfinite(normal[:, 0]) if own is None else own
    return _merge_rounds(cells, member, count, _seams(cells, normal, own, member, first,
                                                      second, count, p), voxel, p)[member]


def _merge_clusters(core_cells: np.ndarray, core_member: np.ndarray, cells: np.ndarray,
                    seam_normal: np.ndarray, own: np.ndarray, label: np.ndarray,
                    first: np.ndarray, second: np.ndarray, voxel: float, p: GeometricConfig
                    ) -> np.ndarray:
    """Merged cluster of every cluster (`_merge_rounds`): boxes, sizes and centroids from
    the clusters' `core_cells`, seams from the voxel pairs of `label` (the clusters with
    their rims attached) and `seam_normal`.

    The rims matter for the seams: a file cloud's voxels have no normal (`NaN`) where
    their neighbourhood bends (`_Voxels.surface_normals`), on a boulder's ridges too, so
    two faces of one boulder filled from two seeds are two clusters with a band of
    normal-less rim voxels between them and no voxel pair of their own within the
    search radius: they never merged (tuning seeds 5 and 7: a tipped rock in three
    pieces, a faceted one in four). Once each rim voxel has joined its nearest cluster,
    the pieces touch, and the boundary test reads the rim's unmasked normals
    (`seam_normal`): across a ridge they turn away from each other, in the valley
    between two rocks towards each other. The convex lead (`merge_min_convex_lead`) is
    read only from the voxels flagged `own`: a kept cluster's voxels with image normals
    (organized frames). A file cloud's voxel normals are fitted over `normal_radius_m`,
    a neighbourhood that straddles the seam itself, and its rims' unmasked ones lean
    both ways over a ridge or a step (tuning seeds 2, 3, 5, 7: a majority vote of the
    file seams' pairs passed 16 seams between two boulders, and of the core pairs alone
    merged a tipped rock and a slab, 1440 / 1441 boulders against 1441 without)."""
    count = int(core_member.max()) + 1
    return _merge_rounds(core_cells, core_member, count,
                         _seams(cells, seam_normal, own, label, first, second, count, p),
                         voxel, p)


def _seams(cells: np.ndarray, normal: np.ndarray, own: np.ndarray, member: np.ndarray,
           first: np.ndarray, second: np.ndarray, count: int, p: GeometricConfig
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(cluster pair keys, boundary voxel pairs, concave ones among them, convex lead of
    the pairs of `own` normals) of the clusters in `member` (-1: none) that touch; empty
    when the boundary test is off."""
    if not (p.merge_max_concave < 1.0 or p.merge_min_contacts > 0):
        return np.empty(0, dtype=np.int64), np.empty(0), np.empty(0), np.empty(0)
    return kernels.cluster_seams(*kernels.boundary_pairs(
        cells, normal, member, first, second,
        2.0 * math.sin(math.radians(p.convexity_tolerance_deg) / 2), own), count)


def _merge_rounds(cells: np.ndarray, member: np.ndarray, count: int,
                  seams: tuple[np.ndarray, np.ndarray, np.ndarray], voxel: float,
                  p: GeometricConfig) -> np.ndarray:
    """Merged cluster of every cluster: the box rules of Lampinen & Mattila 2021, and with
    `merge_max_concave` below 1 only clusters whose common boundary (`seams`: the voxel
    pairs within the search radius) is not mostly a concave
    valley. With `merge_min_contacts`, clusters sharing at least that many boundary
    pairs also merge when the box rules would not
    (a large boulder split on its flanks, the pieces' centroids too far apart for
    `merge_distance_m`), under the same boundary test. The centroid-distance rule
    needs at least `merge_distance_min_contacts` boundary pairs: two rocks of 0.4-0.5 m
    side by side have centroids closer than `merge_distance_m` and boxes that
    intersect, and where they touch at a point (a voxel pair or two) the boundary test
    has nothing to read (tuning seeds 223 and 41: two pairs of boulders merged so on
    the frame path, over one and two seam pairs).

    A boundary pair (a, b) is concave when the normals turn towards each other by
    more than `convexity_tolerance_deg` (LCCP's convexity test; for unit normals
    (n_a - n_b) . (p_a - p_b) / |p_a - p_b| < -2 sin(tolerance / 2)): the valley
    between two boulders, or between a boulder and the gravel against it; the pieces
    of one boulder meet at a ridge or a smooth bend.
    Boxes are the axis-aligned bounds of the clusters' voxels (`cells`, `member`). The
    rounds (`kernels.merge_rounds`, compiled) work on the clusters' boxes, sizes,
    coordinate sums and seams, so a round costs the number of clusters, not of voxels.
    """
    lo, hi, size, total = kernels.cluster_boxes(cells, member, count, voxel / 2)
    boundary = p.merge_max_concave < 1.0 or p.merge_min_contacts > 0
    keys, contacts, valleys, leads = seams
    return kernels.merge_rounds(
        lo, hi, size, total, keys, contacts, valleys, boundary, SMALL_BOX_VOXELS * voxel,
        p.merge_overlap, p.merge_distance_m ** 2, p.merge_max_concave, p.merge_min_contacts,
        p.merge_seam_max_concave, leads, p.merge_min_convex_lead, p.merge_distance_min_contacts)


def rocks_from_labels(points: np.ndarray, labels: np.ndarray) -> list[Rock]:
    """One Rock per label, ordered largest first (labels are renumbered to match)."""
    members, bounds, low, high, mean = kernels.rock_members(
        np.ascontiguousarray(points, dtype=np.float64), labels)
    return [Rock(id=rock, centroid_m=mean[rock], extent_m=high[rock] - low[rock],
                 n_points=int(bounds[rock + 1] - bounds[rock]),
                 point_indices=members[bounds[rock]:bounds[rock + 1]])
            for rock in range(len(bounds) - 1)]
