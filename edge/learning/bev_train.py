"""`edge train bev`: the BEV instance model from scratch on simulated scenes.

Scenes (`edge.learning.scenes`, domain-randomised) from the seed pairs (seed, 0 ..
scenes - 1) train, (seed, scenes ..) validate each epoch (early stopping on their loss),
and (seed, 1_000_000 + i), drawn like the service's own default scenes, are held back
for the card's metrics, which are measured through the runtime path (onnxruntime, the
`bev` segmenter, V2 centroids). Training samples are random crops with flips and
quarter turns; the intensity channel is blanked in `INTENSITY_DROPOUT` of them, so the
model also serves clouds without intensity (PLY/PCD files).
"""

from __future__ import annotations

import datetime
import json
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from edge import __version__
from edge.config import Config
from edge.learning.bev_data import (
    EDGE_OUTPUTS,
    OFFSET_SCALE_PX,
    BevSample,
    simulated_samples,
    targets,
)
from edge.learning.bev_eval import PaperMetrics
from edge.learning.bev_net import BevUNet, bev_loss
from edge.learning.card import write_card
from edge.learning.scenes import EVALUATION, SceneSpec, make_scene
from edge.learning.trainer import FitSettings, export_onnx, fit
from edge.perception.bev import CHANNELS, grid_from_config

INTENSITY_DROPOUT = 0.2
TEST_INDEX_BASE = 1_000_000
LICENCE = ("weights: trained by this project's own code on its own simulator; same licence "
           "as the project")


@dataclass(frozen=True)
class TrainBevSettings:
    out: Path
    scenes: int = 600
    val_scenes: int = 60
    test_scenes: int = 30
    epochs: int = 40
    seed: int = 0
    resolution_m: float = 0.02
    crop_px: int = 96
    batch_size: int = 4
    widths: tuple[int, ...] = (8, 16, 32, 64)
    threads: int = 1
    workers: int = 1
    cache: Path | None = None
    #: the site config file the scenes were drawn with (recorded in the card)
    config_file: str | None = None
    patience: int = 10
    time_limit_s: float | None = None
    progress: bool = True


