"""`edge train image`: the image pipeline's rock detector from scratch on simulated pairs.

The learning machinery is the BEV pipeline's: the same U-Net (`bev_net.BevUNet`, one
grey input channel), the same `edge` output planes and loss (foreground, centre heatmap,
offsets; `bev_loss`), the same random crops with flips and quarter turns
(`bev_train.CropBatches`), `trainer.fit` (deterministic for a seed, progress, validation
every epoch, early stopping) and `trainer.export_onnx`, and the same model card. The
detector is an instance segmenter whose instances' bounding boxes are its detections
(`edge.perception.image_detector`): the paper's YOLOv3 (Niu et al. 2019) is a
106-layer network trained on 4780 real images; this one has about 0.1 M parameters
and learns from simulated pictures only.

Scenes (`edge.learning.image_data`) from the seed pairs (seed, 0 .. scenes - 1) train,
(seed, scenes ..) validate, and (seed, 1_000_000 + i) are held back for the card's
precision and recall at IoU 0.75, measured through the runtime detector (onnxruntime).
"""

from __future__ import annotations

import datetime
import functools
import json
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from edge import __version__
from edge.config import Config
from edge.learning.bev_data import CENTRE_SIGMA_M, EDGE_OUTPUTS, OFFSET_SCALE_PX
from edge.learning.bev_net import BevUNet, bev_loss
from edge.learning.bev_train import LICENCE, CropBatches
from edge.learning.card import write_card
from edge.learning.image_data import (
    CHANNELS,
    INPUT_DOWNSAMPLE,
    ImageSpec,
    simulated_sample,
    simulated_samples,
)
from edge.learning.image_eval import IOU_MIN, DetectionCounts
from edge.learning.trainer import FitSettings, export_onnx, fit

TEST_INDEX_BASE = 1_000_000
#: the centre heatmap's Gaussian at the model's resolution (pixels)
CENTRE_SIGMA_PX = 2.0
#: the BEV loss with the foreground weighted up and the offsets down: a picture's rock
#: and background are far less apart than a BEV image's occupied and empty pixels, and
#: at the BEV weights the foreground had barely moved from its prior after 1800 steps
FG_WEIGHT = 5.0
OFFSET_WEIGHT = 2.0


@dataclass(frozen=True)
class TrainImageSettings:
    out: Path
    scenes: int = 400
    val_scenes: int = 40
    test_scenes: int = 40
    epochs: int = 30
    seed: int = 0
    crop_px: int = 64
    batch_size: int = 8
    widths: tuple[int, ...] = (8, 16, 32, 64)
    threads: int = 1
    workers: int = 1
    cache: Path | None = None
    config_file: str | None = None
    patience: int = 8
    time_limit_s: float | None = None
    progress: bool = True


