"""A stereo pair of 2D GenICam cameras (driver "stereo"), paired by timestamp.

Both cameras are opened by serial on the same shared Harvester. A frame is a
left and a right picture whose host times lie within `pair_tolerance_s`; the
older picture of a pair that does not match is dropped and counted
(`sync_miss`), because depth from a mismatched pair is wrong where the pile
moves. Host times are the cameras' buffer timestamps mapped onto the host
clock (DeviceClock), or the arrival time for cameras without timestamps; a
pair is meant to be hardware-triggered, so that both pictures leave together.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from drivers.base import FrameTimeout, Sensor, SensorDisconnected
from drivers.genicam import Acquisition, GenICamDevice, producers_for, set_node
from drivers.pixel_formats import decode_image
from edge.model import Frame

if TYPE_CHECKING:
    from pathlib import Path

    from drivers.context import SensorContext
    from drivers.stereo_config import StereoSensorConfig
    from edge.config import Config

#: pixel formats a stereo camera may deliver, preferred first
IMAGE_FORMATS = ("Mono8", "BayerRG8", "RGB8")
SIDES = ("left", "right")


def configure_2d(node_map: Any, sensor: str) -> None:
    """Only the 2D picture: the intensity component where there are components, and a
    pixel format we can convert (the camera's own when it is one of them)."""
    if node_map.has_node("ComponentSelector"):
        selector = node_map.get_node("ComponentSelector")
        for component in selector.symbolics:
            selector.value = component
            set_node(node_map, "ComponentEnable", component == "Intensity", sensor=sensor)
        selector.value = "Intensity"
    set_node(node_map, "GenDCStreamingMode", "Off", sensor=sensor)
    if not node_map.has_node("PixelFormat"):
        return
    pixel_format = node_map.get_node("PixelFormat")
    if pixel_format.value not in IMAGE_FORMATS:
        offered = tuple(pixel_format.symbolics)
        choice = next((fmt for fmt in IMAGE_FORMATS if fmt in offered), None)
        if choice is None:
            raise SensorDisconnected(f"{sensor}: camera offers {offered}, none of {IMAGE_FORMATS}")
        set_node(node_map, "PixelFormat", choice, sensor=sensor)


class StereoSensor(Sensor):
    """Two cameras, one Frame per matched pair: xyz_m None, images {"left", "right"}."""

    def __init__(self, name: str, settings: StereoSensorConfig, producers: list[Path]) -> None:
        super().__init__(name)
        self._settings = settings
        serials = {"left": settings.left_serial, "right": settings.right_serial}
        self._devices = {
            side: GenICamDevice(
                f"{name}.{side}",
                producers,
                serials[side],
                lambda node_map, side=side: self._configure(node_map, side),
            )
            for side in SIDES
        }
        self._pending: dict[str, Acquisition] = {}
        self._pairs = 0
        self._sync_miss = 0

    @classmethod
    def from_config(cls, name: str, config: Config, context: SensorContext) -> StereoSensor:
        settings = config.sensors[name]
        return cls(name, settings, producers_for(name, settings.cti))

    @property
    def serial(self) -> str:
        return f"{self._settings.left_serial}/{self._settings.right_serial}"

    def _configure(self, node_map: Any, side: str) -> None:
        configure_2d(node_map, f"{self.name}.{side}")
        set_node(
            node_map, "AcquisitionFrameRate", self._settings.rate_hz, sensor=f"{self.name}.{side}"
        )

    def open(self) -> None:
        opened = []
        try:
            for side in SIDES:
                self._devices[side].open()
                opened.append(side)
        except Exception:
            for side in opened:
                self._devices[side].close()
            raise
        self._pending.clear()

    def close(self) -> None:
        for device in self._devices.values():
            device.close()
        self._pending.clear()

    def read(self, timeout_s: float) -> Frame:
        """The next pair within the tolerance; unmatched pictures are dropped and counted."""
        deadline = time.monotonic() + min(timeout_s, self._settings.fetch_timeout_s)
        tolerance = self._settings.pair_tolerance_s
        while True:
            for side in SIDES:
                if side not in self._pending:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise FrameTimeout(f"{self.name}: no {side} picture in {timeout_s} s")
                    self._pending[side] = self._devices[side].fetch(remaining)
            left, right = self._pending["left"], self._pending["right"]
            skew_s = left.timestamp_s - right.timestamp_s
            if abs(skew_s) <= tolerance:
                self._pending.clear()
                return self._frame(left, right)
            self._sync_miss += 1
            del self._pending["left" if skew_s < 0 else "right"]

    def _frame(self, left: Acquisition, right: Acquisition) -> Frame:
        images = {"left": decode_image(left.parts[0]), "right": decode_image(right.parts[0])}
        self._pairs += 1
        return Frame(
            sensor=self.name,
            serial=self.serial,
            seq=self._pairs - 1,
            timestamp_s=min(left.timestamp_s, right.timestamp_s),
            xyz_m=None,
            images=images,
        )

    def stats(self) -> dict[str, Any]:
        stats: dict[str, Any] = {"pairs": self._pairs, "sync_miss": self._sync_miss}
        for side, device in self._devices.items():
            for key, value in device.stats().items():
                stats[f"{side}_{key}"] = value
        for key in ("timeout", "incomplete", "sequence_gap", "reconnects", "lost"):
            stats[key] = stats[f"left_{key}"] + stats[f"right_{key}"]
        stats["connected"] = stats["left_connected"] and stats["right_connected"]
        return stats
