"""Bird's-eye-view projection of a world-frame cloud (Kern et al. 2024, Algorithm 4).

The cloud is cut to the forward (world x) and side (world y) ranges and binned into
square pixels of `resolution_m`; pixel (row, col) covers
x in [x0 + col * res, x0 + (col + 1) * res), y in [y0 + row * res, y0 + (row + 1) * res)
with (x0, y0) the ranges' low ends, so image rows run along world +y and columns along
world +x (the paper's axes flipped into the world frame: z up, seen from above).
Channels, each 0..1 float32, empty pixels 0:

- `height`: the highest point's z, clipped to `height_range_m`, scaled to 0..1 (the
  paper's only channel);
- `intensity`: the mean sensor intensity of the pixel's points over the image's 99th
  percentile of pixel means (0 everywhere where the cloud has no intensity, e.g. a PLY
  file);
- `density`: the number of points over the image's 95th percentile of occupied-pixel
  counts, clipped at 1 (the density map of Kern et al., eq. 7, with the normaliser taken
  from the image so that it does not depend on the pixel stride or the sensor count).

The inverse map is `pixel_of_point` (flat pixel index per input point, -1 outside the
ranges): masks come back to the points through it, and `x_map`/`y_map`/`z_map` hold
the highest point of each pixel as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from edge.config import Config

#: the channels this projection makes, in the order a model card may name them
CHANNELS = ("height", "intensity", "density")
INTENSITY_PERCENTILE = 99.0
DENSITY_PERCENTILE = 95.0
#: pixel size of data sets and training when the config names none (the shipped model's)
DEFAULT_RESOLUTION_M = 0.02


@dataclass(frozen=True, slots=True)
class BevGrid:
    """The image geometry: ranges (metres, world frame), pixel size, height clip."""

    fwd_range_m: tuple[float, float]  # world x
    side_range_m: tuple[float, float]  # world y
    resolution_m: float
    height_range_m: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols): the side range over the forward range, whole pixels."""
        rows = int(math.ceil((self.side_range_m[1] - self.side_range_m[0]) / self.resolution_m
                             - 1e-9))
        cols = int(math.ceil((self.fwd_range_m[1] - self.fwd_range_m[0]) / self.resolution_m
                             - 1e-9))
        return rows, cols

    def pixel_centres_m(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """World (x, y) of pixel centres, K x 2."""
        x = self.fwd_range_m[0] + (np.asarray(cols, dtype=np.float64) + 0.5) * self.resolution_m
        y = self.side_range_m[0] + (np.asarray(rows, dtype=np.float64) + 0.5) * self.resolution_m
        return np.column_stack([x, y])


def grid_from_config(config: Config, resolution_m: float) -> BevGrid:
    """The grid of `[pipeline.bev]` (ranges default to `[site.grate]`) at `resolution_m`."""
    bev, grate = config.pipeline.bev, config.site.grate
    return BevGrid(fwd_range_m=tuple(bev.fwd_range_m or grate.x_range),
                   side_range_m=tuple(bev.side_range_m or grate.y_range),
                   resolution_m=float(resolution_m),
                   height_range_m=tuple(bev.height_range_m))


@dataclass(frozen=True, slots=True)
class BevImage:
    """One projected cloud: the channels (C x H x W float32, in `channels` order), the
    inverse map and the per-pixel point counts."""

    grid: BevGrid
    channels: tuple[str, ...]
    image: np.ndarray
    pixel_of_point: np.ndarray  # N int64, flat row * W + col, -1 outside the ranges
    counts: np.ndarray  # H x W int32
    top_point: np.ndarray  # H x W int64: index of the highest point, -1 empty

    def _map(self, points_m: np.ndarray, axis: int) -> np.ndarray:
        values = np.zeros(self.counts.shape, dtype=np.float32)
        occupied = self.top_point >= 0
        values[occupied] = points_m[self.top_point[occupied], axis]
        return values

    def xyz_maps(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """X_map, Y_map, Z_map of Algorithm 4: the highest point of each pixel (0 empty)."""
        return self._map(points_m, 0), self._map(points_m, 1), self._map(points_m, 2)

    def points_of_pixels(self, flat_pixels: np.ndarray) -> np.ndarray:
        """Indices of the points that fall into any of `flat_pixels`."""
        wanted = np.zeros(self.counts.size, dtype=bool)
        wanted[np.asarray(flat_pixels, dtype=np.int64)] = True
        inside = self.pixel_of_point >= 0
        return np.flatnonzero(inside & wanted[np.maximum(self.pixel_of_point, 0)])


def project(points_m: np.ndarray, grid: BevGrid, *, intensity: np.ndarray | None = None,
            channels: tuple[str, ...] = CHANNELS) -> BevImage:
    """Algorithm 4 for an N x 3 world-frame cloud: the BEV image and its inverse map."""
    unknown = [name for name in channels if name not in CHANNELS]
    if unknown:
        raise ValueError(f"bev: unknown channel {unknown[0]!r} (known: {', '.join(CHANNELS)})")
    points = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
    rows, cols = grid.shape
    level = (np.zeros(len(points), dtype=np.float32) if intensity is None
             else np.ascontiguousarray(intensity, dtype=np.float32).reshape(-1))
    if len(level) != len(points):
        raise ValueError(f"bev: {len(level)} intensities for {len(points)} points")
    pixel, counts, top, height, level_sum = _bin(
        points, level, grid.fwd_range_m[0], grid.side_range_m[0], grid.resolution_m, rows, cols,
        grid.height_range_m[0], grid.height_range_m[1])
    counts, top = counts.reshape(rows, cols), top.reshape(rows, cols)
    occupied = counts > 0
    planes = {}
    span = grid.height_range_m[1] - grid.height_range_m[0]
    planes["height"] = np.where(occupied, (height - grid.height_range_m[0]) / span, 0.0)
    mean_level = np.where(occupied, level_sum / np.maximum(counts, 1), 0.0)
    planes["intensity"] = _normalised(mean_level, occupied, INTENSITY_PERCENTILE)
    planes["density"] = _normalised(counts.astype(np.float64), occupied, DENSITY_PERCENTILE)
    image = np.stack([planes[name] for name in channels]).astype(np.float32)
    return BevImage(grid, tuple(channels), image, pixel, counts, top)


def _normalised(values: np.ndarray, occupied: np.ndarray, percentile: float) -> np.ndarray:
    if not occupied.any():
        return np.zeros_like(values)
    scale = float(np.percentile(values[occupied], percentile))
    if scale <= 0:
        return np.zeros_like(values)
    return np.clip(values / scale, 0.0, 1.0)


@numba.njit(cache=True, nogil=True)
def _bin(points, level, x0, y0, res, rows, cols, low_z, high_z):  # pragma: no cover - jit
    """Per point its flat pixel (-1 outside); per pixel count, highest point, clipped
    height, intensity sum. One pass, where numpy's scatter-max needed a sort."""
    n = points.shape[0]
    pixel = np.full(n, -1, dtype=np.int64)
    counts = np.zeros(rows * cols, dtype=np.int32)
    top = np.full(rows * cols, -1, dtype=np.int64)
    height = np.zeros(rows * cols, dtype=np.float64)
    level_sum = np.zeros(rows * cols, dtype=np.float64)
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        col = int(math.floor((x - x0) / res))
        row = int(math.floor((y - y0) / res))
        if row < 0 or row >= rows or col < 0 or col >= cols:
            continue
        flat = row * cols + col
        pixel[i] = flat
        if counts[flat] == 0 or z > points[top[flat], 2]:
            top[flat] = i
            height[flat] = min(max(z, low_z), high_z)
        counts[flat] += 1
        level_sum[flat] += level[i]
    return pixel, counts, top, height.reshape(rows, cols), level_sum.reshape(rows, cols)
