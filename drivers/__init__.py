"""Sensor backends, registered by name and imported only when chosen.

As in python-can, a missing vendor SDK fails only when its backend is used:
`create_sensor("left", config, context)` imports `drivers.<module>` lazily.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.base import Sensor
    from edge.config import Config

#: driver name -> "module:class"
BACKENDS: dict[str, str] = {
    "sim": "drivers.sim:SimSensor",
    "blaze": "drivers.blaze:BlazeSensor",
    "stereo": "drivers.stereo:StereoSensor",
    "replay": "drivers.replay:ReplaySensor",
}


def backend_class(driver: str) -> type[Sensor]:
    """The Sensor class registered for `driver`."""
    try:
        target = BACKENDS[driver]
    except KeyError:
        raise ValueError(f"unknown sensor driver {driver!r}; known: {sorted(BACKENDS)}") from None
    module_name, class_name = target.split(":")
    return getattr(importlib.import_module(module_name), class_name)


def release_context(context: dict[str, Any]) -> None:
    """Release what the sensors of one context share, after they are closed: the
    simulated world, whose station runs in a child process."""
    world = context.pop("sim_world", None)
    if world is not None:
        world.close()


def create_sensor(name: str, config: Config, context: dict[str, Any]) -> Sensor:
    """A sensor for `config.sensors[name]`. `context` is shared by all sensors of one
    service (the simulated world lives there so both sim sensors see the same scene)."""
    sensor_config = config.sensors[name]
    cls = backend_class(sensor_config.driver)
    return cls.from_config(name, config, context)
