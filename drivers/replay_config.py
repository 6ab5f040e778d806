"""The config of a replayed recording (driver "replay").

SDK-free (pydantic only), as every driver's config model.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from drivers.sensor_config import SyncedSettings
from edge.config_types import NonNegativeFloat, PositiveFloat


class ReplaySensorConfig(SyncedSettings):
    """This sensor's frames from the recording at `path` (docs/formats.md, Recording)."""

    driver: Literal["replay"] = "replay"
    path: Annotated[str, Field(min_length=1)]
    loop: bool = False
    replay_pace: Literal["recorded", "rate_hz"] = "recorded"  # recorded timestamps or rate_hz
    preload: bool = False  # decode every frame once at start and hold it in memory
    preload_budget_mib: PositiveFloat = 1024.0  # refuse a preload that would hold more
    replay_latency_s: NonNegativeFloat = 0.0  # trigger to delivery, as a camera's transfer
    replay_jitter_s: NonNegativeFloat = 0.0  # scale of a half-normal extra delivery delay
