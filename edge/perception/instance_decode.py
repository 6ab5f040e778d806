"""Instance masks from the raw outputs of the two BEV model formats (numpy + OpenCV).

`edge` (the project's own network): one output, 4 x H x W planes (`EDGE_OUTPUTS`):
foreground and centre-heatmap logits, offsets (row, col) from each pixel to its
instance's centre in units of the card's `offset_scale_px`. Centres are heatmap peaks
(the maximum of their 5 x 5 neighbourhood, or `peak_window_px`'s, at least
`centre_min`); every foreground
pixel joins the centre nearest to where its offset points (Panoptic-DeepLab's
grouping). A model with the fifth, instance-boundary plane (`BOUNDARY_OUTPUTS`) may be
grouped by it instead (`decode_edge_boundaries`): the foreground away from boundaries
(probability under `boundary_max`) falls into 4-connected pieces, one instance each,
and the rest of the foreground joins them by a watershed on the boundary probability
(the least boundary-like pixel next to a piece first), so an instance is one connected
piece and two rocks meet where the model sees the edge between them. A model with the
sixth, interior-distance plane (`DISTANCE_OUTPUTS`: each pixel's distance to its
instance's edge over the instance's largest, 1 at its innermost pixel) may be grouped by
that (`decode_edge_distance`): the foreground over `distance_min` falls into 4-connected
cores, one instance each, and the rest joins them by the watershed on the distance (the
innermost pixel next to a core first), so touching rocks part where the distance between
their cores is lowest, whatever their sizes.

`ultralytics-seg` (an Ultralytics YOLOv8/YOLO11 segmentation export, decoded here
without Ultralytics): output 0 is 1 x (4 + classes + M) x N (box centre x, y, width,
height in input pixels, class scores, M mask coefficients per candidate), output 1 is
1 x M x h x w mask prototypes. Candidates above `score_min` go through class-agnostic
NMS (IoU 0.7, as Ultralytics predicts); each kept mask is sigmoid(coefficients .
prototypes), resized to the input, cut to its box and thresholded at 0.5; where masks
overlap the higher score wins.

Both return an H x W int32 instance map (-1 none); instances smaller than
`min_pixels` are dropped and the rest numbered 0.. in order.
"""

from __future__ import annotations

import heapq

import cv2
import numba
import numpy as np

#: output planes of an `edge`-format BEV model, in order ...
EDGE_OUTPUTS = ("foreground", "centre", "offset_row", "offset_col")
#: ... and of one with the instance-boundary plane after them
BOUNDARY_OUTPUTS = (*EDGE_OUTPUTS, "boundary")
#: ... and of one with the interior-distance plane after those
DISTANCE_OUTPUTS = (*BOUNDARY_OUTPUTS, "distance")
PEAK_WINDOW_PX = 5
NMS_IOU = 0.7
MASK_THRESHOLD = 0.5


def _sigmoid(values: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-values))


def decode_edge(planes: np.ndarray, occupied: np.ndarray, *, foreground_min: float,
                centre_min: float, offset_scale_px: float, min_pixels: int,
                peak_window_px: int = PEAK_WINDOW_PX) -> np.ndarray:
    """Instance map of an `edge` model's 4 x H x W output; only `occupied` pixels (those
    with points) can be foreground. A wider `peak_window_px` (odd) keeps one centre
    where a long rock's heatmap has two bumps, and may merge two small rocks'."""
    rows, cols = occupied.shape
    planes = planes[:, :rows, :cols]
    foreground = (_sigmoid(planes[0]) > foreground_min) & occupied
    heat = _sigmoid(planes[1]).astype(np.float32)
    kernel = np.ones((peak_window_px, peak_window_px), np.uint8)
    peaks = (heat >= cv2.dilate(heat, kernel)) & (heat >= centre_min)
    instances = np.full((rows, cols), -1, dtype=np.int32)
    peak_r, peak_c = np.nonzero(peaks)
    if len(peak_r) == 0 or not foreground.any():
        return instances
    rr, cc = np.nonzero(foreground)
    vote_r = rr + planes[2, rr, cc] * offset_scale_px
    vote_c = cc + planes[3, rr, cc] * offset_scale_px
    centres = np.column_stack([peak_r, peak_c]).astype(np.float32)
    votes = np.column_stack([vote_r, vote_c]).astype(np.float32)
    # nearest centre per vote: |v|^2 - 2 v.c + |c|^2, the |v|^2 term is common
    distance = (centres ** 2).sum(axis=1)[None, :] - 2.0 * votes @ centres.T
    instances[rr, cc] = np.argmin(distance, axis=1).astype(np.int32)
    return _compact(instances, min_pixels)


