"""Plane-sweep depth (Niu et al. 2019, equations 1-5) on a rectified pair.

The scene is swept by fronto-parallel planes z_j between `z_min_m` and
`z_max_m`. A left pixel (u, v) put on plane j (equation 1) and projected into
the right camera (equations 2-3) lands, for a rectified pair, at
(u - f b / z_j, v): each plane's homography is a shift along the row by its
disparity f b / z_j. The planes are therefore spaced one pixel of disparity
apart (uniform in 1/z: z^2 / (f b) apart, about 10 cm at 4 m for the simulated
rig's f = 554 px and 0.3 m baseline, 19 cm on the half-resolution sweep, the
sub-pixel fit resolving between them), the spacing at which no depth hypothesis
falls between two pixels.

Cost (equation 4): the absolute difference of the two images after each is
normalized over a `window_px` box around every pixel (its mean subtracted, then
divided by its standard deviation plus `CONTRAST_FLOOR`: a hazed or differently
exposed image keeps its texture, not its brightness or contrast), aggregated over a
`window_px` box (the aggregation of equation 5). Normalized, every pixel of a window
weighs alike whatever its contrast: with the mean subtracted only, the bright,
contrasted grate or neighbour in a window outweighed a rock's dark shaded flank,
whose pixels then took the background's plane (a band of the window's half-width, a
third of a small boulder). The windows are shiftable (`window_shift_px`: the
shiftable windows of Bobick & Intille 1999): a pixel's cost for a plane is the least
box cost among the windows within that many pixels of it, so a pixel near a depth
edge can take a window lying on its own side of the edge instead of one straddling
it (0: each pixel's own window, the plain box of equation 5). The arg-min over the
planes is refined to sub-pixel disparity by the equiangular fit through the best
cost and its two neighbours (suited to absolute-difference costs, where a parabola
pulls towards whole pixels).

The sweep is streamed: each plane's aggregated cost updates the running best,
its neighbours, the best non-adjacent cost (uniqueness) and the right view's
best (the left-right check) in one compiled pass, so no H x W x M cost volume
is stored. A pixel is invalid (NaN) when its best plane is the first or last
(outside the range), its window has too little texture (`min_texture`, the
intensity standard deviation), the best cost does not beat the next distinct
minimum by `uniqueness`, or the right view's best plane for its match differs
by more than `lr_max_diff_px`.
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np

from edge.config import StereoConfig
from edge.stereo.rectify import RectifiedGeometry

#: grey levels (0-255) added to a window's standard deviation before it divides the
#: window (`_normalized`): about five times the noise of the half-resolution pictures,
#: so a window of noise alone is not stretched into texture (`min_texture` rejects it)
CONTRAST_FLOOR = 4.0


def disparity_range(geometry: RectifiedGeometry, settings: StereoConfig) -> tuple[int, int]:
    """Whole-pixel disparities of the first (farthest) and last (nearest) planes."""
    low = math.floor(geometry.disparity_px(settings.z_max_m))
    high = math.ceil(geometry.disparity_px(settings.z_min_m))
    return max(low, 1), max(high, low + 2)


@numba.njit(cache=True, nogil=True, fastmath=True)
def _sweep(left: np.ndarray, right: np.ndarray, low: int, planes: int, radius: int,
           shift: int, texture: np.ndarray, min_texture: float, uniqueness: float,
           lr_max: float) -> np.ndarray:
    """The whole sweep, row by row: per plane, the column sums of the absolute
    differences over the window's rows (kept from row to row: two differences per
    plane and column) and their running sum along the row, the box cost of every
    left pixel, kept for the last 2 `shift` + 1 rows; a row's cost is the least box
    cost within `shift` pixels (rows `shift` behind the boxes), folded into the row's
    running minima; then the row's disparities. Only W-long state per row and
    planes x W tables of column sums and box costs are touched, which stay in the
    processor's cache: streaming full-image minima plane by plane cost three times
    as much in memory traffic."""
    height, width = left.shape
    out = np.full((height, width), np.nan, dtype=np.float32)
    columns = np.zeros((planes, width), dtype=np.float32)
    span = 2 * shift + 1
    boxes = np.full((planes, span, width), np.inf, dtype=np.float32)
    nearest = np.empty(width, np.float32)  # a row's least costs within `shift`
    best = np.empty(width, np.float32)
    second = np.empty(width, np.float32)
    before = np.empty(width, np.float32)
    after = np.empty(width, np.float32)
    previous = np.empty(width, np.float32)
    right_best = np.empty(width, np.float32)
    best_plane = np.empty(width, np.int32)
    right_plane = np.empty(width, np.int32)
    for plane in range(planes):  # the first row's window, rows clamped at the border
        offset = low + plane
        for dv in range(-radius, radius + 1):
            row = min(max(dv, 0), height - 1)
            for u in range(offset, width):
                columns[plane, u] += abs(left[row, u] - right[row, u - offset])
    for step in range(height + shift):
        if step < height:  # the box costs of row `step`
            v, slot = step, step % span
            if v > 0:
                enter, leave = min(v + radius, height - 1), max(v - radius - 1, 0)
                for plane in range(planes):
                    offset = low + plane
                    for u in range(offset, width):
                        columns[plane, u] += (
                            abs(left[enter, u] - right[enter, u - offset])
                            - abs(left[leave, u] - right[leave, u - offset]))
            for plane in range(planes):
                offset = low + plane
                # running box sum along the row over the valid columns [offset, width)
                total = np.float32(radius) * columns[plane, offset]
                for k in range(radius + 1):
                    total += columns[plane, min(offset + k, width - 1)]
                for u in range(offset, width):
                    boxes[plane, slot, u] = total
                    total += (columns[plane, min(u + radius + 1, width - 1)]
                              - columns[plane, max(u - radius, offset)])
        v = step - shift  # the row whose costs are complete
        if v < 0:
            continue
        first_row, last_row = max(v - shift, 0), min(v + shift, height - 1)
        best[:] = np.inf
        second[:] = np.inf
        before[:] = np.inf
        after[:] = np.inf
        previous[:] = np.inf
        right_best[:] = np.inf
        best_plane[:] = -1
        right_plane[:] = -1000
        for plane in range(planes):
            offset = low + plane
            if shift == 0:
                costs = boxes[plane, 0]
            else:
                costs = nearest
                costs[offset:] = boxes[plane, first_row % span, offset:]
                for row in range(first_row + 1, last_row + 1):
                    costs[offset:] = np.minimum(costs[offset:],
                                                boxes[plane, row % span, offset:])
                for _ in range(shift):  # the least within one pixel, `shift` times
                    lead = costs[offset]
                    for u in range(offset, width - 1):
                        here = costs[u]
                        costs[u] = min(lead, here, costs[u + 1])
                        lead = here
                    costs[width - 1] = min(lead, costs[width - 1])
            for u in range(offset):
                previous[u] = np.inf
            for u in range(offset, width):
                cost = costs[u]
                adjacent = best_plane[u] == plane - 1
                if cost < best[u]:
                    if not adjacent and best[u] < second[u]:
                        second[u] = best[u]
                    before[u] = previous[u]
                    after[u] = np.inf
                    best[u] = cost
                    best_plane[u] = plane
                elif adjacent:
                    after[u] = cost
                elif cost < second[u]:
                    second[u] = cost
                previous[u] = cost
                if cost < right_best[u - offset]:
                    right_best[u - offset] = cost
                    right_plane[u - offset] = plane
        for u in range(width):
            plane = best_plane[u]
            if plane <= 0 or plane >= planes - 1 or texture[v, u] < min_texture:
                continue
            cost, cost_before, cost_after = best[u], before[u], after[u]
            if not (np.isfinite(cost_before) and np.isfinite(cost_after)):
                continue
            if second[u] < cost * (1.0 + uniqueness):
                continue
            match = u - (low + plane)
            if match < 0 or abs(right_plane[match] - plane) > lr_max:
                continue
            spread = max(cost_before, cost_after) - cost
            fraction = 0.0 if spread <= 0 else 0.5 * (cost_before - cost_after) / spread
            out[v, u] = low + plane + fraction
    return out


def _normalized(image: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(the image normalized over each pixel's `window` box, the box's standard
    deviation): (I - mean) / (std + CONTRAST_FLOOR), in units of the floor."""
    image = image.astype(np.float32)
    mean = cv2.blur(image, (window, window), borderType=cv2.BORDER_REFLECT)
    mean_sq = cv2.blur(image * image, (window, window), borderType=cv2.BORDER_REFLECT)
    std = np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))
    return (image - mean) * (CONTRAST_FLOOR / (std + CONTRAST_FLOOR)), std


