"""The paper's metrics for a segmenter on simulated scenes (Kern et al. 2024, sec. 3.6).

Matching follows `edge.perception.scoring` (point IoU >= 0.5, the cluster holds the
majority of the boulder and of no other boulder): a matched boulder counts one-to-one.
Over the matched boulders: mean point IoU; ED_XY, the XY distance between the rock's
reported centroid (`Rock.centroid_m`: V1 or V2) and the boulder's visible centroid (the
mean of its points in the cloud); MAE per axis; e_norm per axis, MAE over the
boulder's visible size on that axis (the paper's s_axis), as a percentage; R^2 per
axis of reported against true centroids.

Kern et al. measure IoU on the BEV image instead (binary rock/background masks against
labelled ones, MATLAB's mean IoU over the two classes): given the scene's BEV pixel of
every point, `add` also scores the pixels, each pixel the label (and the truth id)
most of its points carry: `mask_iou_px`, the mean pixel IoU of the matched boulders'
masks, and `paper_miou`, the mean of the rock and background IoU of the data set's
pooled confusion matrix (rock: any rock's pixels, gravel too). Point IoU is the
stricter measure: a top view hides the points under an overhang from the pixels but
not from the points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from edge.learning.bev_data import pixel_majority
from edge.model import Segmentation
from edge.perception.scoring import IOU_MIN

MIN_VISIBLE_POINTS = 300


@dataclass
class PaperMetrics:
    boulders: int = 0
    matched: int = 0
    ious: list[float] = field(default_factory=list)
    predicted_m: list[np.ndarray] = field(default_factory=list)
    truth_m: list[np.ndarray] = field(default_factory=list)
    size_m: list[np.ndarray] = field(default_factory=list)
    mask_ious_px: list[float] = field(default_factory=list)
    #: pooled pixel counts: rock in both, rock in the truth only, in the prediction only,
    #: rock in neither
    confusion_px: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=np.int64))

    def add(self, points_m: np.ndarray, segmentation: Segmentation, truth_ids: np.ndarray,
            boulder_ids: frozenset[int] | set[int],
            min_points: int = MIN_VISIBLE_POINTS,
            pixels: tuple[np.ndarray, int] | None = None) -> None:
        """One scene; `pixels` (the BEV pixel of each point, -1 outside, and the image's
        pixel count) adds the pixel measures."""
        labels = np.asarray(segmentation.labels)
        truth_ids = np.asarray(truth_ids)
        truth_px = pred_px = None
        if pixels is not None:
            pixel_of_point, size = pixels
            truth_px = pixel_majority(pixel_of_point, truth_ids, size)
            pred_px = pixel_majority(pixel_of_point, labels, size)
            rock_t, rock_p = truth_px >= 0, pred_px >= 0
            self.confusion_px += [np.sum(rock_t & rock_p), np.sum(rock_t & ~rock_p),
                                  np.sum(~rock_t & rock_p), np.sum(~rock_t & ~rock_p)]
        ids, sizes = np.unique(truth_ids[truth_ids >= 0], return_counts=True)
        truth_size = dict(zip(ids.tolist(), sizes.tolist(), strict=True))
        boulders = [i for i in truth_size if i in boulder_ids and truth_size[i] >= min_points]
        self.boulders += len(boulders)
        if not boulders:
            return
        clusters, cluster_sizes = np.unique(labels[labels >= 0], return_counts=True)
        cluster_size = dict(zip(clusters.tolist(), cluster_sizes.tolist(), strict=True))
        both = (labels >= 0) & (truth_ids >= 0)
        pairs, shared = np.unique(np.column_stack([truth_ids[both], labels[both]]), axis=0,
                                  return_counts=True)
        holds: dict[int, int] = {}
        best: dict[int, tuple[float, int, bool]] = {}
        for (truth, cluster), common in zip(pairs.tolist(), shared.tolist(), strict=True):
            majority = common * 2 > truth_size[truth]
            if truth in boulders and majority:
                holds[cluster] = holds.get(cluster, 0) + 1
            iou = common / (truth_size[truth] + cluster_size[cluster] - common)
            if iou >= best.get(truth, (0.0, -1, False))[0]:
                best[truth] = (iou, cluster, majority)
        centroid = {rock.id: rock.centroid_m for rock in segmentation.rocks}
        for truth in boulders:
            iou, cluster, majority = best.get(truth, (0.0, -1, False))
            if iou < IOU_MIN or not majority or holds.get(cluster, 0) > 1:
                continue
            visible = points_m[truth_ids == truth]
            self.matched += 1
            self.ious.append(float(iou))
            self.predicted_m.append(np.asarray(centroid[cluster], dtype=float))
            self.truth_m.append(visible.mean(axis=0))
            self.size_m.append(np.ptp(visible, axis=0))
            if truth_px is not None and pred_px is not None:
                mask_t, mask_p = truth_px == truth, pred_px == cluster
                union = np.sum(mask_t | mask_p)
                self.mask_ious_px.append(float(np.sum(mask_t & mask_p) / union) if union
                                         else 0.0)

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {
            "boulders": self.boulders, "matched": self.matched,
            "one_to_one": self.matched / self.boulders if self.boulders else 1.0}
        both, truth_only, pred_only, neither = (int(v) for v in self.confusion_px)
        if both + truth_only + pred_only:
            rock = both / (both + truth_only + pred_only)
            background = neither / max(neither + truth_only + pred_only, 1)
            out["paper_miou"] = (rock + background) / 2
        if self.mask_ious_px:
            out["mask_iou_px"] = float(np.mean(self.mask_ious_px))
        if not self.matched:
            return out
        predicted, truth = np.array(self.predicted_m), np.array(self.truth_m)
        size = np.maximum(np.array(self.size_m), 1e-6)
        error = np.abs(predicted - truth)
        out["mean_iou"] = float(np.mean(self.ious))
        out["ed_xy_m"] = float(np.mean(np.hypot(error[:, 0], error[:, 1])))
        for axis, name in enumerate("xyz"):
            out[f"mae_{name}_m"] = float(error[:, axis].mean())
            out[f"e_norm_{name}_pct"] = float((error[:, axis] / size[:, axis]).mean() * 100)
            spread = ((truth[:, axis] - truth[:, axis].mean()) ** 2).sum()
            residual = ((truth[:, axis] - predicted[:, axis]) ** 2).sum()
            out[f"r2_{name}"] = float(1 - residual / spread) if spread > 0 else float("nan")
        return out
