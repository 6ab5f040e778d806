"""Detector precision and recall at an IoU threshold (Niu et al. 2019: IoU 0.75).

Per image, detections are taken by descending score; each one is a true positive
when its best-overlapping counted truth box not yet taken has IoU >= `iou_min`, else
it is left out when it overlaps a box that is not counted (a boulder seen on too few
pixels) by IoU >= `IGNORE_IOU`, else it is a false positive (a second box on one
boulder included). Counted boxes no detection took are false negatives. Boxes are
(x0, y0, x1, y1), edges exclusive. Needs no PyTorch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IOU_MIN = 0.75
IGNORE_IOU = 0.5


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of `a` (N x 4) with every box of `b` (M x 4): N x M."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    width = np.clip(np.minimum(a[:, None, 2], b[None, :, 2])
                    - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    height = np.clip(np.minimum(a[:, None, 3], b[None, :, 3])
                     - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    common = width * height
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - common
    return np.where(union > 0, common / np.where(union > 0, union, 1.0), 0.0)


@dataclass
class DetectionCounts:
    true_positives: int = 0
    false_positives: int = 0
    false_negatives: int = 0
    images: int = 0

    def add(self, boxes: np.ndarray, scores: np.ndarray, truth: np.ndarray,
            ignored: np.ndarray | None = None, iou_min: float = IOU_MIN) -> None:
        """Score one image's detections against its truth."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        truth = np.asarray(truth, dtype=np.float64).reshape(-1, 4)
        ignored = (np.empty((0, 4)) if ignored is None
                   else np.asarray(ignored, dtype=np.float64).reshape(-1, 4))
        overlap = box_iou(boxes, truth)
        aside = box_iou(boxes, ignored)
        taken = np.zeros(len(truth), dtype=bool)
        for index in np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable"):
            free = np.where(taken, -1.0, overlap[index]) if len(truth) else np.empty(0)
            best = int(np.argmax(free)) if len(free) else -1
            if best >= 0 and free[best] >= iou_min:
                taken[best] = True
                self.true_positives += 1
            elif len(ignored) and aside[index].max() >= IGNORE_IOU:
                continue
            else:
                self.false_positives += 1
        self.false_negatives += int((~taken).sum())
        self.images += 1

    @property
    def precision(self) -> float:
        found = self.true_positives + self.false_positives
        return self.true_positives / found if found else 1.0

    @property
    def recall(self) -> float:
        present = self.true_positives + self.false_negatives
        return self.true_positives / present if present else 1.0

    def summary(self) -> dict[str, float]:
        return {"images": self.images, "true_positives": self.true_positives,
                "false_positives": self.false_positives,
                "false_negatives": self.false_negatives,
                "precision": self.precision, "recall": self.recall}