def sweep_scale(geometry: RectifiedGeometry, settings: StereoConfig) -> int:
    """How many times smaller than the pair the sweep runs: `downsample`, halved back
    while the farthest plane (`z_max_m`) would keep fewer than
    `min_swept_disparity_px` pixels of disparity at that scale.

    Why: the sub-pixel fit's error is about a fixed fraction of a swept pixel, so the
    depth's relative error grows as the swept disparity shrinks. On a short baseline
    (0.1-0.2 m at f = 554 px: 9-18 px at 6 m) the halved pair leaves 5-9 px, its depth
    is 16-19 % bad on rocks (error over 2 %) where the full-resolution sweep's is 9 %,
    and the geometric pipeline splits the boulders along that noise (docs/stereo.md)."""
    scale = 1
    while (scale < settings.downsample and geometry.disparity_px(settings.z_max_m)
           / (2 * scale) >= settings.min_swept_disparity_px):
        scale *= 2
    return scale


def plane_sweep_disparity(left: np.ndarray, right: np.ndarray, geometry: RectifiedGeometry,
                          settings: StereoConfig) -> np.ndarray:
    """Disparity (full-resolution pixels, float32, NaN invalid) of a rectified grey pair.

    The sweep runs on the pair halved (cv2.pyrDown) until it is `sweep_scale` n times
    smaller, over n times fewer planes, and the disparity comes back to full
    resolution (each coarse pixel's value, times n, on its n x n pixels): 8 times less
    work at 2, for about 1.4 times the depth error (docs/perception.md). `window_px` is
    the window at `downsample`'s scale: where the sweep runs finer (a short baseline),
    its radius grows by as much, so it covers the same part of the picture."""
    scale = sweep_scale(geometry, settings)
    for _ in range(scale.bit_length() - 1):
        left, right = cv2.pyrDown(left), cv2.pyrDown(right)
    window = settings.window_px // 2 * (settings.downsample // scale) * 2 + 1
    low, high = disparity_range(geometry, settings)
    low, high = low // scale, -(-high // scale)
    height, width = left.shape[:2]
    high = min(high, width - window)
    if high - low < 2:
        return np.full((geometry.height, geometry.width), np.nan, np.float32)
    left, texture = _normalized(left, window)
    disparity = _sweep(left, _normalized(right, window)[0], low,
                       high - low + 1, window // 2, settings.window_shift_px, texture,
                       float(settings.min_texture), float(settings.uniqueness),
                       float(math.ceil(settings.lr_max_diff_px / scale)))
    if scale == 1:
        return disparity
    return scale * cv2.resize(disparity, (geometry.width, geometry.height),
                              interpolation=cv2.INTER_NEAREST)