def train_image(config: Config, settings: TrainImageSettings) -> dict[str, Any]:
    """Train, export `settings.out` (ONNX) and its card; returns the card."""
    started = time.monotonic()
    torch.set_num_threads(settings.threads)
    spec = ImageSpec()
    log = (lambda text: print(text, file=sys.stderr, flush=True)) if settings.progress \
        else (lambda text: None)
    log(f"simulating {settings.scenes} training and {settings.val_scenes} validation scenes")
    train = simulated_samples(config, spec, settings.seed, range(settings.scenes),
                              settings.progress, settings.workers, settings.cache)
    val = simulated_samples(config, spec, settings.seed,
                            range(settings.scenes, settings.scenes + settings.val_scenes),
                            settings.progress, settings.workers, settings.cache)
    data_s = time.monotonic() - started
    torch.manual_seed(settings.seed)
    model = BevUNet(len(CHANNELS), settings.widths)
    # `targets` sizes the heatmap in metres over metres per pixel: this gives CENTRE_SIGMA_PX
    sigma_scale = CENTRE_SIGMA_M / CENTRE_SIGMA_PX
    fit_settings = FitSettings(epochs=settings.epochs, batch_size=settings.batch_size,
                               patience=settings.patience, seed=settings.seed,
                               threads=settings.threads, progress=settings.progress,
                               time_limit_s=settings.time_limit_s)
    result = fit(model,
                 CropBatches(train, sigma_scale, settings.crop_px, True, model.multiple, None),
                 len(train),
                 CropBatches(val, sigma_scale, None, False, model.multiple, None), len(val),
                 functools.partial(bev_loss, fg_weight=FG_WEIGHT, offset_weight=OFFSET_WEIGHT),
                 fit_settings)
    rows, cols = train[0].image.shape[1:] if train else (120, 160)
    out = settings.out
    export_onnx(model, torch.zeros(1, len(CHANNELS), rows, cols), out)
    card: dict[str, Any] = {
        "name": out.stem,
        "task": "image-detect",
        "format": "edge",
        "input": {"name": "image", "channels": list(CHANNELS), "height": rows,
                  "width": cols, "dynamic_size": False, "multiple": model.multiple},
        "outputs": list(EDGE_OUTPUTS),
        "offset_scale_px": OFFSET_SCALE_PX,
        "classes": ["rock"],
        "trained": {
            "data": (f"simulated rectified left pictures of stereo pairs, seed pairs "
                     f"({settings.seed}, 0..{settings.scenes - 1}) train, ({settings.seed}, "
                     f"{settings.scenes}..{settings.scenes + settings.val_scenes - 1}) "
                     f"validation, averaged down {INPUT_DOWNSAMPLE} times; stations from "
                     f"[sim.layouts], domain randomised: {spec}"),
            "config": settings.config_file or "service.toml (built-in)",
            "seed": settings.seed, "epochs": result.epochs_run, "best_epoch": result.best_epoch,
            "stopped": result.stopped, "best_val_loss": round(result.best_val_loss, 5),
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "scenes": settings.scenes, "val_scenes": settings.val_scenes,
            "crop_px": settings.crop_px, "batch_size": settings.batch_size,
            "widths": list(settings.widths), "centre_sigma_px": CENTRE_SIGMA_PX,
            "parameters": int(sum(p.numel() for p in model.parameters())),
            "threads": settings.threads, "software_version": __version__,
            "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
            "data_s": round(data_s, 1),
            "train_s": round(time.monotonic() - started - data_s, 1),
            "history": result.history,
        },
        "metrics": {},
        "licence": LICENCE,
    }
    write_card(out, card)
    log(f"evaluating on {settings.test_scenes} held-back scenes")
    card["metrics"] = held_back_metrics(config, out, settings.seed, settings.test_scenes)
    return write_card(out, card).model_dump(mode="json")


def held_back_metrics(config: Config, model: Path, seed: int, scenes: int) -> dict[str, Any]:
    """Precision and recall at IoU 0.75 of `model` (the runtime detector, the image
    pipeline's default thresholds) on held-back scenes (seed, TEST_INDEX_BASE + i)."""
    from edge.perception.image_detector import ImageDetector

    params = config.pipeline.image
    detector = ImageDetector(model, threads=params.threads,
                             foreground_min=params.foreground_min,
                             centre_min=params.centre_min, min_pixels=params.min_mask_pixels)
    counts = DetectionCounts()
    for i in range(scenes):
        sample = simulated_sample(config, ImageSpec(), seed, TEST_INDEX_BASE + i)
        found = detector.detect(sample.left)
        counted, ignored = sample.boxes()
        counts.add(found.boxes, found.scores, counted, ignored, IOU_MIN)
    summary = {key: round(float(value), 5) for key, value in counts.summary().items()}
    summary["iou_min"] = IOU_MIN
    summary["scenes"] = (f"{scenes} held-back simulated pictures, seed pairs ({seed}, "
                         f"{TEST_INDEX_BASE}..{TEST_INDEX_BASE + scenes - 1}), the training "
                         f"distribution")
    return summary


def main_json(card: dict[str, Any]) -> str:
    """The card's headline for the command's last line."""
    metrics = card.get("metrics", {})
    return json.dumps({"model": card["name"], "sha256": card["sha256"], **{
        key: metrics[key] for key in ("precision", "recall") if key in metrics}})
