"""The one simulated world of a run's sensors, in the run's SensorContext.

Its own module because it chooses between the two kinds of world: `SimWorld` in
the caller's process and `SimStation`, which runs a `SimWorld` in child processes
(and so imports world.py; world.py imports neither).
"""

from __future__ import annotations

from drivers.context import SensorContext
from drivers.sim.station import SimStation
from drivers.sim.world import SimWorld
from edge.config import Config

#: the key of the simulated world in a SensorContext
WORLD_KEY = "drivers.sim.world"


def shared_world(config: Config, context: SensorContext) -> SimWorld | SimStation:
    """The one world of a run's sensors: created on first use, in a child process
    (`SimStation`) with `[sim] process = true`; closing the context closes it. The world
    is also the context's strike hook: a simulated strike breaks the rock it hits."""

    def create() -> SimWorld | SimStation:
        world = SimStation(config) if config.sim.process else SimWorld(config)
        context.exit_stack.callback(world.close)
        context.strike = world.break_rock_near
        return world

    return context.shared(WORLD_KEY, create)