class CropBatches:
    """Batches of augmented, cropped samples with their targets, made on demand: any
    samples with an `image` (C x H x W) and its `instances` (H x W), the image
    detector's too (`edge.learning.image_train`)."""

    def __init__(self, samples: Sequence[BevSample], resolution_m: float, crop_px: int | None,
                 augment: bool, multiple: int, intensity_plane: int | None) -> None:
        self.samples = samples
        self.resolution_m = resolution_m
        self.crop_px = crop_px
        self.augment = augment
        self.multiple = multiple
        self.intensity_plane = intensity_plane

    def __call__(self, chosen: Sequence[int], rng: np.random.Generator
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        images, goals = [], []
        for index in chosen:
            sample = self.samples[int(index)]
            image, instances = sample.image, sample.instances
            if self.augment:
                turns = int(rng.integers(4))
                image = np.rot90(image, turns, axes=(1, 2))
                instances = np.rot90(instances, turns)
                if rng.random() < 0.5:
                    image, instances = image[:, :, ::-1], instances[:, ::-1]
                if self.intensity_plane is not None and rng.random() < INTENSITY_DROPOUT:
                    image = image.copy()
                    image[self.intensity_plane] = 0.0
            goal = targets(np.ascontiguousarray(instances), self.resolution_m)
            image = np.ascontiguousarray(image, dtype=np.float32)
            if self.crop_px is not None:
                image, goal = self._crop(image, goal, rng)
            else:
                image, goal = self._pad(image), self._pad(goal)
            images.append(image)
            goals.append(goal)
        return torch.from_numpy(np.stack(images)), torch.from_numpy(np.stack(goals))

    def _crop(self, image: np.ndarray, goal: np.ndarray, rng: np.random.Generator
              ) -> tuple[np.ndarray, np.ndarray]:
        size = self.crop_px
        rows, cols = image.shape[1:]
        if rows < size or cols < size:
            pad = ((0, 0), (0, max(size - rows, 0)), (0, max(size - cols, 0)))
            image, goal = np.pad(image, pad), np.pad(goal, pad)
            rows, cols = image.shape[1:]
        top, left = int(rng.integers(rows - size + 1)), int(rng.integers(cols - size + 1))
        return (image[:, top:top + size, left:left + size].copy(),
                goal[:, top:top + size, left:left + size].copy())

    def _pad(self, planes: np.ndarray) -> np.ndarray:
        rows, cols = planes.shape[1:]
        m = self.multiple
        return np.pad(planes, ((0, 0), (0, -rows % m), (0, -cols % m)))


def train_bev(config: Config, settings: TrainBevSettings) -> dict[str, Any]:
    """Train, export `settings.out` (ONNX) and its card; returns the card."""
    started = time.monotonic()
    torch.set_num_threads(settings.threads)
    channels = CHANNELS
    grid = grid_from_config(config, settings.resolution_m)
    spec = SceneSpec()
    log = (lambda text: print(text, file=sys.stderr, flush=True)) if settings.progress \
        else (lambda text: None)
    log(f"simulating {settings.scenes} training and {settings.val_scenes} validation scenes")
    train = simulated_samples(config, grid, channels, spec, settings.seed,
                              range(settings.scenes), settings.progress, settings.workers,
                              settings.cache)
    val = simulated_samples(config, grid, channels, spec, settings.seed,
                            range(settings.scenes, settings.scenes + settings.val_scenes),
                            settings.progress, settings.workers, settings.cache)
    data_s = time.monotonic() - started
    torch.manual_seed(settings.seed)
    model = BevUNet(len(channels), settings.widths)
    intensity = channels.index("intensity") if "intensity" in channels else None
    fit_settings = FitSettings(epochs=settings.epochs, batch_size=settings.batch_size,
                               patience=settings.patience, seed=settings.seed,
                               threads=settings.threads, progress=settings.progress,
                               time_limit_s=settings.time_limit_s)
    result = fit(model,
                 CropBatches(train, grid.resolution_m, settings.crop_px, True, model.multiple,
                          intensity), len(train),
                 CropBatches(val, grid.resolution_m, None, False, model.multiple, None), len(val),
                 bev_loss, fit_settings)
    rows, cols = grid.shape
    padded = (rows + (-rows % model.multiple), cols + (-cols % model.multiple))
    out = settings.out
    export_onnx(model, torch.zeros(1, len(channels), *padded), out)
    card: dict[str, Any] = {
        "name": out.stem,
        "task": "bev-instance",
        "format": "edge",
        "input": {"name": "image", "channels": list(channels), "height": rows, "width": cols,
                  "metres_per_pixel": grid.resolution_m,
                  "height_range_m": list(grid.height_range_m),
                  "dynamic_size": True, "multiple": model.multiple},
        "outputs": list(EDGE_OUTPUTS),
        "offset_scale_px": OFFSET_SCALE_PX,
        "classes": ["rock"],
        "trained": {
            "data": (f"simulated scenes, seed pairs ({settings.seed}, 0..{settings.scenes - 1})"
                     f" train, ({settings.seed}, {settings.scenes}.."
                     f"{settings.scenes + settings.val_scenes - 1}) validation; "
                     f"domain randomised: {spec}"),
            "config": settings.config_file or "service.toml (built-in)",
            "seed": settings.seed, "epochs": result.epochs_run, "best_epoch": result.best_epoch,
            "stopped": result.stopped, "best_val_loss": round(result.best_val_loss, 5),
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "scenes": settings.scenes, "val_scenes": settings.val_scenes,
            "crop_px": settings.crop_px, "batch_size": settings.batch_size,
            "widths": list(settings.widths),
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
    """The paper's metrics of `model` through the runtime `bev` segmenter on held-back
    scenes (seed pairs (seed, TEST_INDEX_BASE + i), the service's default load)."""
    from edge.perception.bev_segmenter import BevSegmenter

    bev = config.pipeline.bev.model_copy(update={"model": str(model)})
    local = config.model_copy(update={"pipeline": config.pipeline.model_copy(
        update={"name": "bev", "bev": bev})})
    segmenter = BevSegmenter(local)
    metrics = PaperMetrics()
    for i in range(scenes):
        scene = make_scene(local, EVALUATION, seed, TEST_INDEX_BASE + i)
        cloud = scene.cloud
        metrics.add(cloud.points_m, segmenter.segment(cloud), cloud.truth_ids,
                    scene.boulder_ids)
    summary = {key: round(float(value), 5) for key, value in metrics.summary().items()}
    summary["scenes"] = (f"{scenes} held-back simulated scenes, seed pairs ({seed}, "
                         f"{TEST_INDEX_BASE}..{TEST_INDEX_BASE + scenes - 1}), no dust")
    return summary


def main_json(card: dict[str, Any]) -> str:
    """The card's headline for the command's last line."""
    metrics = card.get("metrics", {})
    return json.dumps({"model": card["name"], "sha256": card["sha256"], **{
        key: metrics[key] for key in ("one_to_one", "mean_iou", "ed_xy_m") if key in metrics}})
