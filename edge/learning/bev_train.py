"""`edge train bev`: the BEV instance model from scratch on simulated scenes.

What is the BEV task's own in a `training_run.train` run: scenes
(`edge.learning.scenes`, domain-randomised) projected on the configured grid
(`bev_data`), training samples as random crops with flips and quarter turns, the
intensity channel blanked in `INTENSITY_DROPOUT` of them, so the model also serves
clouds without intensity (PLY/PCD files); validation on whole images; `bev_loss`,
the offsets weighed per pixel alike ("area"), per instance alike ("instance"), by
one over the square root of the instance's size ("sqrt") or per pixel alike but where
instances touch ("focus"), the last three more near other instances
(`bev_data.offset_weights`); the held-back scenes drawn like
the service's own default scenes, measured through the runtime path (onnxruntime, the
`bev` segmenter, V2 centroids) by the paper's metrics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from edge.config import Config
from edge.learning.bev_data import (
    CENTRE_SIGMA_M,
    FOCUS_REACH_PX,
    FOCUS_WEIGHT,
    MIN_WEIGHED_PX,
    simulated_samples,
)
from edge.learning.bev_eval import PaperMetrics
from edge.learning.bev_net import DISTANCE_WEIGHT, bev_loss
from edge.learning.scenes import EVALUATION, SceneSpec, make_scene
from edge.learning.trainer import Batcher
from edge.learning.training_run import (
    TEST_INDEX_BASE,
    CropBatches,
    Sample,
    TrainingTask,
    TrainSettings,
)
from edge.perception.bev import CHANNELS, grid_from_config
from edge.perception.instance_decode import BOUNDARY_OUTPUTS, DISTANCE_OUTPUTS

INTENSITY_DROPOUT = 0.2
#: `--offset-weights` other than "area": the power of the instance's size a pixel's
#: offset weight is one over (`bev_data.offset_weights`); "focus" (0) weighs every pixel
#: by area like "area", only those near another instance more
SIZE_POWERS = {"instance": 1.0, "sqrt": 0.5, "focus": 0.0}


@dataclass(frozen=True)
class TrainBevSettings(TrainSettings):
    scenes: int = 600
    val_scenes: int = 60
    test_scenes: int = 30
    epochs: int = 40
    crop_px: int = 96
    batch_size: int = 4
    patience: int = 10
    resolution_m: float = 0.02
    #: the offsets' L1 per foreground pixel alike ("area") or weighed by
    #: `bev_data.offset_weights`, each instance alike ("instance"), a pixel by one
    #: over the square root of its instance's size ("sqrt") or every pixel alike
    #: ("focus"), each more near another instance
    offset_weights: str = "area"
    #: also the interior-distance plane (`DISTANCE_OUTPUTS`, grouping "distance")
    distance: bool = False
    #: the heatmap's Gaussian around each centre (`bev_data.targets`)
    centre_sigma_m: float = CENTRE_SIGMA_M


class BevTraining(TrainingTask):
    card_task = "bev-instance"
    channels = CHANNELS
    headline = ("one_to_one", "mean_iou", "ed_xy_m")
    outputs = BOUNDARY_OUTPUTS

    def __init__(self, config: Config, settings: TrainBevSettings) -> None:
        super().__init__(config, settings)
        self.grid = grid_from_config(config, settings.resolution_m)
        self.weighted = settings.offset_weights in SIZE_POWERS
        self.size_power = SIZE_POWERS.get(settings.offset_weights, 1.0)
        self.spec = SceneSpec()
        self.outputs = DISTANCE_OUTPUTS if settings.distance else BOUNDARY_OUTPUTS

    def samples(self, indices: range) -> Sequence[Sample]:
        s = self.settings
        return simulated_samples(self.config, self.grid, self.channels, self.spec, s.seed,
                                 indices, s.progress, s.workers, s.cache)

    def batches(self, train: Sequence[Sample], val: Sequence[Sample], multiple: int
                ) -> tuple[Batcher, Batcher]:
        intensity = self.channels.index("intensity") if "intensity" in self.channels else None
        resolution_m, weights, power = self.grid.resolution_m, self.weighted, self.size_power
        distance, sigma_m = self.settings.distance, self.settings.centre_sigma_m
        return (CropBatches(train, resolution_m, self.settings.crop_px, True, multiple,
                            intensity, INTENSITY_DROPOUT, boundary=True, weights=weights,
                            size_power=power, distance=distance, centre_sigma_m=sigma_m),
                CropBatches(val, resolution_m, None, False, multiple, boundary=True,
                            weights=weights, size_power=power, distance=distance,
                            centre_sigma_m=sigma_m))

    def loss(self, output: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return bev_loss(output, target, weighted=self.weighted)

    def card_trained(self) -> dict[str, Any]:
        extra: dict[str, Any] = {"centre_sigma_m": self.settings.centre_sigma_m}
        if self.settings.distance:
            extra["distance_loss"] = (f"{DISTANCE_WEIGHT:g} x L1 of the sigmoid on the "
                                      f"foreground")
        if not self.weighted:
            return {"offset_loss": "L1, every foreground pixel alike", **extra}
        focus = f"x{FOCUS_WEIGHT:g} within {FOCUS_REACH_PX} px of another instance"
        if self.size_power == 0.0:
            return {"offset_loss": f"L1, every foreground pixel alike, {focus}", **extra}
        share = ("each instance alike" if self.size_power == 1.0 else
                 f"a pixel by its instance's size to the power -{self.size_power:g}")
        return {"offset_loss": (f"L1, {share} (under {MIN_WEIGHED_PX} px as "
                                f"{MIN_WEIGHED_PX}), {focus}"), **extra}

    def export_size(self, train: Sequence[Sample], multiple: int) -> tuple[int, int]:
        rows, cols = self.grid.shape
        return rows + (-rows % multiple), cols + (-cols % multiple)

    def card_input(self, train: Sequence[Sample], multiple: int) -> dict[str, Any]:
        rows, cols = self.grid.shape
        return {"name": "image", "channels": list(self.channels), "height": rows,
                "width": cols, "metres_per_pixel": self.grid.resolution_m,
                "height_range_m": list(self.grid.height_range_m), "dynamic_size": True,
                "multiple": multiple}

    def data_description(self) -> str:
        s = self.settings
        return (f"simulated scenes, seed pairs ({s.seed}, 0..{s.scenes - 1})"
                f" train, ({s.seed}, {s.scenes}.."
                f"{s.scenes + s.val_scenes - 1}) validation; "
                f"domain randomised: {self.spec}")

    def held_back_metrics(self, model: Path) -> dict[str, Any]:
        """The paper's metrics of `model` through the runtime `bev` segmenter on
        held-back scenes drawn like the service's default load."""
        from edge.perception.bev_segmenter import BevSegmenter

        config, seed, scenes = self.config, self.settings.seed, self.settings.test_scenes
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
