"""Perception: fusion of the sensor frames and the segmenters that find the rocks.

Segmenters are registered by name (`[pipeline] name`) and imported lazily, so a
pipeline's dependencies load only when it is chosen.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from edge.config import Config
    from edge.model import FusedCloud, Segmentation

#: pipeline name -> "module:class"
SEGMENTERS: dict[str, str] = {
    "geometric": "edge.perception.geometric:GeometricSegmenter",
    "bev": "edge.perception.bev_segmenter:BevSegmenter",
    "image": "edge.perception.image_segmenter:ImageSegmenter",
}


class Segmenter(Protocol):
    """Finds the rocks of one fused cloud."""

    name: str

    def segment(self, cloud: FusedCloud) -> Segmentation: ...


def create_segmenter(config: Config, name: str | None = None) -> Segmenter:
    """The segmenter `name` (default `config.pipeline.name`) built from the config."""
    name = name or config.pipeline.name
    if name not in SEGMENTERS:
        known = ", ".join(sorted(SEGMENTERS))
        raise ValueError(f"unknown pipeline {name!r} (known: {known})")
    module, _, cls = SEGMENTERS[name].partition(":")
    return getattr(importlib.import_module(module), cls)(config)
