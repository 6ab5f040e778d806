"""Basler blaze-101 ToF camera (driver "blaze") through a GenTL producer.

The camera is configured on every (re)connection, each feature only where the
device has it (the offline viky producer lacks most blaze features, a newer
blaze firmware may lack others), with one log line for each missing feature.
Range is read as interleaved Coord3D_ABC32f, planar A/B/C parts or a C16
depth map, whichever the camera offers, and converted to metres at this
boundary.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

from drivers.base import Sensor
from drivers.genicam import GenICamDevice, execute_node, get_node, producers_for, set_node
from drivers.pixel_formats import DISTANCE_UNITS_M, Scan3d, decode_tof
from edge.model import Frame

if TYPE_CHECKING:
    from pathlib import Path

    from drivers.blaze_config import BlazeSensorConfig
    from drivers.context import SensorContext
    from edge.config import Config

log = logging.getLogger(__name__)

#: component -> pixel formats we can parse, best first (blaze first, then viky)
COMPONENT_FORMATS: dict[str, tuple[str, ...]] = {
    "Range": ("Coord3D_ABC32f", "Coord3D_ABC32f_Planar", "Coord3D_C16"),
    "Intensity": ("Mono16", "Mono8"),
    "Confidence": ("Confidence16", "Confidence8"),
}
_TEMPERATURE_POLL_S = 1.0


def configure_components(node_map: Any, sensor: str, wanted: dict[str, tuple[str, ...]]) -> None:
    """Enable the wanted components with the first pixel format the device offers and
    disable the others, so the payload holds exactly what we parse."""
    if not node_map.has_node("ComponentSelector"):
        log.info("%s: device has no ComponentSelector; using its single-part output", sensor)
        return
    selector = node_map.get_node("ComponentSelector")
    available = tuple(selector.symbolics)
    for component in wanted:
        if component not in available:
            log.info("%s: device has no %s component", sensor, component)
    for component in available:
        selector.value = component
        enable = component in wanted
        set_node(node_map, "ComponentEnable", enable, sensor=sensor)
        if not enable or not node_map.has_node("PixelFormat"):
            continue
        offered = tuple(node_map.get_node("PixelFormat").symbolics)
        choice = next((fmt for fmt in wanted[component] if fmt in offered), None)
        if choice is None:
            log.info("%s: %s offers %s, none of %s", sensor, component, offered, wanted[component])
        else:
            if choice != wanted[component][0]:
                log.info(
                    "%s: %s has no %s, using %s", sensor, component, wanted[component][0], choice
                )
            set_node(node_map, "PixelFormat", choice, sensor=sensor)


def read_scan3d(node_map: Any, sensor: str) -> Scan3d:
    """The Range component's per-coordinate scale and offset, invalid value, unit and
    intrinsics (the Scan3d nodes describe the component the ComponentSelector names)."""
    if node_map.has_node("ComponentSelector"):
        selector = node_map.get_node("ComponentSelector")
        if "Range" in selector.symbolics:
            selector.value = "Range"
    per_coordinate = node_map.has_node("Scan3dCoordinateSelector")
    scales, offsets = [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]
    for axis, coordinate in enumerate(("CoordinateA", "CoordinateB", "CoordinateC")):
        if per_coordinate:
            set_node(node_map, "Scan3dCoordinateSelector", coordinate, sensor=sensor)
        scales[axis] = float(get_node(node_map, "Scan3dCoordinateScale", 1.0))
        offsets[axis] = float(get_node(node_map, "Scan3dCoordinateOffset", 0.0))
    # the selector is left on CoordinateC, the depth the invalid value applies to
    invalid_value = None
    if get_node(node_map, "Scan3dInvalidDataFlag", False):
        invalid_value = float(get_node(node_map, "Scan3dInvalidDataValue", 0.0))
    unit = str(get_node(node_map, "Scan3dDistanceUnit", "Millimeter"))
    focal = get_node(node_map, "Scan3dFocalLength")
    u = get_node(node_map, "Scan3dPrincipalPointU")
    v = get_node(node_map, "Scan3dPrincipalPointV")
    return Scan3d(
        scale=(scales[0], scales[1], scales[2]),
        offset=(offsets[0], offsets[1], offsets[2]),
        invalid_value=invalid_value,
        unit_m=DISTANCE_UNITS_M.get(unit, 1e-3),
        focal_length_px=float(focal) if focal else None,
        principal_point_px=(float(u), float(v)) if u is not None and v is not None else None,
    )


class BlazeSensor(Sensor):
    """One blaze-101 by serial number; frames in metres, NaN invalid, sensor frame."""

    def __init__(self, name: str, settings: BlazeSensorConfig, producers: list[Path]) -> None:
        super().__init__(name)
        self._settings = settings
        self._scan3d = Scan3d()
        self._temperature: str | None = None
        self._temperature_read_s = 0.0
        self._device = GenICamDevice(name, producers, settings.serial, self._configure)

    @classmethod
    def from_config(cls, name: str, config: Config, context: SensorContext) -> BlazeSensor:
        settings = config.sensors[name]
        return cls(name, settings, producers_for(name, settings.cti))

    @property
    def serial(self) -> str:
        return self._settings.serial

    def _configure(self, node_map: Any) -> None:
        """Every setting of the sensor's config, where the device has the node."""
        s, name = self._settings, self.name
        set_node(node_map, "GenDCStreamingMode", "Off", sensor=name)
        formats = dict(COMPONENT_FORMATS)
        formats["Range"] = (s.range_format,) + tuple(
            fmt for fmt in formats["Range"] if fmt != s.range_format
        )
        configure_components(node_map, name, formats)
        if s.multi_camera_channel is not None:
            set_node(node_map, "MultiCameraChannel", s.multi_camera_channel, sensor=name)
        if s.operating_mode is not None:
            set_node(node_map, "OperatingMode", s.operating_mode, sensor=name)
        if s.exposure_time_s is not None:
            set_node(node_map, "ExposureTime", s.exposure_time_s * 1e6, sensor=name)  # us
        if node_map.has_node("AcquisitionFrameRateEnable"):
            set_node(node_map, "AcquisitionFrameRateEnable", True, sensor=name)
        set_node(node_map, "AcquisitionFrameRate", s.rate_hz, sensor=name)
        if s.sync_offset_s is not None:
            _synchronised_free_run(node_map, name, s.rate_hz, s.sync_offset_s)
        self._scan3d = read_scan3d(node_map, name)
        self._temperature_read_s = 0.0

    def open(self) -> None:
        self._device.open()

    def close(self) -> None:
        self._device.close()

    def read(self, timeout_s: float) -> Frame:
        acquisition = self._device.fetch(min(timeout_s, self._settings.fetch_timeout_s))
        decoded = decode_tof(acquisition.parts, self._scan3d, self._settings.confidence_min)
        return Frame(
            sensor=self.name,
            serial=self.serial,
            seq=acquisition.seq,
            timestamp_s=acquisition.timestamp_s,
            xyz_m=decoded.xyz_m,
            intensity=decoded.intensity,
            confidence=decoded.confidence,
            temperature_state=self._temperature_state(),
        )

    def _temperature_state(self) -> str | None:
        """TemperatureState (Ok / Critical / Error), polled once a second, None if absent."""
        now = time.monotonic()
        if now - self._temperature_read_s >= _TEMPERATURE_POLL_S:
            self._temperature_read_s = now
            value = self._device.feature("TemperatureState")
            self._temperature = None if value is None else str(value)
        return self._temperature

    def stats(self) -> dict[str, Any]:
        stats = self._device.stats()
        stats["temperature_state"] = self._temperature
        return stats


def _synchronised_free_run(node_map: Any, name: str, rate_hz: float, offset_s: float) -> None:
    """PTP-synchronised free run: the cameras trigger on one clock, so the two frames
    of a frame set are taken `offset_s` apart instead of up to a period apart (the
    set is as old as its older frame). Start time = offset into the PTP epoch's
    periods; the timer runs at rate_hz."""
    set_node(node_map, "PtpEnable", True, sensor=name)
    set_node(node_map, "SyncFreeRunTimerEnable", False, sensor=name)
    set_node(node_map, "SyncFreeRunTimerTriggerRateAbs", rate_hz, sensor=name)
    start_ns = round(offset_s * 1e9)
    set_node(node_map, "SyncFreeRunTimerStartTimeLow", start_ns & 0xFFFFFFFF, sensor=name)
    set_node(node_map, "SyncFreeRunTimerStartTimeHigh", start_ns >> 32, sensor=name)
    execute_node(node_map, "SyncFreeRunTimerUpdate", sensor=name)
    set_node(node_map, "SyncFreeRunTimerEnable", True, sensor=name)