def decode_edge_boundaries(planes: np.ndarray, occupied: np.ndarray, *,
                           foreground_min: float, boundary_max: float, min_pixels: int
                           ) -> np.ndarray:
    """Instance map of an `edge` model's 5 x H x W output (`BOUNDARY_OUTPUTS`), grouped by
    its boundary plane; only `occupied` pixels can be foreground. A piece of foreground
    without any pixel under `boundary_max` is an instance of its own."""
    rows, cols = occupied.shape
    planes = planes[:, :rows, :cols]
    foreground = (_sigmoid(planes[0]) > foreground_min) & occupied
    boundary = _sigmoid(planes[4].astype(np.float64))
    return _grow_cores(foreground & (boundary < boundary_max), foreground, boundary,
                       min_pixels)


def decode_edge_distance(planes: np.ndarray, occupied: np.ndarray, *,
                         foreground_min: float, distance_min: float, min_pixels: int
                         ) -> np.ndarray:
    """Instance map of an `edge` model's 6 x H x W output (`DISTANCE_OUTPUTS`), grouped by
    its interior-distance plane; only `occupied` pixels can be foreground. A piece of
    foreground without any pixel over `distance_min` is an instance of its own."""
    rows, cols = occupied.shape
    planes = planes[:, :rows, :cols]
    foreground = (_sigmoid(planes[0]) > foreground_min) & occupied
    distance = _sigmoid(planes[5].astype(np.float64))
    return _grow_cores(foreground & (distance > distance_min), foreground, -distance,
                       min_pixels)


def _grow_cores(cores: np.ndarray, foreground: np.ndarray, cost: np.ndarray,
                min_pixels: int) -> np.ndarray:
    """The 4-connected pieces of `cores` (within `foreground`) as instances, the rest of
    the foreground joined to them by the watershed on `cost` (the lowest first); a piece
    of foreground no core reaches becomes an instance of its own."""
    _, pieces = cv2.connectedComponents(cores.astype(np.uint8), connectivity=4)
    seeds = pieces.astype(np.int32) - 1
    instances = watershed(seeds, foreground, cost)
    left = (foreground & (instances < 0)).astype(np.uint8)
    if left.any():
        _, rest = cv2.connectedComponents(left, connectivity=4)
        base = int(instances.max()) + 1
        instances[rest > 0] = base + rest[rest > 0] - 1
    return _compact(instances, min_pixels)


@numba.njit(cache=True, nogil=True)
def watershed(seeds: np.ndarray, mask: np.ndarray, cost: np.ndarray
               ) -> np.ndarray:  # pragma: no cover - compiled
    """Seeded watershed (Meyer's flooding) on a 4-connected grid: the `mask` pixels
    join the labelled neighbour's instance in order of their `cost`, the lowest
    first (ties: the first queued); pixels no seed reaches stay -1."""
    rows, cols = seeds.shape
    out = seeds.copy()
    heap = [(0.0, np.int64(0), np.int64(0), np.int64(0), np.int64(0))]
    heap.pop()
    order = 0
    steps = ((-1, 0), (1, 0), (0, -1), (0, 1))
    for r in range(rows):
        for c in range(cols):
            if out[r, c] < 0:
                continue
            for dr, dc in steps:
                rr, cc = r + dr, c + dc
                if 0 <= rr < rows and 0 <= cc < cols and mask[rr, cc] and out[rr, cc] < 0:
                    heapq.heappush(heap, (cost[rr, cc], np.int64(order), np.int64(rr),
                                          np.int64(cc), np.int64(out[r, c])))
                    order += 1
    while len(heap) > 0:
        _, _, r, c, label = heapq.heappop(heap)
        if out[r, c] >= 0:
            continue
        out[r, c] = label
        for dr, dc in steps:
            rr, cc = r + dr, c + dc
            if 0 <= rr < rows and 0 <= cc < cols and mask[rr, cc] and out[rr, cc] < 0:
                heapq.heappush(heap, (cost[rr, cc], np.int64(order), np.int64(rr),
                                      np.int64(cc), label))
                order += 1
    return out


