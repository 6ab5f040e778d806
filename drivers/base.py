"""The one sensor interface every backend implements, and its failure modes.

Backends raise these exceptions instead of their SDK's, so the service can
count drops by reason and reconnect without knowing which device it talks to.
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, Any

from edge.model import Frame

if TYPE_CHECKING:
    from drivers.context import SensorContext
    from edge.config import Config


class SensorError(Exception):
    """Base of every sensor failure; the message names the sensor."""


class FrameTimeout(SensorError):
    """No frame arrived within the fetch timeout (counted as drop reason `timeout`)."""


class FrameIncomplete(SensorError):
    """A buffer arrived incomplete or unparseable (drop reason `incomplete`)."""


class SensorDisconnected(SensorError):
    """The device is gone; the caller closes it and reconnects with backoff."""


class Sensor(abc.ABC):
    """A source of frames. Not thread-safe: one acquisition thread owns it."""

    def __init__(self, name: str) -> None:
        self.name = name

    @classmethod
    @abc.abstractmethod
    def from_config(cls, name: str, config: Config, context: SensorContext) -> Sensor:
        """Build the sensor `name` from the service config (`config.sensors[name]`)."""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect and start acquisition; raises SensorDisconnected when it cannot."""

    @abc.abstractmethod
    def read(self, timeout_s: float) -> Frame:
        """The next frame; raises FrameTimeout, FrameIncomplete or SensorDisconnected."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop acquisition and release the device; safe to call twice."""

    @property
    def serial(self) -> str:
        """The device serial number, compared against the calibration file."""
        return ""

    def stats(self) -> dict[str, Any]:
        """Backend counters, called from the owning thread only. The service exports
        these keys per sensor (edge/metrics.py DRIVER_COUNTERS / DRIVER_GAUGES):
        `reconnects` (device re-created), `lost` (device declared lost), `incomplete`
        (incomplete buffers), `connected`, `last_frame_id` (the device's frame counter)."""
        return {}

    def __enter__(self) -> Sensor:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
