"""The config of a Basler blaze-101 ToF camera (driver "blaze").

SDK-free (pydantic only): a site without harvesters still validates its config,
and only choosing the driver imports the SDK.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from drivers.sensor_config import SyncedSettings
from edge.config_types import PositiveFloat


class BlazeSensorConfig(SyncedSettings):
    """One blaze-101 by serial number, through the GenTL producer `cti` (""
    GENICAM_GENTL64_PATH); see docs/deploy-breaker-pc.md."""

    driver: Literal["blaze"] = "blaze"
    serial: Annotated[str, Field(min_length=1)]
    cti: str = ""
    operating_mode: Literal["ShortRange", "LongRange"] | None = None
    exposure_time_s: PositiveFloat | None = None
    multi_camera_channel: Annotated[int, Field(ge=0, le=3)] | None = None
    confidence_min: Annotated[int, Field(ge=0, le=65535)] = 0
    fetch_timeout_s: PositiveFloat = 1.0
    #: Range pixel format: ABC32f (x, y, z) or C16 (depth, a third of the GigE bandwidth)
    range_format: Literal["Coord3D_ABC32f", "Coord3D_C16"] = "Coord3D_ABC32f"

    @property
    def named_serial(self) -> str:
        return self.serial
