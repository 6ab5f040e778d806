"""Compiled loops of the geometric segmenter (numba): voxel grid, flood fill, merges, labels.

The flood fill of Lampinen & Mattila 2021 is sequential by nature (a voxel
belongs to the first seed that reaches it), and binning, outlier counts and
voxel means are one pass over the points each: as numpy array programs they
cost a large temporary per step (a 12-byte cell per voxel of the whole grid, a
row per neighbour offset). As compiled loops they touch each point and each
neighbour once, release the GIL (the service's other threads keep running)
and are cached on disk after the first compile (`cache=True`; the systemd
unit points NUMBA_CACHE_DIR at its cache directory).

Arithmetic: float64 for binning and means, float32 for the neighbour tests.
"""

from __future__ import annotations

import numba
import numpy as np

from edge.union_find import component_labels, find_root

#: error_model "numpy": 0 / 0 is NaN (a voxel without normals), as in numpy, not an exception
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def finite_bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(per-axis minimum, maximum, count) of the rows of an N x 3 array with no NaN/inf."""
    low = np.full(3, np.inf)
    high = np.full(3, -np.inf)
    count = 0
    for row in range(points.shape[0]):
        x, y, z = points[row, 0], points[row, 1], points[row, 2]
        if not np.isfinite(x + y + z):
            continue
        count += 1
        low[0], high[0] = min(low[0], x), max(high[0], x)
        low[1], high[1] = min(low[1], y), max(high[1], y)
        low[2], high[2] = min(low[2], z), max(high[2], z)
    return low, high, count


@_jit
def bin_points(points: np.ndarray, origin: np.ndarray, voxel_m: float, ny: int, nz: int,
               counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row index, linear voxel index) of every finite point; `counts` (zero on entry,
    one cell per voxel) gets the points per voxel."""
    index = np.empty(points.shape[0], dtype=np.int64)
    linear = np.empty(points.shape[0], dtype=np.int64)
    kept = 0
    for row in range(points.shape[0]):
        x, y, z = points[row, 0], points[row, 1], points[row, 2]
        if not np.isfinite(x + y + z):
            continue
        i = np.int64((x - origin[0]) / voxel_m)
        j = np.int64((y - origin[1]) / voxel_m)
        k = np.int64((z - origin[2]) / voxel_m)
        cell = (i * ny + j) * nz + k
        counts[cell] += 1
        index[kept] = row
        linear[kept] = cell
        kept += 1
    return index[:kept], linear[:kept]


@_jit
def radius_inliers(linear: np.ndarray, counts: np.ndarray, steps: np.ndarray,
                   min_neighbors: int, verdict: np.ndarray) -> np.ndarray:
    """Points with at least `min_neighbors` other points in the voxels at `steps` around
    theirs (the offsets within the outlier radius, own voxel included). A voxel holding
    more than `min_neighbors` points needs no look-up; the others look up once per voxel
    (the verdict is the voxel's, and a sparse voxel holds a few points), and stop as soon
    as they have found enough: with `steps` nearest first (`geometric._VoxelGrid.inliers`)
    a voxel on a surface has them within the first few cells. The counts of
    rejected voxels are set to zero afterwards, so every verdict sees the counts as binned.
    `verdict` (int8, one cell per voxel, zero on entry: the caller's buffer) keeps each
    voxel's: 0 not looked up, 1 keep, 2 reject."""
    keep = np.empty(linear.shape[0], dtype=np.bool_)
    for point in range(linear.shape[0]):
        cell = linear[point]
        if counts[cell] > min_neighbors:
            keep[point] = True
            continue
        if verdict[cell] == 0:
            around = -1
            for step in steps:
                around += counts[cell + step]
                if around >= min_neighbors:
                    break
            verdict[cell] = 1 if around >= min_neighbors else 2
        keep[point] = verdict[cell] == 1
    for point in range(linear.shape[0]):
        if not keep[point]:
            counts[linear[point]] = 0
    return keep