def decode_ultralytics_seg(boxes: np.ndarray, prototypes: np.ndarray, size: tuple[int, int],
                           *, score_min: float, classes: int, min_pixels: int,
                           occupied: np.ndarray | None = None) -> np.ndarray:
    """Instance map (`size` = input H, W) of an Ultralytics segmentation export's outputs
    (`boxes`: 1 x (4 + classes + M) x N, `prototypes`: 1 x M x h x w)."""
    height, width = size
    candidates = np.asarray(boxes, dtype=np.float32)[0].T  # N x (4 + classes + M)
    protos = np.asarray(prototypes, dtype=np.float32)[0]
    masks_count = protos.shape[0]
    if candidates.shape[1] != 4 + classes + masks_count:
        raise ValueError(f"ultralytics-seg: output 0 has {candidates.shape[1]} rows per "
                         f"candidate, expected 4 + {classes} classes + {masks_count} "
                         f"mask coefficients")
    scores = candidates[:, 4:4 + classes].max(axis=1)
    keep = np.flatnonzero(scores >= score_min)
    instances = np.full((height, width), -1, dtype=np.int32)
    if len(keep) == 0:
        return instances
    cx, cy, w, h = (candidates[keep, i] for i in range(4))
    rects = np.column_stack([cx - w / 2, cy - h / 2, w, h]).astype(np.float32)
    chosen = cv2.dnn.NMSBoxes(rects.tolist(), scores[keep].tolist(), score_min, NMS_IOU)
    chosen = np.asarray(chosen, dtype=np.int64).reshape(-1)
    if len(chosen) == 0:
        return instances
    picked = keep[chosen]
    coefficients = candidates[picked, 4 + classes:]
    proto_h, proto_w = protos.shape[1:]
    logits = (coefficients @ protos.reshape(masks_count, -1)).reshape(-1, proto_h, proto_w)
    order = np.argsort(scores[picked], kind="stable")  # paint low scores first
    for rank in order:
        mask = cv2.resize(_sigmoid(logits[rank]).astype(np.float32), (width, height),
                          interpolation=cv2.INTER_LINEAR) > MASK_THRESHOLD
        x0, y0, bw, bh = rects[chosen[rank]]
        box = np.zeros_like(mask)
        box[max(int(np.floor(y0)), 0):max(int(np.ceil(y0 + bh)), 0),
            max(int(np.floor(x0)), 0):max(int(np.ceil(x0 + bw)), 0)] = True
        instances[mask & box] = rank
    if occupied is not None:
        instances[:occupied.shape[0], :occupied.shape[1]][~occupied] = -1
    return _compact(instances, min_pixels)


def _compact(instances: np.ndarray, min_pixels: int) -> np.ndarray:
    """Instances under `min_pixels` dropped, the others renumbered 0.. in label order."""
    labelled = instances >= 0
    if not labelled.any():
        return instances
    sizes = np.bincount(instances[labelled])
    renumber = np.full(len(sizes), -1, dtype=np.int32)
    kept = np.flatnonzero(sizes >= min_pixels)
    renumber[kept] = np.arange(len(kept), dtype=np.int32)
    out = np.full_like(instances, -1)
    out[labelled] = renumber[instances[labelled]]
    return out
