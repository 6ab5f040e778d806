"""Stereo sensors in the service: which sensors are pairs, the calibration each needs,
and `DepthSensor`, which gives their frames the depth cloud.

A stereo sensor is a GenICam pair (driver "stereo"), a simulated pair (driver
"sim", camera "stereo") or the replay of a recording whose `meta.json` holds
a stereo calibration for it. Its calibration comes from, in this order: the
calibration file's `[stereo]` table (when its `sensor` is this one or
unnamed), the simulator's exact rig, the recording's `meta.json`.

`DepthSensor` wraps the backend: each pair is rectified and matched in the
sensor's own acquisition thread (numba and OpenCV release the interpreter
lock, so two sensors' depth runs side by side), and the frame leaves with
`xyz_m`. A pair that cannot be matched (wrong size) is an incomplete frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from calibration.model import StereoCalibration
from drivers import backend_class
from drivers.base import FrameIncomplete, Sensor
from drivers.context import SensorContext
from drivers.recording import RecordingError, read_meta
from edge.config import Config, ConfigError
from edge.model import Frame
from edge.poses import configured_calibration
from edge.stereo.depth import StereoDepth


def is_stereo(config: Config, name: str) -> bool:
    """Whether sensor `name` delivers stereo pairs (whose depth the service computes)."""
    sensor = config.sensors[name]
    if sensor.driver == "stereo":
        return True
    if sensor.driver == "sim":
        return sensor.camera == "stereo"
    if sensor.driver == "replay":
        try:
            return name in read_meta(Path(sensor.path).expanduser()).stereo
        except RecordingError:
            return False  # the replay driver reports the recording
    return False


def has_stereo(config: Config) -> bool:
    """Whether any configured sensor is a stereo pair (`is_stereo`)."""
    return any(is_stereo(config, name) for name in config.sensors)


def stereo_calibration(config: Config, name: str,
                       recorded: dict[str, StereoCalibration | None] | None = None
                       ) -> StereoCalibration:
    """The calibration stereo sensor `name` is rectified with; ConfigError if none.
    `recorded`: a recording's calibrations (`edge detect`), after the calibration file."""
    sensor = config.sensors.get(name)
    calibration = configured_calibration(config)
    stereo = None if calibration is None else calibration.stereo
    if stereo is not None and stereo.sensor in ("", name):
        return stereo
    if recorded and recorded.get(name) is not None:
        return recorded[name]  # type: ignore[return-value]
    if sensor is not None and sensor.driver == "sim" and sensor.camera == "stereo":
        from drivers.sim.world import stereo_rig

        return stereo_rig(config, name).calibration(name)
    if sensor is not None and sensor.driver == "replay":
        try:
            from_meta = read_meta(Path(sensor.path).expanduser()).stereo.get(name)
        except RecordingError as exc:
            raise ConfigError(f"sensors.{name}.path: {exc}") from None
        if from_meta is not None:
            return from_meta  # None: recorded before the pair was calibrated
    where = config.calibration.file or "[calibration] file (unset)"
    raise ConfigError(f"sensors.{name}: stereo sensor without a stereo calibration: {where} "
                      f"has no [stereo] table for it (run `edge calibrate stereo --sensor "
                      f"{name}`)")


class DepthSensor(Sensor):
    """A stereo backend whose frames leave with `xyz_m` (rectified left camera frame)."""

    def __init__(self, inner: Sensor, depth: StereoDepth) -> None:
        super().__init__(inner.name)
        self.inner = inner
        self.depth = depth

    @classmethod
    def from_config(cls, name: str, config: Config, context: SensorContext) -> DepthSensor:
        inner = backend_class(config.sensors[name].driver).from_config(name, config, context)
        return cls(inner, StereoDepth(stereo_calibration(config, name), config.stereo))

    @property
    def serial(self) -> str:
        return self.inner.serial

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def stats(self) -> dict[str, Any]:
        return self.inner.stats()

    def read(self, timeout_s: float) -> Frame:
        frame = self.inner.read(timeout_s)
        try:
            with_depth, _ = self.depth.with_depth(frame)
        except ValueError as exc:
            raise FrameIncomplete(str(exc)) from None
        return with_depth


def create_sensor(name: str, config: Config, context: SensorContext) -> Sensor:
    """`drivers.create_sensor`, with stereo sensors wrapped to deliver depth."""
    if is_stereo(config, name):
        return DepthSensor.from_config(name, config, context)
    return backend_class(config.sensors[name].driver).from_config(name, config, context)


def refuse_without_pictures(config: Config, segmenter: Any) -> None:
    """ConfigError when `segmenter` looks at pictures (`needs_views`: the image pipeline)
    and none of the configured sensors is a stereo pair: it would never find a rock."""
    if getattr(segmenter, "needs_views", False) and not has_stereo(config):
        raise ConfigError(f"config key pipeline.name: the {segmenter.name} pipeline needs a "
                          f"stereo sensor's pictures; none of sensors "
                          f"{', '.join(sorted(config.sensors))} is a stereo pair")
