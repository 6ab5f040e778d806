"""`edge train image`: the image pipeline's rock detector from scratch on simulated pairs.

The learning machinery is the BEV pipeline's (`training_run.train`): the same U-Net
(`bev_net.BevUNet`, here with the folded picture's 16 channels), the same `edge` planes,
the same random crops with flips and quarter turns. The detector is an instance
segmenter whose instances' bounding boxes are its detections
(`edge.perception.image_detector`): the paper's YOLOv3 (Niu et al. 2019) is a
106-layer network trained on 4780 real images; this one has about 0.1 M parameters
and learns from simulated pictures only.

What is the image task's own: the samples (`edge.learning.image_data`: rectified left
pictures of simulated stereo pairs, folded to the network's resolution), the box
planes and the fine foreground (the boulders' picture pixels, folded: a mask's edge
to the picture's pixel, not the model's four), the heatmap's
Gaussian in model pixels (`CENTRE_SIGMA_PX`), the loss's weights, a card for a fixed
input size, and the held-back pictures' precision and recall at IoU 0.75, measured
through the runtime detector (onnxruntime).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from edge.config import Config
from edge.learning.bev_data import CENTRE_SIGMA_M
from edge.learning.bev_net import bev_loss
from edge.learning.image_data import (
    CHANNELS,
    INPUT_DOWNSAMPLE,
    ImageSample,
    ImageSpec,
    box_targets,
    simulated_sample,
    simulated_samples,
    turned_boxes,
)
from edge.learning.image_eval import IOU_MIN, DetectionCounts
from edge.learning.trainer import Batcher
from edge.learning.training_run import (
    TEST_INDEX_BASE,
    CropBatches,
    Sample,
    TrainingTask,
    TrainSettings,
)
from edge.perception.image_detector import FINE_OUTPUTS, turned_input

#: the centre heatmap's Gaussian at the model's resolution (pixels)
CENTRE_SIGMA_PX = 2.0
#: the BEV loss with the foreground weighted up and the offsets down: a picture's rock
#: and background are far less apart than a BEV image's occupied and empty pixels, and
#: at the BEV weights the foreground had barely moved from its prior after 1800 steps
FG_WEIGHT = 5.0
OFFSET_WEIGHT = 2.0
#: the box planes' loss (-log IoU of each foreground pixel's box against its rock's)
BOX_WEIGHT = 1.0
#: the fine foreground's BCE (the picture's own pixels), weighted as the coarse one's
FINE_WEIGHT = FG_WEIGHT
#: the export's input size when there are no training samples to take it from
DEFAULT_SIZE = (120, 160)


@dataclass(frozen=True)
class TrainImageSettings(TrainSettings):
    scenes: int = 400
    val_scenes: int = 40
    test_scenes: int = 40
    epochs: int = 30
    crop_px: int = 64
    batch_size: int = 8
    patience: int = 12
    #: the first level twice the BEV default's: at a quarter of the picture's
    #: resolution, 8 channels saw little of a rock's texture and edges (the detector
    #: costs about 15 ms of processor time a picture instead of 6-10)
    widths: tuple[int, ...] = (16, 24, 32, 64)


class BoxCropBatches(CropBatches):
    """The BEV task's crops with the box planes' targets after the `edge` planes' (each
    rock's full-resolution box) and the fine foreground's after them (the boulders'
    pixels of the picture, folded), turned and flipped with the picture; a folded
    plane's blocks turn with it (`image_detector.turned_input`)."""

    def turned_image(self, image: np.ndarray, turns: int, flipped: bool) -> np.ndarray:
        return turned_input(image, turns, flipped)

    def goal(self, sample: Sample, instances: np.ndarray, turns: int, flipped: bool
             ) -> np.ndarray:
        assert isinstance(sample, ImageSample)
        boxes = turned_boxes(sample.instance_boxes, sample.instances.shape, turns, flipped)
        return np.concatenate([super().goal(sample, instances, turns, flipped),
                               box_targets(instances, boxes),
                               turned_input(sample.fine_foreground, turns, flipped)])


