"""One `edge train` run, whatever the model: simulate, fit, export, card, metrics.

A task (`TrainingTask`: `bev_train.BevTraining`, `image_train.ImageTraining`) brings
what is its own: its samples, batches and loss, its card's input and data lines, and
its metrics on held-back scenes. `train` does the rest the same way for every task:
the seed pairs (seed, 0 .. scenes - 1) train and (seed, scenes ..) validate, the
project's U-Net (`bev_net.BevUNet`, one input plane per channel) is seeded and fitted
(`trainer.fit`: deterministic for a seed, a progress bar and a validation loss every
epoch, early stopping, the best epoch kept), exported (`trainer.export_onnx`) and
described by its card (`card.write_card`), which gets the task's metrics on the seed
pairs (seed, `TEST_INDEX_BASE` + i) last.
"""

from __future__ import annotations

import datetime
import json
import platform
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from edge import __version__
from edge.config import Config
from edge.learning.bev_data import CENTRE_SIGMA_M, OFFSET_SCALE_PX, targets
from edge.learning.bev_net import BevUNet
from edge.learning.card import write_card
from edge.learning.trainer import Batcher, FitSettings, export_onnx, fit
from edge.perception.instance_decode import EDGE_OUTPUTS

#: the held-back scenes are the seed pairs (seed, TEST_INDEX_BASE + i)
TEST_INDEX_BASE = 1_000_000
LICENCE = ("weights: trained by this project's own code on its own simulator; same licence "
           "as the project")


@dataclass(frozen=True)
class TrainSettings:
    """What every task's run takes; each task's subclass sets the sizes' defaults."""

    out: Path
    scenes: int
    val_scenes: int
    test_scenes: int
    epochs: int
    crop_px: int
    batch_size: int
    #: epochs without a better validation loss before stopping
    patience: int
    seed: int = 0
    widths: tuple[int, ...] = (8, 16, 32, 64)
    threads: int = 1
    #: processes simulating the scenes
    workers: int = 1
    cache: Path | None = None
    #: the site config file the scenes were drawn with (recorded in the card)
    config_file: str | None = None
    #: start no epoch after this many seconds (None: no limit)
    time_limit_s: float | None = None
    progress: bool = True


class Sample(Protocol):
    @property
    def image(self) -> np.ndarray: ...  # C x H x W float32

    @property
    def instances(self) -> np.ndarray: ...  # H x W int32, -1 background, 0.. instance


