"""The config of a simulated sensor (driver "sim"): its mounting pose, device and faults.

SDK-free (pydantic only), so validating a config never imports the simulator.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from drivers.sensor_config import SyncedSettings
from edge.config_types import (
    NonNegativeFloat,
    PositiveFloat,
    Section,
    StereoBaseline,
    Vector3,
)


class FaultConfig(Section):
    """A scripted fault of a simulated sensor (mock-hardware tests, drills)."""

    kind: Literal["disconnect", "stall", "drop", "dust", "slow"]
    at_s: NonNegativeFloat
    for_s: PositiveFloat | None = None
    level: NonNegativeFloat = 1.0


class SimSensorConfig(SyncedSettings):
    """A simulated blaze-101 ("tof") or stereo pair of 2D cameras ("stereo", whose left
    camera sits at position_m; drivers/sim/stereo_camera.py) in the shared simulated
    world; see docs/simulator.md."""

    driver: Literal["sim"] = "sim"
    serial: str = ""  # "": SIM-<NAME>
    #: mounting pose in the world frame
    position_m: Vector3
    look_at_m: Vector3
    #: turn of the image about the optical axis from the look-at pose (image up ~ world +y)
    roll_deg: float = 0.0
    faults: list[FaultConfig] = []
    camera: Literal["tof", "stereo"] = "tof"
    baseline_m: StereoBaseline = 0.3  # stereo: left to right
    # the blaze settings the simulator models
    exposure_time_s: PositiveFloat | None = None
    #: stereo: the exposure set from the scene each frame, as a camera's auto exposure
    #: (drivers/sim/stereo_camera.py, `auto_exposure`); unset: on unless
    #: exposure_time_s fixes the exposure (a camera's ExposureAuto, off once set)
    exposure_auto: bool | None = None
    multi_camera_channel: Annotated[int, Field(ge=0, le=3)] | None = None
    confidence_min: Annotated[int, Field(ge=0, le=65535)] = 0

    @model_validator(mode="after")
    def _check(self) -> SimSensorConfig:
        if self.exposure_auto and self.camera != "stereo":
            raise ValueError('exposure_auto is a stereo pair\'s setting (camera = "stereo")')
        return self

    @property
    def auto_exposed(self) -> bool:
        """Whether a stereo pair's exposure is set from the scene (`exposure_auto`)."""
        if self.exposure_auto is not None:
            return self.exposure_auto
        return self.camera == "stereo" and self.exposure_time_s is None

    @property
    def named_serial(self) -> str:
        return self.serial
