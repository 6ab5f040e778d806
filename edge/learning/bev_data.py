"""BEV training samples: the projected image and its instance map, and the targets the
`edge` model format learns (foreground, instance-centre heatmap, offsets to the centre).

The instance of a pixel is the simulator's truth id most of its points carry
(`instance_map`); pixels of mostly dust, flying pixels or nothing are background.
An instance's centre is the mean of its pixels' centres. The heatmap is a Gaussian of
`CENTRE_SIGMA_M` (or a training's own sigma) around each centre (the peak 1 exactly at
the centre pixel; a narrower one keeps apart the peaks of touching rocks whose centres
lie a few pixels apart, which the wide one's fuse); offsets
are (row, col) from a pixel to its instance's centre, in pixels over `OFFSET_SCALE_PX`.
A model that also has the `boundary` plane (`BOUNDARY_OUTPUTS`) learns where an instance
touches another: a pixel whose 3 x 3 neighbourhood holds a pixel of another instance
(background does not count: the foreground plane draws that edge). Touching boulders
are told apart by the valley between them, which a few convolutions see, where an
offset must reach the centre of a rock up to 25 pixels away. A model that also has the
`distance` plane (`DISTANCE_OUTPUTS`) learns each pixel's distance to the nearest pixel
outside its instance (`interior_distance`), over the largest in the instance: 1 at every
instance's innermost pixel, whatever its size, falling to the edge it shares with a
neighbour, so the cores of touching rocks stand apart (a deep watershed's energy).

The offsets' loss weighs each pixel by `offset_weights`: by its instance's size to the
power `size_power` (1: every instance alike in total, its pixels share one weight
however many they are, so the offsets of a small rock touching a large one count as
much as the large one's: trained by area, they point at the large one's centre; 0.5:
an instance's total grows with the square root of its size, between that and by area),
and a pixel near another instance (within `FOCUS_REACH_PX`) `FOCUS_WEIGHT` times its
share, where grouping goes wrong. The heatmap needs no such weights: each instance has
one Gaussian of the same size.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from edge.config import Config
from edge.learning import sample_sets
from edge.learning.scenes import SceneSpec, make_scene
from edge.perception.bev import BevGrid, project

CENTRE_SIGMA_M = 0.045
OFFSET_SCALE_PX = 32.0
#: an instance of fewer pixels weighs what one of this many does (fragments, gravel)
MIN_WEIGHED_PX = 50
#: offsets within this many pixels of another instance weigh FOCUS_WEIGHT times more
FOCUS_REACH_PX = 3
FOCUS_WEIGHT = 3.0


@dataclass(frozen=True)
class BevSample:
    image: np.ndarray  # C x H x W float32
    instances: np.ndarray  # H x W int32, -1 background, 0.. instance


def pixel_majority(pixel_of_point: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Per flat pixel (`size` of them) the value most of its points carry (ties: the
    smaller), -1 for a pixel without points; values are ids >= -1 (-1 may win)."""
    inside = pixel_of_point >= 0
    pixels = pixel_of_point[inside]
    chosen = np.asarray(values, dtype=np.int64)[inside]
    out = np.full(size, -1, dtype=np.int64)
    if len(pixels) == 0:
        return out
    span = int(chosen.max()) + 2
    pairs, counts = np.unique(pixels * span + (chosen + 1), return_counts=True)
    pixel, value = pairs // span, pairs % span - 1
    order = np.lexsort((-counts, pixel))  # per pixel, the most frequent id first
    first = np.ones(len(order), dtype=bool)
    first[1:] = pixel[order][1:] != pixel[order][:-1]
    out[pixel[order][first]] = value[order][first]
    return out


def instance_map(pixel_of_point: np.ndarray, ids: np.ndarray, shape: tuple[int, int]
                 ) -> np.ndarray:
    """H x W instance indices 0..K-1 (in order of id), -1 none: each pixel takes the id
    most of its points carry (-1, dust or nothing, may win). Every point of a pixel gets
    the pixel's label when masks come back to the points, so the majority is the label
    that loses the fewest points; it also keeps a pixel whose top is a dust return."""
    winner = pixel_majority(pixel_of_point, ids, shape[0] * shape[1])
    out = np.full(len(winner), -1, dtype=np.int32)
    known = winner >= 0
    _, compact = np.unique(winner[known], return_inverse=True)
    out[known] = compact.astype(np.int32)
    return out.reshape(shape)