@_jit
def voxel_nodes(linear: np.ndarray, counts: np.ndarray, compact: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """(occupied voxels in ascending linear order, node of each point): `compact`
    (-1 on entry, one cell per voxel) gets the node index of every occupied voxel."""
    occupied = np.empty(linear.shape[0], dtype=np.int64)
    found = 0
    for cell in linear:
        if counts[cell] > 0 and compact[cell] == -1:
            compact[cell] = 0
            occupied[found] = cell
            found += 1
    occupied = np.sort(occupied[:found])
    for node in range(found):
        compact[occupied[node]] = node
    node_of_point = np.empty(linear.shape[0], dtype=np.int32)
    for point in range(linear.shape[0]):
        node_of_point[point] = compact[linear[point]] if counts[linear[point]] > 0 else -1
    return occupied, node_of_point


@_jit
def voxel_means(points: np.ndarray, normals: np.ndarray, index: np.ndarray,
                node: np.ndarray, nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """(centroid, unit mean normal) per node over its points (`node` -1: not counted);
    NaN normal components count as zero, a node without any normal gets NaN."""
    total = np.zeros((nodes, 3))
    summed = np.zeros((nodes, 3))
    size = np.zeros(nodes)
    for point in range(index.shape[0]):
        at = node[point]
        if at < 0:
            continue
        row = index[point]
        size[at] += 1.0
        for axis in range(3):
            total[at, axis] += points[row, axis]
            value = np.float64(normals[row, axis])
            summed[at, axis] += value if np.isfinite(value) else 0.0
    position = np.empty((nodes, 3))
    normal = np.empty((nodes, 3))
    for at in range(nodes):
        length = np.sqrt(summed[at, 0] ** 2 + summed[at, 1] ** 2 + summed[at, 2] ** 2)
        for axis in range(3):
            position[at, axis] = total[at, axis] / size[at]
            normal[at, axis] = summed[at, axis] / length
    return position, normal


@_jit
def voxel_terms(position: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Each voxel's weighted terms for `voxel_normals` (N x 10: its weight, its 3 weighted
    coordinates, their 6 weighted products), so that a neighbour adds one contiguous row:
    a voxel is a neighbour of about 30 others."""
    terms = np.empty((position.shape[0], 10))
    for node in range(position.shape[0]):
        w = weight[node]
        terms[node, 0] = w
        at = 4
        for a in range(3):
            terms[node, 1 + a] = w * position[node, a]
            for b in range(a, 3):
                terms[node, at] = w * position[node, a] * position[node, b]
                at += 1
    return terms


@_jit
def voxel_normals(occupied: np.ndarray, compact: np.ndarray, steps: np.ndarray,
                  terms: np.ndarray, min_voxels: int, noise_var_m2: float, first: int,
                  last: int, normals: np.ndarray, variation: np.ndarray,
                  scratch_around: np.ndarray, scratch_moments: np.ndarray,
                  scratch_summed: np.ndarray, part: int) -> None:
    """Nodes `first` to `last` (exclusive) of `normals` (N x 3 float32: the unit normal per
    node, oriented up, z >= 0) and `variation` (N float32: its surface variation): the
    least principal axis of the weighted centroids (`voxel_terms`) of the occupied
    voxels at `steps` around it (own voxel included), NaN with fewer than `min_voxels`
    of them, and the least eigenvalue over their sum (0 on a plane, 1/3 at most; 1 where
    unknown): high where the voxels around bend over an edge or step down a depth edge.
    The part of the least eigenvalue that a point's noise (`noise_var_m2`, its variance,
    the weight its voxel's point count) puts into the weighted centroids, noise_var_m2 *
    voxels / total weight, is taken off first: sparse voxels (two points each on a rock 5
    m away) leave a plane by their noise alone. Principal component analysis of a
    point's neighbours, as Open3D's estimate_normals does, but on the voxel grid: one
    small covariance per voxel instead of a KD-tree search per point. Each node's result
    depends on the inputs only, so disjoint node ranges run in parallel
    (`edge.perception.node_ranges`) with the same result, bit for bit.

    It allocates nothing: row `part` of `scratch_around` (int64, ranges x steps),
    `scratch_moments` (float64, ranges x 3 x 3) and `scratch_summed` (float64, ranges x
    10) is the range's scratch, the caller's, so a helper thread running a range takes
    no memory from the C heap (two threads allocating there raised the resident set's
    high-water mark step by step)."""
    around = scratch_around[part]
    moments = scratch_moments[part]
    summed = scratch_summed[part]
    # The occupied voxels around, gathered without a branch (about 30 of the ~80 cells
    # are occupied, at random: a branch per cell is mostly mispredicted), then summed.
    for node in range(first, last):
        cell = occupied[node]
        found = 0
        for step in steps:
            other = compact[cell + step]
            around[found] = other  # found <= this step's index
            found += other >= 0
        if found < min_voxels:
            normals[node, :] = np.nan
            variation[node] = 1.0
            continue
        # Ten scalar sums (registers, not the scratch row): the same additions in the
        # same order, so the same result bit for bit.
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = s9 = 0.0
        for at in range(found):
            row = terms[around[at]]
            s0 += row[0]
            s1 += row[1]
            s2 += row[2]
            s3 += row[3]
            s4 += row[4]
            s5 += row[5]
            s6 += row[6]
            s7 += row[7]
            s8 += row[8]
            s9 += row[9]
        summed[0], summed[1], summed[2], summed[3], summed[4] = s0, s1, s2, s3, s4
        summed[5], summed[6], summed[7], summed[8], summed[9] = s5, s6, s7, s8, s9
        total = summed[0]
        at = 4
        for a in range(3):
            for b in range(a, 3):
                moments[a, b] = (summed[at] / total
                                 - (summed[1 + a] / total) * (summed[1 + b] / total))
                moments[b, a] = moments[a, b]
                at += 1
        trace = moments[0, 0] + moments[1, 1] + moments[2, 2]
        x, y, z, least = _least_axis(moments)
        least = max(least - noise_var_m2 * found / total, 0.0)
        variation[node] = least / trace if trace > 0 else 1.0
        sign = 1.0 if z >= 0 else -1.0
        normals[node, 0], normals[node, 1], normals[node, 2] = sign * x, sign * y, sign * z


@_jit
def _least_axis(m: np.ndarray) -> tuple[float, float, float, float]:
    """(unit eigenvector, value) of the smallest eigenvalue of a symmetric 3 x 3 matrix: the
    eigenvalue in closed form (the trigonometric solution of the characteristic cubic),
    the vector as the longest cross product of two rows of m - lambda I (numba's
    LAPACK needs SciPy, which the service does not otherwise need)."""
    q = (m[0, 0] + m[1, 1] + m[2, 2]) / 3.0
    off = m[0, 1] ** 2 + m[0, 2] ** 2 + m[1, 2] ** 2
    p = np.sqrt(((m[0, 0] - q) ** 2 + (m[1, 1] - q) ** 2 + (m[2, 2] - q) ** 2 + 2 * off) / 6)
    if p < 1e-15:
        return np.nan, np.nan, np.nan, 0.0
    b00, b11, b22 = (m[0, 0] - q) / p, (m[1, 1] - q) / p, (m[2, 2] - q) / p
    b01, b02, b12 = m[0, 1] / p, m[0, 2] / p, m[1, 2] / p
    half_det = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
                      + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(min(max(half_det, -1.0), 1.0)) / 3.0
    smallest = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    r0 = (m[0, 0] - smallest, m[0, 1], m[0, 2])
    r1 = (m[0, 1], m[1, 1] - smallest, m[1, 2])
    r2 = (m[0, 2], m[1, 2], m[2, 2] - smallest)
    best, bx, by, bz = -1.0, np.nan, np.nan, np.nan
    for u, v in ((r0, r1), (r0, r2), (r1, r2)):
        x = u[1] * v[2] - u[2] * v[1]
        y = u[2] * v[0] - u[0] * v[2]
        z = u[0] * v[1] - u[1] * v[0]
        length = x * x + y * y + z * z
        if length > best:
            best, bx, by, bz = length, x, y, z
    if best <= 0:
        return np.nan, np.nan, np.nan, smallest
    length = np.sqrt(best)
    return bx / length, by / length, bz / length, smallest


@_jit
def neighbour_pairs(occupied: np.ndarray, compact: np.ndarray, half_steps: np.ndarray,
                    position: np.ndarray, radius2: np.float32, first_node: int,
                    last_node: int, first: np.ndarray, second: np.ndarray) -> int:
    """The voxels whose centroids (float32, 3 x N) lie within the search radius of each
    other, from nodes `first_node` to `last_node` (exclusive): every such pair once, the
    second at one of `half_steps` from the first, in the order of the nodes and then the
    steps, written to `first` and `second` (int32) from index `first_node * len(half_steps)`
    on; the number of pairs. Disjoint node ranges run in parallel into the caller's two
    buffers (N x half steps each: room for the worst case, so nothing is allocated here,
    in a helper thread); their pairs, joined in node order, are those of the whole range
    (`adjacency` makes the lists).

    Walking the grid in linear order keeps the dense index in cache."""
    base = first_node * half_steps.shape[0]
    pairs = 0
    px, py, pz = position[0], position[1], position[2]
    for node in range(first_node, last_node):
        for step in half_steps:
            other = compact[occupied[node] + step]
            if other < 0:
                continue
            dx, dy, dz = px[node] - px[other], py[node] - py[other], pz[node] - pz[other]
            if dx * dx + dy * dy + dz * dz <= radius2:
                first[base + pairs] = node
                second[base + pairs] = other
                pairs += 1
    return pairs


@_jit
def adjacency(first: np.ndarray, second: np.ndarray, nodes: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """The pairs (`neighbour_pairs`) as adjacency lists in both directions: (`start`, N + 1
    offsets into `adjacent`), each node's neighbours in the pairs' order. The flood fill
    reads only these lists."""
    degree = np.zeros(nodes + 1, dtype=np.int64)
    for pair in range(first.shape[0]):
        degree[first[pair] + 1] += 1
        degree[second[pair] + 1] += 1
    start = np.cumsum(degree)
    fill = start[:-1].copy()
    adjacent = np.empty(2 * first.shape[0], dtype=np.int32)
    for pair in range(first.shape[0]):
        a, b = first[pair], second[pair]
        adjacent[fill[a]] = b
        fill[a] += 1
        adjacent[fill[b]] = a
        fill[b] += 1
    return start, adjacent


@_jit
def unshadowed_seeds(candidates: np.ndarray, upright: np.ndarray, column: np.ndarray,
                     position: np.ndarray, normal: np.ndarray, nx: int, ny: int,
                     inner_i: np.ndarray, inner_j: np.ndarray, outer_i: np.ndarray,
                     outer_j: np.ndarray, margin_m: float, mutual: bool) -> np.ndarray:
    """Mask over the voxels: the `candidates` that `geometric._unshadowed_seeds` keeps.
    Each grid column is represented by its highest `upright` voxel (of equal heights the
    last); a candidate is dropped by a higher one in an `inner` column, or in an `outer`
    column by one higher and at most `margin_m` above the candidate's tangent plane
    (`mutual`: and with the candidate at most `margin_m` above its own tangent plane). A
    candidate stops at the first voxel that drops it."""
    top = np.full(nx * ny, -1, dtype=np.int64)
    for voxel in upright:
        at = column[voxel]
        if top[at] < 0 or position[voxel, 2] >= position[top[at], 2]:
            top[at] = voxel
    keep = np.zeros(position.shape[0], dtype=np.bool_)
    for voxel in candidates:
        ci, cj = column[voxel] // ny, column[voxel] % ny
        px, py, pz = position[voxel, 0], position[voxel, 1], position[voxel, 2]
        kept = True
        for step in range(inner_i.shape[0]):
            i, j = ci + inner_i[step], cj + inner_j[step]
            if 0 <= i < nx and 0 <= j < ny and top[i * ny + j] >= 0 \
                    and position[top[i * ny + j], 2] > pz:
                kept = False
                break
        if not kept:
            continue
        n0, n1, n2 = normal[voxel, 0], normal[voxel, 1], normal[voxel, 2]
        for step in range(outer_i.shape[0]):
            i, j = ci + outer_i[step], cj + outer_j[step]
            if not (0 <= i < nx and 0 <= j < ny) or top[i * ny + j] < 0:
                continue
            other = top[i * ny + j]
            z = position[other, 2]
            plane = pz - (n0 * (position[other, 0] - px) + n1 * (position[other, 1] - py)) / n2
            if z > pz and z - plane <= margin_m:
                if mutual:  # ... and the candidate at most the margin above the other's
                    m0, m1, m2 = normal[other, 0], normal[other, 1], normal[other, 2]
                    back = z - (m0 * (px - position[other, 0])
                                + m1 * (py - position[other, 1])) / m2
                    if pz - back > margin_m:
                        continue
                kept = False
                break
        keep[voxel] = kept
    return keep


@_jit
def seeded_flood_fill(order: np.ndarray, start: np.ndarray, adjacent: np.ndarray,
                      position: np.ndarray, normal: np.ndarray, spread_max: np.float32,
                      concave_limit: np.float32, normal_z_threshold: np.float32,
                      depth_threshold_m: np.float32, height_tolerance_m: np.float32,
                      seed_concave_limit: np.float32
                      ) -> np.ndarray:
    """Lampinen & Mattila 2021, Algorithm 1: the root voxel of the cluster that claims each voxel.

    Voxels are taken in `order`; an unclaimed one starts a cluster that grows
    breadth-first through its neighbours (the adjacency lists of `neighbours`: within
    the search radius) that the current voxel admits (Algorithm 2: normals closer than
    `spread_max` = |n1 - n2|^2, not turning towards each other by more than
    `concave_limit` per metre of distance (negative: test off), nor the candidate's
    and the cluster's first voxel's by more than `seed_concave_limit` per metre
    (negative: off), and the candidate lower as the current voxel's normal z demands).
    `position`, `normal`: 3 x N float32.
    Which voxels a cluster claims does not depend on the order it visits them in.
    """
    size = start.shape[0] - 1
    root = np.full(size, -1, dtype=np.int64)
    queue = np.empty(size, dtype=np.int64)
    px, py, pz = position[0], position[1], position[2]
    qx, qy, qz = normal[0], normal[1], normal[2]
    for seed in order:
        if root[seed] >= 0:
            continue
        root[seed] = seed
        queue[0] = seed
        head, tail = 0, 1
        sx, sy, sz = px[seed], py[seed], pz[seed]
        tx, ty, tz = qx[seed], qy[seed], qz[seed]
        while head < tail:
            current = queue[head]
            head += 1
            upright = qz[current] > normal_z_threshold
            for edge in range(start[current], start[current + 1]):
                candidate = adjacent[edge]
                if root[candidate] >= 0:
                    continue
                mx = qx[current] - qx[candidate]
                my = qy[current] - qy[candidate]
                mz = qz[current] - qz[candidate]
                if not mx * mx + my * my + mz * mz < spread_max:
                    continue
                dx = px[current] - px[candidate]
                dy = py[current] - py[candidate]
                drop = pz[current] - pz[candidate]
                if concave_limit >= 0 and not (
                        mx * dx + my * dy + mz * drop
                        >= -concave_limit * np.sqrt(dx * dx + dy * dy + drop * drop)):
                    continue
                if seed_concave_limit >= 0:
                    ex, ey, ez = sx - px[candidate], sy - py[candidate], sz - pz[candidate]
                    if not ((tx - qx[candidate]) * ex + (ty - qy[candidate]) * ey
                            + (tz - qz[candidate]) * ez
                            >= -seed_concave_limit * np.sqrt(ex * ex + ey * ey + ez * ez)):
                        continue
                if drop > depth_threshold_m or (upright and drop > -height_tolerance_m):
                    root[candidate] = seed
                    queue[tail] = candidate
                    tail += 1
    return root


@_jit
def cluster_boxes(cells: np.ndarray, member: np.ndarray, count: int, half_m: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(low corner, high corner, voxels, coordinate sums) per cluster of voxels
    (`cells`: N x 3 centroids, `member`: cluster per voxel; boxes grown by `half_m`)."""
    low = np.full((count, 3), np.inf)
    high = np.full((count, 3), -np.inf)
    size = np.zeros(count)
    total = np.zeros((count, 3))
    for voxel in range(member.shape[0]):
        at = member[voxel]
        size[at] += 1.0
        for axis in range(3):
            value = cells[voxel, axis]
            low[at, axis] = min(low[at, axis], value - half_m)
            high[at, axis] = max(high[at, axis], value + half_m)
            total[at, axis] += value
    return low, high, size, total


@_jit
def touching_boxes(lo: np.ndarray, hi: np.ndarray, cell_m: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate pairs (each once) of the boxes (`lo`, `hi`: C x 3 corners) that may
    touch, without a C x C matrix.

    Boxes are bucketed by the grid cell (side `cell_m`) of their low corner. A small
    box (no side longer than `cell_m`) can touch another small one only in the same
    or a neighbouring cell; a large box looks up every cell its box (grown by one cell
    below) covers, and the few large boxes are paired with each other directly. Dust
    and fragments make thousands of small clusters, so this keeps the candidates near
    the number of boxes that are really close. (Compiled: as numpy array steps it held
    the interpreter lock for a quarter of the segmentation's Python time.)

    In the order the merge rounds rely on (of equal best partners the first pair
    wins): per neighbour direction (i, j, k) >= (0, 0, 0) in lexicographic order, the
    small boxes in index order, each with the boxes of the cell in that direction in
    (cell, index) order, pairs within one cell only as (lower, higher); then each large
    box with the boxes of every cell its box covers from one cell below its low corner,
    cells in (x, y, z) order; then the large boxes with each other, (i, j) for i < j."""
    count = lo.shape[0]
    if count == 0:
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    step = cell_m * (1 + 1e-9)
    cell = np.empty((count, 3), dtype=np.int64)
    top = np.empty((count, 3), dtype=np.int64)
    for box in range(count):
        for axis in range(3):
            cell[box, axis] = np.int64(np.floor(lo[box, axis] / step))
            top[box, axis] = np.int64(np.floor(hi[box, axis] / step))
    dims = np.zeros(3, dtype=np.int64)
    for axis in range(3):
        base = cell[:, axis].min() - 1
        cell[:, axis] -= base
        top[:, axis] -= base
        dims[axis] = max(cell[:, axis].max(), top[:, axis].max()) + 2
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    large = np.zeros(count, dtype=np.bool_)
    for box in range(count):
        side = max(hi[box, 0] - lo[box, 0], hi[box, 1] - lo[box, 1], hi[box, 2] - lo[box, 2])
        large[box] = side > cell_m
    small = np.flatnonzero(~large)
    big = np.flatnonzero(large)
    order = small[np.argsort(key[small], kind="mergesort")]
    in_cell = np.zeros(dims[0] * dims[1] * dims[2], dtype=np.int64)
    for box in small:
        in_cell[key[box]] += 1
    run = np.cumsum(in_cell) - in_cell
    empty = np.empty(0, dtype=np.int64)
    bound = _box_pairs(key, cell, top, small, big, order, run, in_cell, dims, empty, empty)
    first = np.empty(bound, dtype=np.int64)
    second = np.empty(bound, dtype=np.int64)
    _box_pairs(key, cell, top, small, big, order, run, in_cell, dims, first, second)
    return first, second


@_jit
def _box_pairs(key: np.ndarray, cell: np.ndarray, top: np.ndarray, small: np.ndarray,
               big: np.ndarray, order: np.ndarray, run: np.ndarray, in_cell: np.ndarray,
               dims: np.ndarray, first: np.ndarray, second: np.ndarray) -> int:
    """`touching_boxes`' pairs, in its order, written to `first` / `second` when they
    have room (empty: only counted, to size them); returns how many there are."""
    write = first.shape[0] > 0
    pairs = 0
    for i in range(0, 2):
        for j in range(-1, 2):
            for k in range(-1, 2):
                if not (i, j, k) >= (0, 0, 0):
                    continue
                offset = (i * dims[1] + j) * dims[2] + k
                for box in small:
                    target = key[box] + offset
                    for position in range(run[target], run[target] + in_cell[target]):
                        other = order[position]
                        if offset == 0 and not box < other:
                            continue
                        if write:
                            first[pairs], second[pairs] = box, other
                        pairs += 1
    for box in big:
        for ix in range(cell[box, 0] - 1, top[box, 0] + 1):
            for iy in range(cell[box, 1] - 1, top[box, 1] + 1):
                for iz in range(cell[box, 2] - 1, top[box, 2] + 1):
                    covered = (ix * dims[1] + iy) * dims[2] + iz
                    for position in range(run[covered], run[covered] + in_cell[covered]):
                        if write:
                            first[pairs], second[pairs] = box, order[position]
                        pairs += 1
    for a in range(len(big)):
        for b in range(a + 1, len(big)):
            if write:
                first[pairs], second[pairs] = big[a], big[b]
            pairs += 1
    return pairs


@_jit
def merge_rounds(lo: np.ndarray, hi: np.ndarray, size: np.ndarray, total: np.ndarray,
                 keys: np.ndarray, contacts: np.ndarray, valleys: np.ndarray, boundary: bool,
                 small_box_m: float, overlap: float, distance_sq_m2: float,
                 max_concave: float, min_contacts: int, seam_max_concave: float,
                 leads: np.ndarray, min_convex_lead: int, distance_min_contacts: int
                 ) -> np.ndarray:
    """`geometric._merge`'s rounds: the merged cluster (0, 1, ... in the order of each
    group's lowest cluster) of every cluster, from their boxes (`lo`, `hi`), voxel counts,
    coordinate sums and, with `boundary`, seams (`cluster_seams`: `keys`, `contacts`,
    `valleys`, convex `leads`). Each round merges the
    pairs `_round_merges` finds, each smaller cluster with its best partner only, until a
    round finds none. (Compiled: as a dozen numpy steps per round on a few thousand
    clusters the rounds held the interpreter lock for half the perception stage's share.)"""
    count = lo.shape[0]
    merged = np.arange(count)
    while True:
        a, b, fraction = _round_merges(lo, hi, size, total, keys, contacts, valleys,
                                       boundary, small_box_m, overlap, distance_sq_m2,
                                       max_concave, min_contacts, seam_max_concave,
                                       leads, min_convex_lead, distance_min_contacts)
        if a.shape[0] == 0:
            return merged
        group = _best_partner_groups(size, a, b, fraction)
        groups = group.max() + 1
        if boundary:  # the seams of merged clusters are the sums of their parts' seams
            keys, contacts, valleys, leads = _regrouped_seams(keys, contacts, valleys, leads,
                                                              count, group, groups)
        lo, hi, size, total = _regrouped_boxes(lo, hi, size, total, group, groups)
        merged = group[merged]
        count = groups


@_jit
def _round_merges(lo: np.ndarray, hi: np.ndarray, size: np.ndarray, total: np.ndarray,
                  keys: np.ndarray, contacts: np.ndarray, valleys: np.ndarray, boundary: bool,
                  small_box_m: float, overlap: float, distance_sq_m2: float,
                  max_concave: float, min_contacts: int, seam_max_concave: float,
                  leads: np.ndarray, min_convex_lead: int, distance_min_contacts: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cluster, cluster, shared volume / smaller volume) of the pairs that merge this
    round, in candidate order: boxes touching on every axis (`touching_boxes`) and, with
    `min_contacts`, the seam pairs whose boxes do not touch (sharing no volume), where
    the overlap rule, the centroid distance rule (with `boundary`, over a seam of at
    least `distance_min_contacts` pairs) or a long smooth seam holds and, with
    `boundary`, the seam is not mostly concave or, with `min_convex_lead`, its clusters'
    own voxel pairs turn away from each other more often than towards each other by at
    least that many (`geometric._merge_rounds` has the rules)."""
    count = lo.shape[0]
    first, second = touching_boxes(lo, hi, small_box_m)
    room = first.shape[0] + (keys.shape[0] if min_contacts > 0 else 0)
    a = np.empty(room, dtype=np.int64)
    b = np.empty(room, dtype=np.int64)
    shared = np.empty(room)
    pairs = 0
    for candidate in range(first.shape[0]):
        i, j = first[candidate], second[candidate]
        volume = 1.0
        touching = True
        for axis in range(3):
            side = min(hi[i, axis], hi[j, axis]) - max(lo[i, axis], lo[j, axis])
            touching = touching and side >= 0
            volume *= side
        if touching:
            a[pairs], b[pairs], shared[pairs] = i, j, volume
            pairs += 1
    if min_contacts > 0:  # clusters in contact whose boxes do not touch join the candidates
        boxed = np.empty(pairs, dtype=np.int64)
        for pair in range(pairs):
            boxed[pair] = min(a[pair], b[pair]) * count + max(a[pair], b[pair])
        boxed.sort()
        for seam in range(keys.shape[0]):
            left, right = keys[seam] // count, keys[seam] % count
            at = np.searchsorted(boxed, keys[seam])
            if left == right or (at < pairs and boxed[at] == keys[seam]):
                continue
            a[pairs], b[pairs], shared[pairs] = left, right, 0.0
            pairs += 1
    volume = np.empty(count)
    centroid = np.empty((count, 3))
    for cluster in range(count):
        volume[cluster] = ((hi[cluster, 0] - lo[cluster, 0]) * (hi[cluster, 1] - lo[cluster, 1])
                           * (hi[cluster, 2] - lo[cluster, 2]))
        for axis in range(3):
            centroid[cluster, axis] = total[cluster, axis] / size[cluster]
    merges = 0
    for pair in range(pairs):
        i, j = a[pair], b[pair]
        smaller = min(volume[i], volume[j])
        gap = 0.0
        for axis in range(3):
            gap += (centroid[i, axis] - centroid[j, axis]) ** 2
        at = -1
        if boundary and keys.shape[0]:
            wanted = min(i, j) * count + max(i, j)
            at = min(np.searchsorted(keys, wanted), keys.shape[0] - 1)
            at = at if keys[at] == wanted else -1
        merge = (shared[pair] > overlap * smaller
                 or (gap < distance_sq_m2 and shared[pair] > 0
                     and (not boundary or (at >= 0 and contacts[at] >= distance_min_contacts))))
        if boundary:
            merge = merge and at >= 0 and (
                valleys[at] <= max_concave * contacts[at]
                or (min_convex_lead > 0 and leads[at] >= min_convex_lead))
            if min_contacts > 0 and at >= 0:
                # A long seam alone needs to be nearly free of valleys: two boulders side
                # by side can meet along a long, mostly convex line too.
                merge = merge or (valleys[at] <= seam_max_concave * contacts[at]
                                  and contacts[at] >= min_contacts)
        if merge:
            a[merges], b[merges], shared[merges] = i, j, shared[pair] / smaller
            merges += 1
    return a[:merges], b[:merges], shared[:merges]


@_jit
def _best_partner_groups(size: np.ndarray, a: np.ndarray, b: np.ndarray,
                         fraction: np.ndarray) -> np.ndarray:
    """The group (0, 1, ... in the order of each group's lowest cluster) of every cluster
    when the smaller cluster of each pair (a, b) joins only its best partner: the largest
    `fraction`, of equal ones the first pair. Pairwise, as the paper merges, so merged
    boxes cannot chain a whole pile together in one round through the fragments between
    boulders."""
    count = size.shape[0]
    pairs = a.shape[0]
    small = np.empty(pairs, dtype=np.int64)
    top = np.full(count, -1.0)
    for pair in range(pairs):
        small[pair] = a[pair] if size[a[pair]] <= size[b[pair]] else b[pair]
        top[small[pair]] = max(top[small[pair]], fraction[pair])
    pick = np.full(count, pairs)
    for pair in range(pairs):
        if pick[small[pair]] == pairs and fraction[pair] == top[small[pair]]:
            pick[small[pair]] = pair
    parent = np.arange(count)  # union-find whose root is always the lowest member
    for cluster in range(count):
        if pick[cluster] < pairs:
            first = find_root(parent, a[pick[cluster]])
            second = find_root(parent, b[pick[cluster]])
            parent[max(first, second)] = min(first, second)
    return component_labels(parent)


@_jit
def _regrouped_boxes(lo: np.ndarray, hi: np.ndarray, size: np.ndarray, total: np.ndarray,
                     group: np.ndarray, groups: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Box, voxel count and coordinate sums of every group (sums in cluster order)."""
    merged_lo = np.full((groups, 3), np.inf)
    merged_hi = np.full((groups, 3), -np.inf)
    merged_size = np.zeros(groups)
    merged_total = np.zeros((groups, 3))
    for cluster in range(lo.shape[0]):
        at = group[cluster]
        merged_size[at] += size[cluster]
        for axis in range(3):
            merged_lo[at, axis] = min(merged_lo[at, axis], lo[cluster, axis])
            merged_hi[at, axis] = max(merged_hi[at, axis], hi[cluster, axis])
            merged_total[at, axis] += total[cluster, axis]
    return merged_lo, merged_hi, merged_size, merged_total


@_jit
def cluster_seams(left: np.ndarray, right: np.ndarray, concave: np.ndarray, lead: np.ndarray,
                  count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(cluster pair key min * count + max, ascending; boundary voxel pairs; concave ones
    among them; their convex lead, the sum of `lead`) of every pair of clusters with a
    common boundary, from the voxel pairs of `boundary_pairs`."""
    pairs = left.shape[0]
    key = np.empty(pairs, dtype=np.int64)
    for pair in range(pairs):
        key[pair] = min(left[pair], right[pair]) * count + max(left[pair], right[pair])
    return _summed_seams(key, np.ones(pairs), concave.astype(np.float64),
                         lead.astype(np.float64))


@_jit
def _regrouped_seams(keys: np.ndarray, contacts: np.ndarray, valleys: np.ndarray,
                     leads: np.ndarray, count: int, group: np.ndarray, groups: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The seams between groups: those of their clusters summed, seams within a group
    gone (`keys` over `count` clusters; the result's over `groups`)."""
    key = np.empty(keys.shape[0], dtype=np.int64)
    kept = np.empty(keys.shape[0], dtype=np.int64)
    seams = 0
    for seam in range(keys.shape[0]):
        left, right = group[keys[seam] // count], group[keys[seam] % count]
        if left != right:
            key[seams] = min(left, right) * groups + max(left, right)
            kept[seams] = seam
            seams += 1
    kept = kept[:seams]
    return _summed_seams(key[:seams], contacts[kept], valleys[kept], leads[kept])


@_jit
def _summed_seams(key: np.ndarray, contacts: np.ndarray, valleys: np.ndarray,
                  leads: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(distinct keys ascending, sums of `contacts`, `valleys` and `leads` per key), each
    sum in the rows' order."""
    order = np.argsort(key, kind="mergesort")
    keys = np.empty(key.shape[0], dtype=np.int64)
    summed_contacts = np.zeros(key.shape[0])
    summed_valleys = np.zeros(key.shape[0])
    summed_leads = np.zeros(key.shape[0])
    distinct = -1
    for row in order:
        if distinct < 0 or keys[distinct] != key[row]:
            distinct += 1
            keys[distinct] = key[row]
        summed_contacts[distinct] += contacts[row]
        summed_valleys[distinct] += valleys[row]
        summed_leads[distinct] += leads[row]
    distinct += 1
    return (keys[:distinct], summed_contacts[:distinct], summed_valleys[:distinct],
            summed_leads[:distinct])


@_jit
def boundary_pairs(cells: np.ndarray, normal: np.ndarray, member: np.ndarray,
                   first: np.ndarray, second: np.ndarray, concave_limit: float,
                   own: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(cluster, cluster, concave, lead) for the voxel pairs that join two different
    clusters (`member` -1: in none). A pair is concave when the normals turn towards each
    other by more than `concave_limit` per metre: (n_a - n_b) . (p_a - p_b) < -limit
    |p_a - p_b|. A pair with a voxel without a normal says nothing and is left out. `lead`
    is +1 where both voxels' normals are their clusters' `own` (the fill's) and turn away
    from each other or are parallel, -1 where those turn towards each other at all, else 0."""
    left = np.empty(first.shape[0], dtype=np.int64)
    right = np.empty(first.shape[0], dtype=np.int64)
    concave = np.empty(first.shape[0], dtype=np.bool_)
    lead = np.zeros(first.shape[0], dtype=np.int64)
    pairs = 0
    for pair in range(first.shape[0]):
        a, b = first[pair], second[pair]
        if member[a] == member[b] or member[a] < 0 or member[b] < 0:
            continue
        ox, oy, oz = cells[a, 0] - cells[b, 0], cells[a, 1] - cells[b, 1], cells[a, 2] - cells[b, 2]
        turn = ((normal[a, 0] - normal[b, 0]) * ox + (normal[a, 1] - normal[b, 1]) * oy
                + (normal[a, 2] - normal[b, 2]) * oz)
        if not np.isfinite(turn):
            continue
        left[pairs], right[pairs] = member[a], member[b]
        concave[pairs] = turn < -concave_limit * np.sqrt(ox * ox + oy * oy + oz * oz)
        if own[a] and own[b]:
            lead[pairs] = 1 if turn >= 0 else -1
        pairs += 1
    return left[:pairs], right[:pairs], concave[:pairs], lead[:pairs]


@_jit
def core_pairs(core_index: np.ndarray, first: np.ndarray, second: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """The voxel pairs with both voxels in the core, renumbered by `core_index` (-1:
    not in the core)."""
    a = np.empty(first.shape[0], dtype=np.int64)
    b = np.empty(first.shape[0], dtype=np.int64)
    pairs = 0
    for pair in range(first.shape[0]):
        left, right = core_index[first[pair]], core_index[second[pair]]
        if left >= 0 and right >= 0:
            a[pairs], b[pairs] = left, right
            pairs += 1
    return a[:pairs], b[:pairs]


@_jit
def attach_fragments(cells: np.ndarray, label: np.ndarray, first: np.ndarray,
                     second: np.ndarray, rounds: int) -> np.ndarray:
    """`label` with each unlabelled voxel next to a labelled one (a `first`/`second`
    pair, either way round) given the label of the nearest such voxel (float32
    distances; of equal ones the last pair, forward pairs before backward ones),
    repeated `rounds` times: a fragment grows into its rock from the rim inwards."""
    label = label.copy()
    source = np.empty(2 * first.shape[0], dtype=np.int64)
    target = np.empty_like(source)
    gap2 = np.empty(2 * first.shape[0], dtype=np.float32)
    pairs = 0
    for direction in range(2):  # only pairs from an unlabelled voxel matter
        for pair in range(first.shape[0]):
            src, dst = (first[pair], second[pair]) if direction == 0 else \
                (second[pair], first[pair])
            if label[src] >= 0:
                continue
            dx = np.float32(cells[src, 0]) - np.float32(cells[dst, 0])
            dy = np.float32(cells[src, 1]) - np.float32(cells[dst, 1])
            dz = np.float32(cells[src, 2]) - np.float32(cells[dst, 2])
            source[pairs], target[pairs] = src, dst
            gap2[pairs] = dx * dx + dy * dy + dz * dz
            pairs += 1
    nearest = np.empty(label.shape[0], dtype=np.float32)
    taken = np.full(label.shape[0], -1, dtype=np.int64)
    for _ in range(rounds):
        found = False
        for pair in range(pairs):
            src, dst = source[pair], target[pair]
            if label[src] >= 0 or label[dst] < 0:
                continue
            if taken[src] < 0 or gap2[pair] <= nearest[src]:
                nearest[src] = gap2[pair]
                taken[src] = label[dst]
                found = True
        if not found:
            break
        for pair in range(pairs):
            src = source[pair]
            if taken[src] >= 0:
                label[src] = taken[src]
                taken[src] = -1
    return label


@_jit
def rock_members(points: np.ndarray, labels: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rocks from point labels (-1: none), largest first (equal sizes: lower label
    first); `labels` is renumbered to match in place. Returns (members: point
    indices grouped by rock, ascending within a rock; bounds: rock r's members are
    members[bounds[r]:bounds[r + 1]]; low and high corners; centroids)."""
    top = -1
    for label in labels:
        top = max(top, label)
    count = np.zeros(top + 1, dtype=np.int64)
    for label in labels:
        if label >= 0:
            count[label] += 1
    order = np.argsort(-count, kind="mergesort")
    rocks = 0
    while rocks < order.shape[0] and count[order[rocks]] > 0:
        rocks += 1
    renumber = np.full(top + 1, -1, dtype=np.int32)
    bounds = np.zeros(rocks + 1, dtype=np.int64)
    for rock in range(rocks):
        renumber[order[rock]] = rock
        bounds[rock + 1] = bounds[rock] + count[order[rock]]
    members = np.empty(bounds[rocks], dtype=np.int64)
    fill = bounds[:-1].copy()
    low = np.full((rocks, 3), np.inf)
    high = np.full((rocks, 3), -np.inf)
    total = np.zeros((rocks, 3))
    for point in range(labels.shape[0]):
        if labels[point] < 0:
            continue
        rock = renumber[labels[point]]
        labels[point] = rock
        members[fill[rock]] = point
        fill[rock] += 1
        for axis in range(3):
            value = points[point, axis]
            low[rock, axis] = min(low[rock, axis], value)
            high[rock, axis] = max(high[rock, axis], value)
            total[rock, axis] += value
    for rock in range(rocks):
        for axis in range(3):
            total[rock, axis] /= bounds[rock + 1] - bounds[rock]
    return members, bounds, low, high, total
