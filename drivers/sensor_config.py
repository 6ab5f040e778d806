"""What every sensor table (`[sensors.NAME]`) has, whichever driver reads it.

Each driver owns one model derived from `SensorSettings` in an SDK-free module
(drivers/<driver>_config.py) registered in `drivers.BACKENDS`; `edge.config`
validates a sensor table against the model its `driver` key names, so a key
another driver would read is an unknown key here.
"""

from __future__ import annotations

from pydantic import model_validator

from edge.config_types import NonNegativeFloat, PositiveFloat, Section


class SensorSettings(Section):
    """One sensor: `driver` (a Literal of the driver's registered name in each
    subclass) picks the backend; `rate_hz` is the frame rate it delivers at."""

    driver: str
    rate_hz: PositiveFloat = 30.0

    @property
    def named_serial(self) -> str:
        """The serial number the config names for the device ("" when it names none)."""
        return ""


class SyncedSettings(SensorSettings):
    """A sensor that can trigger on the shared PTP clock: every camera triggers at
    rate_hz, `sync_offset_s` into each period; None: free run on its own clock."""

    sync_offset_s: NonNegativeFloat | None = None

    @model_validator(mode="after")
    def _check_sync_offset(self) -> SyncedSettings:
        if self.sync_offset_s is not None and self.sync_offset_s >= 1.0 / self.rate_hz:
            raise ValueError(f"sync_offset_s {self.sync_offset_s} is not within one period "
                             f"of rate_hz {self.rate_hz} (< {1.0 / self.rate_hz:.6g} s)")
        return self
