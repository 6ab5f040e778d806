"""`SimSensor`: a simulated blaze-101 behind the common Sensor interface, with
pacing and the scripted faults of `[[sensors.NAME.faults]]`.

Faults are timed from the sensor's first `read()`, or from its first `open()`
when a disconnect at 0 s refuses it (a camera unplugged at boot), so a schedule
means the same however long the service took to start (a first run compiles
for a minute), and act where a real device would:
- disconnect: `open()` and `read()` raise SensorDisconnected while active; the
  device stays closed afterwards until it is opened again (as after an unplug);
- stall: `read()` waits its whole timeout and raises FrameTimeout;
- drop: that fraction (`level`) of frames is never delivered (seq numbers skip);
- dust: the sensor sees dust of `level` instead of `[sim] dust`;
- slow: each frame is delivered `level` seconds late (timestamped when it was
  taken); longer than the read timeout is a FrameTimeout.
"""

from __future__ import annotations

import math
import threading
import time
import zlib
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.base import FrameTimeout, Sensor, SensorDisconnected
from drivers.sim.shared import shared_world
from drivers.sim.world import SimWorld, sim_pose, sim_serial
from drivers.sim_config import FaultConfig
from edge.config import Config, ConfigError
from edge.model import Frame

if TYPE_CHECKING:
    from drivers.context import SensorContext
    from drivers.sim.station import SimStation

_FRACTION_KINDS = ("drop", "dust")


def check_faults(name: str, faults: list[FaultConfig]) -> None:
    """Reject fault levels a kind cannot have, naming the key (ConfigError, exit 2)."""
    for index, fault in enumerate(faults):
        if fault.kind in _FRACTION_KINDS and fault.level > 1.0:
            raise ConfigError(
                f"config key sensors.{name}.faults.{index}.level: {fault.kind} level is a "
                f"fraction 0..1, got {fault.level}"
            )


class SimSensor(Sensor):
    """A simulated ToF camera looking at the shared `SimWorld` from a fixed pose."""

    def __init__(self, name: str, world: SimWorld | SimStation, sensor_to_world: np.ndarray, *,
                 serial: str, rate_hz: float, faults: list[FaultConfig],
                 start_monotonic_s: float | None = None,
                 sync_offset_s: float | None = None) -> None:
        """`start_monotonic_s`: when the fault schedule starts (None: at the first read)."""
        super().__init__(name)
        check_faults(name, faults)
        self.world = world
        self.sensor_to_world = np.asarray(sensor_to_world, dtype=float)
        self._serial = serial
        self._period_s = 1.0 / rate_hz
        self._faults = list(faults)
        self._start_s = start_monotonic_s
        self._sync_offset_s = sync_offset_s
        self._rng = np.random.default_rng([zlib.crc32(name.encode()), 0xD40B])
        self._open = False
        self._seq = 0
        self._next_due_s = 0.0
        self._counts = {"frames": 0, "dropped": 0, "timeouts": 0, "disconnects": 0}
        self._lock = threading.Lock()

    @classmethod
    def from_config(cls, name: str, config: Config, context: SensorContext) -> SimSensor:
        sensor = config.sensors[name]
        pose = sim_pose(config, name)
        world = shared_world(config, context)
        return cls(
            name,
            world,
            pose,
            serial=sim_serial(config, name),
            rate_hz=sensor.rate_hz,
            faults=sensor.faults,
            sync_offset_s=sensor.sync_offset_s,
        )

    @property
    def serial(self) -> str:
        return self._serial

    def active_faults(self, now_s: float) -> dict[str, FaultConfig]:
        """The faults in effect at monotonic time `now_s` (the last listed wins per kind);
        before the schedule starts, those at 0 s."""
        elapsed = 0.0 if self._start_s is None else now_s - self._start_s
        return {
            fault.kind: fault
            for fault in self._faults
            if fault.at_s <= elapsed and (fault.for_s is None or elapsed < fault.at_s + fault.for_s)
        }

    def _fault_end_s(self, fault: FaultConfig) -> float:
        if fault.for_s is None:
            return np.inf
        start_s = time.monotonic() if self._start_s is None else self._start_s
        return start_s + fault.at_s + fault.for_s

    def open(self) -> None:
        if "disconnect" in self.active_faults(time.monotonic()):
            if self._start_s is None:  # unplugged at boot: the schedule starts now
                self._start_s = time.monotonic()
            raise SensorDisconnected(f"{self.name}: simulated sensor is unplugged")
        self._open = True
        self._next_due_s = self._next_trigger_s(time.monotonic())

    def _next_trigger_s(self, earliest_s: float) -> float:
        """The first trigger at or after `earliest_s`: then, on its own clock; with
        `sync_offset_s`, on the shared clock's grid (the world's start standing in for
        the PTP epoch), as a blaze in synchronised free run triggers."""
        if self._sync_offset_s is None:
            return earliest_s
        grid_s = self.world.start_s + self._sync_offset_s
        periods = math.ceil((earliest_s - grid_s) / self._period_s - 1e-9)
        return grid_s + periods * self._period_s

    def close(self) -> None:
        self._open = False

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {**self._counts, "next_seq": self._seq, "world_version": self.world.version}

    def _count(self, key: str) -> None:
        with self._lock:
            self._counts[key] += 1

    def read(self, timeout_s: float) -> Frame:
        if not self._open:
            raise SensorDisconnected(f"{self.name}: simulated sensor is not open")
        deadline = time.monotonic() + timeout_s
        if self._start_s is None:
            self._start_s = time.monotonic()
        while True:
            now = time.monotonic()
            faults = self.active_faults(now)
            if "disconnect" in faults:
                self._open = False
                self._count("disconnects")
                raise SensorDisconnected(f"{self.name}: simulated sensor was unplugged")
            if "stall" in faults:
                resume = self._fault_end_s(faults["stall"])
                if resume >= deadline:
                    self._timeout(deadline, "stalled")
                time.sleep(resume - now)
                continue
            due = self._next_due_s
            if due > deadline:
                self._timeout(deadline, "no frame due")
            time.sleep(max(due - now, 0.0))
            taken = time.monotonic()
            self._next_due_s = self._next_trigger_s(max(due + self._period_s, taken))
            seq = self._seq
            self._seq += 1
            if "drop" in faults and self._rng.random() < faults["drop"].level:
                self._count("dropped")
                continue
            break
        if "slow" in faults:
            delay = faults["slow"].level
            if taken + delay > deadline:
                self._timeout(deadline, "frame late")
            time.sleep(max(taken + delay - time.monotonic(), 0.0))
        dust = faults["dust"].level if "dust" in faults else None
        frame = self.world.frame(self.name, self.sensor_to_world, seq=seq, timestamp_s=taken,
                                 dust=dust)
        self._count("frames")
        return frame

    def _timeout(self, deadline: float, why: str) -> None:
        time.sleep(max(deadline - time.monotonic(), 0.0))
        self._count("timeouts")
        raise FrameTimeout(f"{self.name}: no frame within the timeout ({why})")