def targets(instances: np.ndarray, resolution_m: float, boundary: bool = False,
            weights: bool = False, size_power: float = 1.0, distance: bool = False,
            centre_sigma_m: float = CENTRE_SIGMA_M) -> np.ndarray:
    """4 x H x W float32: foreground, heatmap (Gaussians of `centre_sigma_m`, at least
    one pixel), offset row, offset col (EDGE_OUTPUTS);
    with `boundary` the instance-boundary plane next (BOUNDARY_OUTPUTS), with `distance`
    as well the interior distance after it (DISTANCE_OUTPUTS); with `weights` the
    offsets' weights (`offset_weights` with `size_power`) last, a plane no model
    predicts."""
    rows, cols = instances.shape
    distance = distance and boundary
    out = np.zeros((4 + boundary + distance + weights, rows, cols), dtype=np.float32)
    out[0] = instances >= 0
    if boundary:
        out[4] = instance_boundaries(instances)
    if distance:
        out[5] = interior_distance(instances)
    if weights:
        out[-1] = offset_weights(instances, size_power)
    sigma = max(centre_sigma_m / resolution_m, 1.0)
    reach = int(np.ceil(3 * sigma))
    count = int(instances.max()) + 1 if instances.size else 0
    rr, cc = np.nonzero(instances >= 0)
    labels = instances[rr, cc]
    if count == 0:
        return out
    sizes = np.bincount(labels, minlength=count)
    centre_r = np.bincount(labels, weights=rr, minlength=count) / np.maximum(sizes, 1)
    centre_c = np.bincount(labels, weights=cc, minlength=count) / np.maximum(sizes, 1)
    out[2, rr, cc] = (centre_r[labels] - rr) / OFFSET_SCALE_PX
    out[3, rr, cc] = (centre_c[labels] - cc) / OFFSET_SCALE_PX
    for k in range(count):
        if sizes[k] == 0:
            continue
        r0, c0 = int(round(centre_r[k])), int(round(centre_c[k]))
        top, bottom = max(r0 - reach, 0), min(r0 + reach + 1, rows)
        left, right = max(c0 - reach, 0), min(c0 + reach + 1, cols)
        if top >= bottom or left >= right:
            continue
        yy, xx = np.mgrid[top:bottom, left:right]
        blob = np.exp(-((yy - r0) ** 2 + (xx - c0) ** 2) / (2 * sigma * sigma))
        out[1, top:bottom, left:right] = np.maximum(out[1, top:bottom, left:right], blob)
    return out


def offset_weights(instances: np.ndarray, size_power: float = 1.0) -> np.ndarray:
    """H x W float32, 0 on background: 1 / the pixel's instance's size (at least
    `MIN_WEIGHED_PX`) to the power `size_power`, times `FOCUS_WEIGHT` within
    `FOCUS_REACH_PX` of another instance; scaled so the foreground's mean is 1 (a loss
    may sum them as pixels)."""
    out = np.zeros(instances.shape, dtype=np.float32)
    inside = instances >= 0
    if not inside.any():
        return out
    labels = instances[inside]
    sizes = np.bincount(labels)
    out[inside] = np.maximum(sizes[labels], MIN_WEIGHED_PX) ** -float(size_power)
    near = instance_boundaries(instances, FOCUS_REACH_PX)
    out[near] *= FOCUS_WEIGHT
    out[inside] /= out[inside].mean()
    return out