def box_loss(raw: torch.Tensor, target: torch.Tensor, foreground: torch.Tensor
             ) -> torch.Tensor:
    """Mean over `foreground` pixels of -log IoU (Yu et al. 2016's UnitBox, as FCOS
    learns boxes) between the box of distances exp(`raw`) (B x 4 x H x W: left, top,
    right, bottom) and the target's: scale-free, as the IoU 0.75 criterion is."""
    predicted = torch.exp(raw.clamp(-6.0, 6.0))
    left, top, right, bottom = predicted.unbind(1)
    t_left, t_top, t_right, t_bottom = target.unbind(1)
    area = (left + right) * (top + bottom)
    t_area = (t_left + t_right) * (t_top + t_bottom)
    common = ((torch.minimum(left, t_left) + torch.minimum(right, t_right))
              * (torch.minimum(top, t_top) + torch.minimum(bottom, t_bottom)))
    iou = (common + 1e-6) / (area + t_area - common + 1e-6)
    return (-torch.log(iou) * foreground).sum() / foreground.sum().clamp(min=1.0)


class ImageTraining(TrainingTask):
    card_task = "image-detect"
    channels = CHANNELS
    headline = ("precision", "recall")
    outputs = FINE_OUTPUTS

    def __init__(self, config: Config, settings: TrainImageSettings) -> None:
        super().__init__(config, settings)
        self.spec = ImageSpec()

    def samples(self, indices: range) -> Sequence[Sample]:
        s = self.settings
        return simulated_samples(self.config, self.spec, s.seed, indices, s.progress,
                                 s.workers, s.cache)

    def batches(self, train: Sequence[Sample], val: Sequence[Sample], multiple: int
                ) -> tuple[Batcher, Batcher]:
        # `targets` sizes the heatmap in metres over metres per pixel: this gives
        # CENTRE_SIGMA_PX
        sigma_scale = CENTRE_SIGMA_M / CENTRE_SIGMA_PX
        return (BoxCropBatches(train, sigma_scale, self.settings.crop_px, True, multiple),
                BoxCropBatches(val, sigma_scale, None, False, multiple))

    def loss(self, output: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        edge = bev_loss(output[:, :4], target[:, :4], fg_weight=FG_WEIGHT,
                        offset_weight=OFFSET_WEIGHT)
        fine = nn.functional.binary_cross_entropy_with_logits(output[:, 8:], target[:, 8:])
        return (edge + BOX_WEIGHT * box_loss(output[:, 4:8], target[:, 4:8], target[:, 0])
                + FINE_WEIGHT * fine)

    def export_size(self, train: Sequence[Sample], multiple: int) -> tuple[int, int]:
        if not train:
            return DEFAULT_SIZE
        rows, cols = train[0].image.shape[1:]
        return rows, cols

    def card_input(self, train: Sequence[Sample], multiple: int) -> dict[str, Any]:
        rows, cols = self.export_size(train, multiple)
        return {"name": "image", "channels": list(self.channels), "height": rows,
                "width": cols, "dynamic_size": False, "multiple": multiple}

    def data_description(self) -> str:
        s = self.settings
        return (f"simulated rectified left pictures of stereo pairs, seed pairs "
                f"({s.seed}, 0..{s.scenes - 1}) train, ({s.seed}, "
                f"{s.scenes}..{s.scenes + s.val_scenes - 1}) "
                f"validation, averaged down {INPUT_DOWNSAMPLE} times; stations from "
                f"[sim.layouts], domain randomised: {self.spec}")

    def card_trained(self) -> dict[str, Any]:
        return {"centre_sigma_px": CENTRE_SIGMA_PX}

    def held_back_metrics(self, model: Path) -> dict[str, Any]:
        """Precision and recall at IoU 0.75 of `model` (the runtime detector, the image
        pipeline's default thresholds) on held-back pictures of the training
        distribution."""
        from edge.perception.image_detector import ImageDetector

        seed, scenes = self.settings.seed, self.settings.test_scenes
        params = self.config.pipeline.image
        detector = ImageDetector(model, threads=params.threads,
                                 foreground_min=params.foreground_min,
                                 centre_min=params.centre_min,
                                 min_pixels=params.min_mask_pixels, boxes=params.boxes,
                                 peak_window_px=params.peak_window)
        counts = DetectionCounts()
        for i in range(scenes):
            sample = simulated_sample(self.config, ImageSpec(), seed, TEST_INDEX_BASE + i)
            found = detector.detect(sample.left)
            counted, ignored = sample.boxes()
            counts.add(found.boxes, found.scores, counted, ignored, IOU_MIN)
        summary = {key: round(float(value), 5) for key, value in counts.summary().items()}
        summary["iou_min"] = IOU_MIN
        summary["scenes"] = (f"{scenes} held-back simulated pictures, seed pairs ({seed}, "
                             f"{TEST_INDEX_BASE}..{TEST_INDEX_BASE + scenes - 1}), the "
                             f"training distribution")
        return summary
