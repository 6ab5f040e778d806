"""Simulated blaze-101 sensors looking at a simulated grizzly station (driver "sim").

`SimWorld` holds the rocks and renders frames; `shared_world` gives every sensor of one
service the same world; `SimSensor` is the Sensor backend with pacing and faults.
See docs/simulator.md for what is modelled.
"""

from drivers.sim.optics import Optics, ToFModel
from drivers.sim.sensor import SimSensor
from drivers.sim.shared import shared_world
from drivers.sim.world import SimWorld, TruthRock

__all__ = ["Optics", "SimSensor", "SimWorld", "ToFModel", "TruthRock", "shared_world"]