class CropBatches:
    """Batches of augmented, cropped samples with their targets (`bev_data.targets`,
    the heatmap's Gaussian sized for `resolution_m` per pixel), made on demand. With
    `augment`: a random quarter turn, a flip half the time, and plane `blank_plane`
    zeroed with probability `blank_probability`. Samples are cut to `crop_px` squares
    at random, or (None) padded whole to a multiple of `multiple`. `boundary`,
    `distance` and `weights` add those target planes (`bev_data.targets`, the weights with
    `size_power`), made on the whole image before the crop, so a rock the crop cuts
    keeps its whole size's weight; the heatmap's Gaussians have `centre_sigma_m`."""

    def __init__(self, samples: Sequence[Sample], resolution_m: float, crop_px: int | None,
                 augment: bool, multiple: int, blank_plane: int | None = None,
                 blank_probability: float = 0.0, boundary: bool = False,
                 weights: bool = False, size_power: float = 1.0,
                 distance: bool = False, centre_sigma_m: float = CENTRE_SIGMA_M) -> None:
        self.samples = samples
        self.resolution_m = resolution_m
        self.crop_px = crop_px
        self.augment = augment
        self.multiple = multiple
        self.blank_plane = blank_plane
        self.blank_probability = blank_probability
        self.boundary = boundary
        self.weights = weights
        self.size_power = size_power
        self.distance = distance
        self.centre_sigma_m = centre_sigma_m

    def __call__(self, chosen: Sequence[int], rng: np.random.Generator
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        images, goals = [], []
        for index in chosen:
            sample = self.samples[int(index)]
            image, instances = sample.image, sample.instances
            turns, flipped = 0, False
            if self.augment:
                turns = int(rng.integers(4))
                flipped = bool(rng.random() < 0.5)
                image = self.turned_image(image, turns, flipped)
                instances = np.rot90(instances, turns)
                if flipped:
                    instances = instances[:, ::-1]
                if self.blank_plane is not None and rng.random() < self.blank_probability:
                    image = image.copy()
                    image[self.blank_plane] = 0.0
            goal = self.goal(sample, np.ascontiguousarray(instances), turns, flipped)
            image = np.ascontiguousarray(image, dtype=np.float32)
            if self.crop_px is not None:
                image, goal = self._crop(image, goal, rng)
            else:
                image, goal = self._pad(image), self._pad(goal)
            images.append(image)
            goals.append(goal)
        return torch.from_numpy(np.stack(images)), torch.from_numpy(np.stack(goals))

    def turned_image(self, image: np.ndarray, turns: int, flipped: bool) -> np.ndarray:
        """`image` (C x H x W) turned `turns` quarter turns (np.rot90) and then, if
        `flipped`, mirrored left to right."""
        image = np.rot90(image, turns, axes=(1, 2))
        return image[:, :, ::-1] if flipped else image

    def goal(self, sample: Sample, instances: np.ndarray, turns: int, flipped: bool
             ) -> np.ndarray:
        """The target planes of `sample`, whose instance map turned `turns` quarter turns
        (np.rot90) and then, if `flipped`, mirrored left to right is `instances`."""
        return targets(instances, self.resolution_m, self.boundary, self.weights,
                       self.size_power, self.distance, self.centre_sigma_m)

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


class TrainingTask(ABC):
    """What one model's training brings of its own to `train`."""

    #: the card's `task`
    card_task: ClassVar[str]
    #: the model's input planes, in order
    channels: ClassVar[tuple[str, ...]]
    #: the card's metrics on the command's last line
    headline: ClassVar[tuple[str, ...]]
    #: the model's output planes, in order (the card's `outputs`)
    outputs: tuple[str, ...] = EDGE_OUTPUTS

    def __init__(self, config: Config, settings: TrainSettings) -> None:
        self.config = config
        self.settings = settings

    @abstractmethod
    def samples(self, indices: range) -> Sequence[Sample]:
        """The samples of the seed pairs (settings.seed, index), in index order."""

    @abstractmethod
    def batches(self, train: Sequence[Sample], val: Sequence[Sample], multiple: int
                ) -> tuple[Batcher, Batcher]:
        """(training batches, validation batches) for a model whose sides are
        multiples of `multiple`."""

    @abstractmethod
    def loss(self, output: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The training and validation loss."""

    @abstractmethod
    def export_size(self, train: Sequence[Sample], multiple: int) -> tuple[int, int]:
        """(height, width) of the example input the model is exported with."""

    @abstractmethod
    def card_input(self, train: Sequence[Sample], multiple: int) -> dict[str, Any]:
        """The card's `input` (`card.InputSpec`)."""

    @abstractmethod
    def data_description(self) -> str:
        """The card's `trained.data`: what the model learnt from."""

    def card_trained(self) -> dict[str, Any]:
        """The task's own keys of the card's `trained`, after `widths`."""
        return {}

    @abstractmethod
    def held_back_metrics(self, model: Path) -> dict[str, Any]:
        """The card's `metrics`: `model` through the runtime path on the held-back
        scenes (settings.seed, TEST_INDEX_BASE + i), i < settings.test_scenes."""


def train(task: TrainingTask) -> dict[str, Any]:
    """Train, export `task.settings.out` (ONNX) and its card; returns the card."""
    settings = task.settings
    started = time.monotonic()
    torch.set_num_threads(settings.threads)
    log = (lambda text: print(text, file=sys.stderr, flush=True)) if settings.progress \
        else (lambda text: None)
    log(f"simulating {settings.scenes} training and {settings.val_scenes} validation scenes")
    train_samples = task.samples(range(settings.scenes))
    val_samples = task.samples(range(settings.scenes, settings.scenes + settings.val_scenes))
    data_s = time.monotonic() - started
    torch.manual_seed(settings.seed)
    model = BevUNet(len(task.channels), settings.widths, len(task.outputs))
    train_batches, val_batches = task.batches(train_samples, val_samples, model.multiple)
    fit_settings = FitSettings(epochs=settings.epochs, batch_size=settings.batch_size,
                               patience=settings.patience, seed=settings.seed,
                               threads=settings.threads, progress=settings.progress,
                               time_limit_s=settings.time_limit_s)
    result = fit(model, train_batches, len(train_samples), val_batches, len(val_samples),
                 task.loss, fit_settings)
    out = settings.out
    size = task.export_size(train_samples, model.multiple)
    export_onnx(model, torch.zeros(1, len(task.channels), *size), out)
    card: dict[str, Any] = {
        "name": out.stem,
        "task": task.card_task,
        "format": "edge",
        "input": task.card_input(train_samples, model.multiple),
        "outputs": list(task.outputs),
        "offset_scale_px": OFFSET_SCALE_PX,
        "classes": ["rock"],
        "trained": {
            "data": task.data_description(),
            "config": settings.config_file or "service.toml (built-in)",
            "seed": settings.seed, "epochs": result.epochs_run, "best_epoch": result.best_epoch,
            "stopped": result.stopped, "best_val_loss": round(result.best_val_loss, 5),
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "scenes": settings.scenes, "val_scenes": settings.val_scenes,
            "crop_px": settings.crop_px, "batch_size": settings.batch_size,
            "patience": settings.patience, "widths": list(settings.widths), **task.card_trained(),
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
    card["metrics"] = task.held_back_metrics(out)
    return write_card(out, card).model_dump(mode="json")


def headline_json(card: dict[str, Any], keys: Sequence[str]) -> str:
    """The command's last line: the model's name, SHA-256 and the card's metrics `keys`."""
    metrics = card.get("metrics", {})
    return json.dumps({"model": card["name"], "sha256": card["sha256"], **{
        key: metrics[key] for key in keys if key in metrics}})
