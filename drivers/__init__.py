"""Sensor backends, registered by name and imported only when chosen.

As in python-can, a missing vendor SDK fails only when its backend is used:
`create_sensor("left", config, context)` imports `drivers.<module>` lazily. Each
backend also names its config model, in an SDK-free module, from which
`edge.config` builds the `[sensors]` union: one registry for both.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.base import Sensor
    from drivers.context import SensorContext
    from drivers.sensor_config import SensorSettings
    from edge.config import Config


@dataclass(frozen=True)
class Backend:
    """A driver: its Sensor class and its config model, each as "module:class"."""

    sensor: str
    config: str


#: driver name -> its backend
BACKENDS: dict[str, Backend] = {
    "sim": Backend("drivers.sim:SimSensor", "drivers.sim_config:SimSensorConfig"),
    "blaze": Backend("drivers.blaze:BlazeSensor", "drivers.blaze_config:BlazeSensorConfig"),
    "stereo": Backend("drivers.stereo:StereoSensor",
                      "drivers.stereo_config:StereoSensorConfig"),
    "replay": Backend("drivers.replay:ReplaySensor",
                      "drivers.replay_config:ReplaySensorConfig"),
}


def _load(target: str) -> Any:
    module_name, class_name = target.split(":")
    return getattr(importlib.import_module(module_name), class_name)


def sensor_config_models() -> dict[str, type[SensorSettings]]:
    """Driver name -> its config model (imports no SDK)."""
    return {name: _load(backend.config) for name, backend in BACKENDS.items()}


def backend_class(driver: str) -> type[Sensor]:
    """The Sensor class registered for `driver`."""
    try:
        backend = BACKENDS[driver]
    except KeyError:
        raise ValueError(f"unknown sensor driver {driver!r}; known: {sorted(BACKENDS)}") from None
    return _load(backend.sensor)


def create_sensor(name: str, config: Config, context: SensorContext) -> Sensor:
    """A sensor for `config.sensors[name]`. `context` is shared by all sensors of one
    service (the simulated world lives there so both sim sensors see the same scene)."""
    sensor_config = config.sensors[name]
    cls = backend_class(sensor_config.driver)
    return cls.from_config(name, config, context)