def interior_distance(instances: np.ndarray) -> np.ndarray:
    """H x W float32 in 0..1, 0 on background: each instance pixel's Euclidean distance
    to the nearest pixel not of its instance (background, another instance, or beyond
    the image), over the largest such distance in its instance."""
    out = np.zeros(instances.shape, dtype=np.float32)
    labels = np.pad(instances.astype(np.int32), 1, constant_values=-1)
    for k, (rows, cols) in enumerate(_instance_boxes(labels)):
        if rows is None:
            continue
        window = (slice(rows.start - 1, rows.stop + 1), slice(cols.start - 1, cols.stop + 1))
        mine = (labels[window] == k).astype(np.uint8)
        dist = cv2.distanceTransform(mine, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        top = float(dist.max())
        if top > 0:
            inner = out[rows.start - 1:rows.stop - 1, cols.start - 1:cols.stop - 1]
            here = mine[1:-1, 1:-1] > 0
            inner[here] = dist[1:-1, 1:-1][here] / top
    return out


def _instance_boxes(labels: np.ndarray) -> list[tuple[slice | None, slice | None]]:
    """Per label 0..max of `labels` (-1 none), the bounding rows and columns (None for a
    label without pixels)."""
    count = int(labels.max()) + 1 if labels.size else 0
    rr, cc = np.nonzero(labels >= 0)
    found = labels[rr, cc]
    boxes: list[tuple[slice | None, slice | None]] = [(None, None)] * count
    if count == 0:
        return boxes
    low_r, low_c = np.full(count, labels.shape[0]), np.full(count, labels.shape[1])
    high_r, high_c = np.full(count, -1), np.full(count, -1)
    np.minimum.at(low_r, found, rr)
    np.maximum.at(high_r, found, rr)
    np.minimum.at(low_c, found, cc)
    np.maximum.at(high_c, found, cc)
    for k in range(count):
        if high_r[k] >= 0:
            boxes[k] = (slice(int(low_r[k]), int(high_r[k]) + 1),
                        slice(int(low_c[k]), int(high_c[k]) + 1))
    return boxes


def instance_boundaries(instances: np.ndarray, reach_px: int = 1) -> np.ndarray:
    """H x W bool: the pixels of an instance with a pixel of another instance (not
    background) within `reach_px` (a square: 1, its 8 neighbours)."""
    labels = instances.astype(np.int32)
    kernel = np.ones((2 * reach_px + 1, 2 * reach_px + 1), np.uint8)
    # background as the largest label for the minimum, the smallest for the maximum
    low = np.where(labels >= 0, labels, np.iinfo(np.int32).max).astype(np.float32)
    high = labels.astype(np.float32)
    lowest = cv2.erode(low, kernel, borderType=cv2.BORDER_REPLICATE)
    highest = cv2.dilate(high, kernel, borderType=cv2.BORDER_REPLICATE)
    return (labels >= 0) & ((lowest < labels) | (highest > labels))


def simulated_sample(config: Config, grid: BevGrid, channels: tuple[str, ...],
                     spec: SceneSpec, seed: int, index: int) -> BevSample:
    """Scene `index` of `seed` rendered, fused and projected, with its instances."""
    cloud = make_scene(config, spec, seed, index).cloud
    bev = project(cloud.points_m, grid, intensity=cloud.intensity, channels=channels)
    truth = (cloud.truth_ids if cloud.truth_ids is not None
             else np.full(len(cloud.points_m), -1, dtype=np.int32))
    return BevSample(bev.image, instance_map(bev.pixel_of_point, truth, bev.counts.shape))


def cached_sample(cache: Path | None, config: Config, grid: BevGrid,
                  channels: tuple[str, ...], spec: SceneSpec, seed: int, index: int
                  ) -> BevSample:
    """`simulated_sample`, kept in `cache` (a directory; `sample_sets.stored_sample`)
    under a name made of everything the sample depends on (the config but its
    `[pipeline]`, whose share is the grid; the source of the simulator and of the
    sample's making, `sample_sets.source_digest`), so a second training run on the same
    scenes skips the simulator and a changed simulator never reads the old scenes."""
    make = functools.partial(simulated_sample, config, grid, channels, spec, seed, index)
    if cache is None:
        return make()
    scene_keys = config.model_dump(mode="json", exclude={"pipeline"})  # the grid has its part
    code = sample_sets.source_digest(sample_sets.SIMULATOR_PACKAGE, __name__,
                                     "edge.learning.scenes", "edge.perception.bev",
                                     "edge.perception.fusion")
    key = hashlib.sha256(repr((scene_keys, grid, channels, spec, seed, index, code)
                              ).encode()).hexdigest()[:20]
    return sample_sets.stored_sample(cache / f"bev_{seed}_{index}_{key}.npz", BevSample, make)


def simulated_samples(config: Config, grid: BevGrid, channels: tuple[str, ...],
                      spec: SceneSpec, seed: int, indices: range, progress: bool = False,
                      workers: int = 1, cache: Path | None = None) -> list[BevSample]:
    """One sample per scene index, in index order; `workers` > 1 simulates in that many
    processes (each scene depends on its seed pair only, so the samples are the same)."""
    make = functools.partial(cached_sample, cache, config, grid, channels, spec, seed)
    return sample_sets.simulated_samples(make, indices, progress=progress, workers=workers,
                                         chunksize=4)
