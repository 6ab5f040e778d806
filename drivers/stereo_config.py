"""The config of a stereo pair of GenICam 2D cameras (driver "stereo").

SDK-free (pydantic only), as every driver's config model.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from drivers.sensor_config import SensorSettings
from edge.config_types import PositiveFloat


class StereoSensorConfig(SensorSettings):
    """A left and a right camera by serial number, paired when their host times lie
    within `pair_tolerance_s`; see docs/stereo.md."""

    driver: Literal["stereo"] = "stereo"
    left_serial: Annotated[str, Field(min_length=1)]
    right_serial: Annotated[str, Field(min_length=1)]
    cti: str = ""
    fetch_timeout_s: PositiveFloat = 1.0
    pair_tolerance_s: PositiveFloat = 0.01
