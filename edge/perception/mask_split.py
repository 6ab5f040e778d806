"""Masks of two touching rocks parted where the model's boundary plane and the heights agree.

The `bev` model's grouping by centres and offsets (`instance_decode.decode_edge`) merges
touching rocks: the offsets of a rock beside another point at its neighbour's centre,
and it draws one mask over both (on the tuning seeds 78, 79 and 107 a perfect split of
such masks would take one-to-one from 87.0 to 95.1 %, a perfect join of split rocks only
to 87.6 %). The boundary plane (`BOUNDARY_OUTPUTS`) often still sees the contact: inside
such a mask its pixels under `boundary_max` fall into two or more 4-connected cores. It
also cuts single rocks so, along ridges and facets, as often as it parts two rocks; what
tells the two apart is the surface. The top points of one rock's two parts lie on one
smooth surface; two rocks side by side do not (a valley, a step, two crowns). So a mask
is grown from its cores (a watershed on the boundary probability), and two of its parts
stay apart only where one quadric fitted to the heights of both fits at least
`min_fit_ratio` times worse (RMS) than one quadric each; the others join again, the
smoothest seam first. On the tuning seeds the ratio of the union's RMS over the parts'
pooled RMS was 1.03-1.29 between parts of one boulder and 1.10-1.83 between two rocks.
"""

from __future__ import annotations

import cv2
import numpy as np

from edge.perception.instance_decode import watershed

#: a core of fewer pixels is noise of the boundary plane, not a rock's interior
MIN_CORE_PIXELS = 10


def split_masks(instances: np.ndarray, boundary_logit: np.ndarray, heights_m: np.ndarray,
                *, boundary_max: float, min_fit_ratio: float) -> np.ndarray:
    """`instances` (H x W, -1 none, 0..K-1) with each mask parted as the module says;
    new instances numbered K.. in order. `boundary_logit` is the boundary plane (H x W
    logits) and `heights_m` the height of each pixel's top point (finite on every
    instance pixel)."""
    out = instances.copy()
    rows, cols = np.nonzero(instances >= 0)
    if len(rows) == 0:
        return out
    labels = instances[rows, cols]
    count = int(labels.max()) + 1
    sizes = np.bincount(labels, minlength=count)
    top, left = np.full(count, rows.max()), np.full(count, cols.max())
    bottom, right = np.zeros(count, dtype=np.int64), np.zeros(count, dtype=np.int64)
    np.minimum.at(top, labels, rows)
    np.minimum.at(left, labels, cols)
    np.maximum.at(bottom, labels, rows)
    np.maximum.at(right, labels, cols)
    boundary = 1.0 / (1.0 + np.exp(-boundary_logit.astype(np.float64)))
    cores = (boundary < boundary_max).astype(np.uint8)
    for label in np.flatnonzero(sizes >= 2 * MIN_CORE_PIXELS):
        window = (slice(top[label], bottom[label] + 1), slice(left[label], right[label] + 1))
        mask = instances[window] == label
        seeds = _cores(mask, cores[window])
        if seeds.max() < 1:
            continue
        parts = watershed(seeds, mask, boundary[window])
        parts = _join_smooth(parts, heights_m[window], min_fit_ratio)
        for part in range(1, int(parts.max()) + 1):
            chosen = parts == part
            if chosen.any():
                out[window][chosen] = count
                count += 1
    return out


def _cores(mask: np.ndarray, cores: np.ndarray) -> np.ndarray:
    """Seeds (-1 none, 0..): the 4-connected pieces of `cores` inside `mask` of at least
    `MIN_CORE_PIXELS`."""
    pieces, labels, stats, _ = cv2.connectedComponentsWithStats(
        (cores & mask).astype(np.uint8), connectivity=4)
    seeds = np.full(mask.shape, -1, dtype=np.int32)
    kept = [k for k in range(1, pieces) if stats[k, cv2.CC_STAT_AREA] >= MIN_CORE_PIXELS]
    for index, piece in enumerate(kept):
        seeds[labels == piece] = index
    return seeds


def _join_smooth(parts: np.ndarray, heights_m: np.ndarray, min_fit_ratio: float
                 ) -> np.ndarray:
    """`parts` (-1 none, 0..) with touching parts joined, the pair one surface fits best
    first, while one surface fits some pair under `min_fit_ratio` times worse than two;
    then renumbered so that part 0 is the largest, and with it every part that touches
    no other: a piece of the mask cut off from the rest by pixels without points has no
    seam to be judged by, and the offsets put it with the rest."""
    parts = parts.copy()
    while True:
        pairs = _touching(parts)
        best: tuple[float, int, int] | None = None
        for a, b in pairs:
            ratio = _fit_ratio(heights_m, parts == a, parts == b)
            if ratio < min_fit_ratio and (best is None or ratio < best[0]):
                best = (ratio, a, b)
        if best is None:
            break
        _, a, b = best
        parts[parts == b] = a
    labelled = parts >= 0
    sizes = np.bincount(parts[labelled], minlength=1)
    apart = {part for pair in pairs for part in pair}
    order = [int(sizes.argmax())] + [k for k in np.flatnonzero(sizes) if k in apart
                                     and k != sizes.argmax()]
    renumber = np.zeros(len(sizes), dtype=np.int32)  # parts touching none: with part 0
    renumber[order] = np.arange(len(order), dtype=np.int32)
    parts[labelled] = renumber[parts[labelled]]
    return parts


def _touching(parts: np.ndarray) -> list[tuple[int, int]]:
    """The pairs (a < b) of parts with 4-neighbouring pixels."""
    pairs = set()
    for first, second in ((parts[:, :-1], parts[:, 1:]), (parts[:-1, :], parts[1:, :])):
        differ = (first >= 0) & (second >= 0) & (first != second)
        low = np.minimum(first[differ], second[differ])
        high = np.maximum(first[differ], second[differ])
        pairs.update(zip(low.tolist(), high.tolist(), strict=True))
    return sorted(pairs)


def _fit_ratio(heights_m: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """RMS of one quadric z(row, col) fitted to the heights of `a` and `b` together over
    the pooled RMS of one fitted to each."""
    rms_a, rms_b = _quadric_rms(heights_m, a), _quadric_rms(heights_m, b)
    size_a, size_b = int(a.sum()), int(b.sum())
    apart = np.sqrt((rms_a ** 2 * size_a + rms_b ** 2 * size_b) / (size_a + size_b))
    return _quadric_rms(heights_m, a | b) / max(float(apart), 1e-6)


def _quadric_rms(heights_m: np.ndarray, where: np.ndarray) -> float:
    """RMS residual of the least-squares quadric z(row, col) over the pixels `where`, by
    the normal equations on centred coordinates (a 6 x 6 solve: `lstsq`'s SVD costs
    more and spreads over BLAS threads)."""
    rows, cols = np.nonzero(where)
    r, c = rows - rows.mean(), cols - cols.mean()
    design = np.column_stack([np.ones_like(r), r, c, r * r, r * c, c * c])
    z = heights_m[rows, cols]
    try:
        coefficients = np.linalg.solve(design.T @ design, design.T @ z)
    except np.linalg.LinAlgError:  # pixels on one line: no quadric of its own
        coefficients = np.linalg.lstsq(design, z, rcond=None)[0]
    return float(np.sqrt(np.mean((design @ coefficients - z) ** 2)))
