"""Instance masks from the raw outputs of the two BEV model formats (numpy + OpenCV).

`edge` (the project's own network): one output, 4 x H x W planes (`EDGE_OUTPUTS`):
foreground and centre-heatmap logits, offsets (row, col) from each pixel to its
instance's centre in units of the card's `offset_scale_px`. Centres are heatmap peaks
(the maximum of their 5 x 5 neighbourhood, at least `centre_min`); every foreground
pixel joins the centre nearest to where its offset points (Panoptic-DeepLab's
grouping).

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

import cv2
import numpy as np

PEAK_WINDOW_PX = 5
NMS_IOU = 0.7
MASK_THRESHOLD = 0.5


def _sigmoid(values: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-values))


def decode_edge(planes: np.ndarray, occupied: np.ndarray, *, foreground_min: float,
                centre_min: float, offset_scale_px: float, min_pixels: int) -> np.ndarray:
    """Instance map of an `edge` model's 4 x H x W output; only `occupied` pixels (those
    with points) can be foreground."""
    rows, cols = occupied.shape
    planes = planes[:, :rows, :cols]
    foreground = (_sigmoid(planes[0]) > foreground_min) & occupied
    heat = _sigmoid(planes[1]).astype(np.float32)
    kernel = np.ones((PEAK_WINDOW_PX, PEAK_WINDOW_PX), np.uint8)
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
