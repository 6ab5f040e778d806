"""`SimStation`: the simulated world in its own process, frames through shared memory.

A blaze images on its own hardware; the host only receives finished buffers.
With the simulated world inside the service, its noise (2 ms a frame per
camera), strikes (30-50 ms) and loads (150 ms) ran on the service's
interpreter lock, and the service benchmark measured the simulator as much as
the service. With `[sim] process = true` the one `SimWorld` of a service runs
in a child process instead and the service's side of a frame is a copy out of
shared memory.

Per simulated sensor one pipe and one shared frame buffer (a sensor thread
waits only for its own frame, never behind a strike); one control pipe for
strikes and ground truth. The child exits when the parent closes the pipes
or dies (end of file on every pipe).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
import weakref
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from drivers.base import SensorDisconnected
from drivers.sim.optics import Optics
from drivers.sim.world import SimWorld, TruthRock, sim_pose, sim_serial
from edge.config import Config, ConfigError
from edge.model import Frame

log = logging.getLogger(__name__)

#: the per-pixel arrays of a simulated frame: (name, channels, dtype)
_FIELDS = (("xyz_m", 3, np.float32), ("intensity", 1, np.uint16),
           ("confidence", 1, np.uint16), ("truth_ids", 1, np.int32))
#: how long close() waits for the child before terminating it
CLOSE_TIMEOUT_S = 5.0
#: the child's niceness: simulated cameras yield the processors to the service, as real
#: cameras, imaging on their own hardware, take nothing from it
NICENESS = 10


def _frame_views(buffer: memoryview, optics: Optics) -> dict[str, np.ndarray]:
    """The arrays of one frame laid out one after another in `buffer`. Made per frame
    and dropped after use: a view kept alive would stop the buffer from closing."""
    views, offset = {}, 0
    for name, channels, dtype in _FIELDS:
        shape = (optics.height, optics.width, channels) if channels > 1 else (
            optics.height, optics.width)
        count = int(np.prod(shape))
        views[name] = np.frombuffer(buffer, dtype=dtype, count=count, offset=offset
                                    ).reshape(shape)
        offset += count * np.dtype(dtype).itemsize
    return views


def _frame_bytes(optics: Optics) -> int:
    return sum(optics.width * optics.height * channels * np.dtype(dtype).itemsize
               for _, channels, dtype in _FIELDS)


class SimStation:
    """The SimWorld calls a simulated sensor and the simulated boom make, served by a
    child process: `frame`, `break_rock_near`, `truth_rocks`, `version`, `start_s`."""

    def __init__(self, config: Config) -> None:
        self.optics = Optics()
        #: the child's world times its loads and sync grid from here (system monotonic)
        self.start_s = time.monotonic()
        self._version = 0
        names = [name for name, sensor in config.sensors.items() if sensor.driver == "sim"]
        context = multiprocessing.get_context("spawn")
        self._buffers = {name: SharedMemory(create=True, size=_frame_bytes(self.optics))
                         for name in names}
        self._finalizer = weakref.finalize(self, _release, list(self._buffers.values()))
        pipes = {name: context.Pipe() for name in names}
        control, child_control = context.Pipe()
        self._pipes = {name: parent for name, (parent, _) in pipes.items()}
        self._locks = {name: threading.Lock() for name in names}
        self._control = control
        self._control_lock = threading.Lock()
        self._serials = {name: sim_serial(config, name) for name in names}
        buffer_names = {name: buffer.name for name, buffer in self._buffers.items()}
        self._process = context.Process(
            target=_serve, name="sim-station", daemon=True,
            args=(config, self.start_s, buffer_names,
                  {name: child for name, (_, child) in pipes.items()}, child_control))
        self._process.start()
        for _, child in pipes.values():
            child.close()
        child_control.close()

    @property
    def version(self) -> int:
        """The geometry version of the last frame delivered (no round trip: the sensors'
        stats ask for it every second)."""
        return self._version

    def frame(self, sensor_name: str, sensor_to_world: np.ndarray, *, seq: int,
              timestamp_s: float, dust: float | None = None) -> Frame:
        """As `SimWorld.frame`, rendered in the child; SensorDisconnected when it is gone."""
        pipe = self._pipes[sensor_name]
        with self._locks[sensor_name]:
            reply = self._ask(pipe, (np.asarray(sensor_to_world, dtype=float), seq,
                                     timestamp_s, dust))
            views = _frame_views(self._buffers[sensor_name].buf, self.optics)
            arrays = {name: view.copy() for name, view in views.items()}
        self._version = reply
        return Frame(sensor=sensor_name, serial=self._serials[sensor_name], seq=seq,
                     timestamp_s=timestamp_s, **arrays)

    def break_rock_near(self, point_m: np.ndarray) -> bool:
        """As `SimWorld.break_rock_near`."""
        with self._control_lock:
            return bool(self._ask(self._control, ("break", np.asarray(point_m, dtype=float))))

    def truth_rocks(self) -> list[TruthRock]:
        """As `SimWorld.truth_rocks`."""
        with self._control_lock:
            return self._ask(self._control, ("truth", None))

    def _ask(self, pipe: Connection, request: object) -> object:
        try:
            pipe.send(request)
            status, value = pipe.recv()
        except (EOFError, OSError):
            raise SensorDisconnected(
                f"simulated station process ended (exit code {self._process.exitcode})"
            ) from None
        if status == "error":
            raise RuntimeError(f"simulated station: {value}")
        return value

    def close(self) -> None:
        """End the child and release the frame buffers."""
        for pipe in [*self._pipes.values(), self._control]:
            pipe.close()
        self._process.join(CLOSE_TIMEOUT_S)
        if self._process.is_alive():
            log.warning("simulated station did not end within %.0f s; terminating",
                        CLOSE_TIMEOUT_S)
            self._process.terminate()
            self._process.join(CLOSE_TIMEOUT_S)
        self._finalizer()


def _release(buffers: list[SharedMemory]) -> None:
    for buffer in buffers:
        try:
            buffer.close()
            buffer.unlink()
        except (BufferError, FileNotFoundError):
            pass  # a view still exported, or already gone: the OS frees it at exit


# --- the child process -----------------------------------------------------------------


def _serve(config: Config, start_s: float, buffer_names: dict[str, str],
           pipes: dict[str, Connection], control: Connection) -> None:
    os.nice(NICENESS)
    # Ctrl-C and systemd's SIGTERM reach the whole group: the child ends when the service
    # closes its pipes, not before, so the service's last frames and its stop stay clean.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    world = SimWorld(config)
    world.start_s = start_s
    for name in pipes:  # cast every view before the first request: first frames come together
        try:
            pose = sim_pose(config, name)
        except ConfigError:
            continue  # SimSensor.from_config reports it to the service
        world.render(name, pose, seq=0, timestamp_s=start_s)
    buffers = {name: SharedMemory(name=buffer_name) for name, buffer_name in buffer_names.items()}
    threads = [threading.Thread(target=_serve_sensor, name=f"station-{name}", daemon=True,
                                args=(world, name, pipes[name], buffers[name]))
               for name in pipes]
    for thread in threads:
        thread.start()
    while True:
        try:
            op, argument = control.recv()
        except (EOFError, OSError):
            break
        try:
            value = world.break_rock_near(argument) if op == "break" else world.truth_rocks()
        except Exception as exc:  # a simulator bug is the caller's error, not the child's end
            control.send(("error", f"{type(exc).__name__}: {exc}"))
            continue
        control.send(("ok", value))
    for thread in threads:
        thread.join(CLOSE_TIMEOUT_S)
    for buffer in buffers.values():
        buffer.close()


def _serve_sensor(world: SimWorld, name: str, pipe: Connection, buffer: SharedMemory) -> None:
    while True:
        try:
            pose, seq, timestamp_s, dust = pipe.recv()
        except (EOFError, OSError):
            return
        try:
            frame = world.frame(name, pose, seq=seq, timestamp_s=timestamp_s, dust=dust)
            for field, view in _frame_views(buffer.buf, world.optics).items():
                view[...] = getattr(frame, field)
        except Exception as exc:
            pipe.send(("error", f"{type(exc).__name__}: {exc}"))
            continue
        pipe.send(("ok", world.version))
