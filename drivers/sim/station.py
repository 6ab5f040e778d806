"""`SimStation`: the simulated world in processes of its own, frames through shared memory.

A blaze images on its own hardware; the host only receives finished buffers.
With the simulated world inside the service, its noise (2 ms a frame per
camera), strikes (30-50 ms) and loads (150 ms) ran on the service's
interpreter lock, and the service benchmark measured the simulator as much as
the service. With `[sim] process = true` the one `SimWorld` of a service runs
in a child process instead and the service's side of a frame is a copy out of
shared memory.

Two children: the render process (`sim-station`: the cameras) and the physics
process (`sim-physics`: strikes, settling, new loads on the station's clock).
With the physics in the render process, a strike's settle held that process's
interpreter lock and its share of the processors, and the frames taken in the
0.1 s after a strike reached the service 20 ms later on average than the
others (docs/operations.md): a camera does not wait for the boom. The physics
process, niced below the cameras, also ray-casts every change for the cameras'
poses and sends it as the rocks that changed and the pixels of the cameras' views
that it altered (`ViewUpdate`); the render process applies them (`SimWorld.adopt`)
and only images. (Cast in the render process, a load's views held its interpreter
lock 40-55 ms on both processors, the frames waiting behind it.)

Per simulated sensor one pipe and one shared frame buffer (a sensor thread
waits only for its own frame, never behind a strike); one control pipe for
strikes and ground truth.

No child outlives its parent: each ends at end of file on its pipes (the
parent closed the station, or died), when its parent process is gone (it looks
every `PARENT_POLL_S`, for a child stuck in a cast when the parent died), and
at the latest `TERM_GRACE_S` after a SIGTERM. The grace keeps a service's stop
clean when systemd signals the whole group (the service closes the station
first), and bounds multiprocessing's exit handler, which terminates and then
joins every daemonic child of a parent that never closed its station. The
grace is the kernel's timer: at its end SIGALRM's default action ends the
process, whatever its threads are doing, however long they wait for a
processor (the children run at nice 19 once up).
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import multiprocessing.synchronize
import os
import queue
import signal
import sys
import threading
import time
import weakref
from collections.abc import Callable, Iterable
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from drivers.base import FrameTimeout, SensorDisconnected
from drivers.sim.optics import Optics, ViewUpdate
from drivers.sim.world import SimWorld, TruthRock, is_sim_tof, sim_pose, sim_serial, stereo_rig
from edge.config import Config, ConfigError
from edge.model import Frame

log = logging.getLogger(__name__)

#: the per-pixel arrays of a simulated frame: (name, channels, dtype)
_FIELDS = (("xyz_m", 3, np.float32), ("intensity", 1, np.uint16),
           ("confidence", 1, np.uint16), ("truth_ids", 1, np.int32))
#: ... of a simulated stereo pair (`images` left and right, the left camera's truth)
_STEREO_FIELDS = (("left", 1, np.uint8), ("right", 1, np.uint8), ("truth_ids", 1, np.int32),
                  ("truth_depth_m", 1, np.float32))
#: how long close() waits for a child to end before terminating it, and then before
#: killing it (a niced child on a loaded machine takes seconds to exit)
CLOSE_TIMEOUT_S = 15.0
#: how long a frame waits for the render child's answer before it is a FrameTimeout
#: (below the service's stage hang limit; a loaded machine renders in milliseconds)
REPLY_TIMEOUT_S = 5.0
#: how long the station waits for its render child to come up (imports, scene, first casts)
START_TIMEOUT_S = 60.0
#: how often it looks whether the child is still alive meanwhile
START_POLL_S = 0.1
#: how often a child looks whether its parent process is still there
PARENT_POLL_S = 0.5
#: how long after a SIGTERM a child ends by itself if its pipes are not closed first
TERM_GRACE_S = 2.0
#: the signal that ends it then (its default action, taken by the kernel)
GRACE_SIGNAL = signal.SIGALRM
#: a child's exit status when it ended because its parent is gone
EXIT_ORPHANED = 128 + signal.SIGTERM
#: the render child's control thread's niceness (Linux renices only the calling thread:
#: the render threads, started before, keep the service's priority, or SCHED_FIFO one
#: above its frame path with realtime cameras, see `camera_priority`)
NICENESS = 10
#: the physics child's: below the cameras, which must not wait for a strike
PHYSICS_NICENESS = 19
#: how often the physics process looks at the clock for a load that is due
ADVANCE_PERIOD_S = 0.05


class _Layout:
    """What one simulated sensor's frames hold and their image size."""

    def __init__(self, config: Config, name: str) -> None:
        if is_sim_tof(config, name):
            optics = Optics()
            self.fields, self.width, self.height = _FIELDS, optics.width, optics.height
        else:
            rig = stereo_rig(config, name)
            self.fields, self.width, self.height = _STEREO_FIELDS, rig.width, rig.height

    def frame(self, arrays: dict[str, np.ndarray], **keys: object) -> Frame:
        if "left" in arrays:
            images = {side: arrays.pop(side) for side in ("left", "right")}
            return Frame(**keys, xyz_m=None, images=images, **arrays)  # type: ignore[arg-type]
        return Frame(**keys, **arrays)  # type: ignore[arg-type]


def _frame_views(buffer: memoryview, layout: _Layout) -> dict[str, np.ndarray]:
    """The arrays of one frame laid out one after another in `buffer`. Made per frame
    and dropped after use: a view kept alive would stop the buffer from closing."""
    views, offset = {}, 0
    for name, channels, dtype in layout.fields:
        shape = (layout.height, layout.width, channels) if channels > 1 else (
            layout.height, layout.width)
        count = int(np.prod(shape))
        views[name] = np.frombuffer(buffer, dtype=dtype, count=count, offset=offset
                                    ).reshape(shape)
        offset += count * np.dtype(dtype).itemsize
    return views


def _frame_bytes(layout: _Layout) -> int:
    return sum(layout.width * layout.height * channels * np.dtype(dtype).itemsize
               for _, channels, dtype in layout.fields)


class SimStation:
    """The SimWorld calls a simulated sensor and the simulated boom make, served by the
    child processes: `frame`, `break_rock_near`, `truth_rocks`, `version`, `start_s`."""

    def __init__(self, config: Config) -> None:
        self.optics = Optics()
        #: the child's world times its loads and sync grid from here (system monotonic)
        self.start_s = time.monotonic()
        self._version = 0
        names = [name for name, sensor in config.sensors.items() if sensor.driver == "sim"]
        context = multiprocessing.get_context("spawn")
        self._layouts = {name: _Layout(config, name) for name in names}
        self._buffers = {name: SharedMemory(create=True, size=_frame_bytes(self._layouts[name]))
                         for name in names}
        pipes = {name: context.Pipe() for name in names}
        control, child_control = context.Pipe()
        to_physics, physics_end = context.Pipe()
        self._serving = context.Event()
        self._pipes = {name: parent for name, (parent, _) in pipes.items()}
        self._requests = itertools.count()
        # also at interpreter exit, before multiprocessing's exit handler joins the children
        self._finalizer = weakref.finalize(self, _release, list(self._buffers.values()),
                                           [*self._pipes.values(), control])
        self._locks = {name: threading.Lock() for name in names}
        self._control = control
        self._control_lock = threading.Lock()
        self._serials = {name: sim_serial(config, name) for name in names}
        buffer_names = {name: buffer.name for name, buffer in self._buffers.items()}
        parent_pid = os.getpid()
        self._physics = context.Process(
            target=_serve_then_exit, name="sim-physics", daemon=True,
            args=(_serve_physics, config, self.start_s, physics_end, parent_pid))
        self._process = context.Process(
            target=_serve_then_exit, name="sim-station", daemon=True,
            args=(_serve, config, self.start_s, buffer_names,
                  {name: child for name, (_, child) in pipes.items()}, child_control,
                  to_physics, parent_pid, self._serving))
        self._physics.start()
        self._process.start()
        for _, child in pipes.values():
            child.close()
        for end in (child_control, to_physics, physics_end):
            end.close()
        self._wait_until_serving()

    def _wait_until_serving(self) -> None:
        """Return once the render child serves frames: a sensor opened before would stamp
        its first frame, then wait seconds for the child's start-up, and the service would
        get that frame seconds old, which no camera delivers. A child that ends or never
        serves fails the first frame instead (SensorDisconnected, FrameTimeout)."""
        try:
            if not self._serving_within(START_TIMEOUT_S):
                log.warning("simulated station not serving after %.0f s", START_TIMEOUT_S)
        except SensorDisconnected:
            return

    def _serving_within(self, wait_s: float) -> bool:
        """Whether the render child serves frames, waited for up to `wait_s`;
        SensorDisconnected when it ended before it did."""
        deadline_s = time.monotonic() + wait_s
        while not self._serving.wait(min(START_POLL_S, max(0.0, deadline_s - time.monotonic()))):
            if not self._process.is_alive():
                raise SensorDisconnected(f"simulated station process ended (exit code "
                                         f"{self._process.exitcode})")
            if time.monotonic() >= deadline_s:
                return False
        return True

    @property
    def version(self) -> int:
        """The geometry version of the last frame delivered (no round trip: the sensors'
        stats ask for it every second)."""
        return self._version

    def frame(self, sensor_name: str, sensor_to_world: np.ndarray, *, seq: int,
              timestamp_s: float, dust: float | None = None) -> Frame:
        """As `SimWorld.frame`, rendered in the child (the first waits for it to serve);
        SensorDisconnected when it is gone, FrameTimeout when it does not answer within
        `REPLY_TIMEOUT_S` (its late answer is passed over by the next frame)."""
        pipe = self._pipes[sensor_name]
        with self._locks[sensor_name]:
            reply = self._ask(pipe, (np.asarray(sensor_to_world, dtype=float), seq,
                                     timestamp_s, dust), timeout_s=REPLY_TIMEOUT_S)
            layout = self._layouts[sensor_name]
            views = _frame_views(self._buffers[sensor_name].buf, layout)
            arrays = {name: view.copy() for name, view in views.items()}
        self._version = reply
        return layout.frame(arrays, sensor=sensor_name, serial=self._serials[sensor_name],
                            seq=seq, timestamp_s=timestamp_s)

    def break_rock_near(self, point_m: np.ndarray) -> bool:
        """As `SimWorld.break_rock_near`."""
        with self._control_lock:
            return bool(self._ask(self._control, ("break", np.asarray(point_m, dtype=float))))

    def truth_rocks(self) -> list[TruthRock]:
        """As `SimWorld.truth_rocks`."""
        with self._control_lock:
            return self._ask(self._control, ("truth", None))

    def _ask(self, pipe: Connection, request: tuple, timeout_s: float | None = None
             ) -> object:
        """One request and its answer; answers to earlier requests that timed out are
        passed over (each is numbered)."""
        number = next(self._requests)
        if timeout_s is not None and not self._serving_within(START_TIMEOUT_S):
            raise FrameTimeout(f"simulated station not serving after {START_TIMEOUT_S:.0f} s")
        deadline_s = None if timeout_s is None else time.monotonic() + timeout_s
        try:
            pipe.send((number, *request))
            while True:
                if deadline_s is not None and not pipe.poll(
                        max(0.0, deadline_s - time.monotonic())):
                    raise FrameTimeout(f"simulated station did not answer within "
                                       f"{timeout_s:.0f} s")
                answered, status, value = pipe.recv()
                if answered == number:
                    break
        except (EOFError, OSError):
            raise SensorDisconnected(
                f"simulated station process ended (exit code {self._process.exitcode})"
            ) from None
        if status == "error":
            raise RuntimeError(f"simulated station: {value}")
        return value

    def close(self) -> None:
        """End the children (the physics process follows the render process) and release
        the frame buffers."""
        for pipe in [*self._pipes.values(), self._control]:
            pipe.close()
        for process in (self._process, self._physics):
            process.join(CLOSE_TIMEOUT_S)
            if process.is_alive():
                log.warning("simulated station's %s did not end within %.0f s; terminating",
                            process.name, CLOSE_TIMEOUT_S)
                process.terminate()
                process.join(CLOSE_TIMEOUT_S)
            if process.is_alive():
                log.warning("simulated station's %s did not end on SIGTERM; killing it",
                            process.name)
                process.kill()
                process.join()
        self._finalizer()


def _release(buffers: list[SharedMemory], pipes: list[Connection]) -> None:
    for pipe in pipes:
        pipe.close()  # the children end at end of file
    for buffer in buffers:
        try:
            buffer.close()
            buffer.unlink()
        except (BufferError, FileNotFoundError):
            pass  # a view still exported, or already gone: the OS frees it at exit


def _serve_then_exit(serve: Callable[..., None], *args: object) -> None:
    """A child's `serve`, and the process ended as soon as it returns (exit status 0):
    a child has nothing to save, and the interpreter's teardown (its modules, the world's
    arrays, at nice 19 on a loaded machine) took 9 to 25 s after the station closed the
    pipes, most of a service's stop and past systemd's TimeoutStopSec. An exception
    still ends it through multiprocessing (exit status 1, the traceback on stderr)."""
    serve(*args)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


# --- the render process ---------------------------------------------------------------


def _end_with_parent(parent_pid: int) -> None:
    """A child's exits besides end of file: Ctrl-C (the whole group gets it) is ignored,
    the service closes the station when it stops; a SIGTERM (systemd's stop reaches the
    whole group, multiprocessing's exit handler terminates) ends the child `TERM_GRACE_S`
    later, when the service has had the time to close it; a parent gone ends it at once.

    The SIGTERM handler only starts the kernel's timer (a second SIGTERM keeps the first
    deadline): nothing is started from a signal handler, which runs wherever the main
    thread was interrupted (a thread started there waits on threading's own lock, which
    that code may hold), and no thread of the child need get a processor or the
    interpreter lock at the deadline."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(GRACE_SIGNAL, signal.SIG_DFL)

    def terminated(signum: int, frame: object) -> None:
        if signal.getitimer(signal.ITIMER_REAL)[0] == 0.0:
            signal.setitimer(signal.ITIMER_REAL, TERM_GRACE_S)

    signal.signal(signal.SIGTERM, terminated)

    def watch_parent() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(EXIT_ORPHANED)

    threading.Thread(target=watch_parent, name="watch-parent", daemon=True).start()


def _poses(config: Config, names: Iterable[str]) -> dict[str, np.ndarray]:
    """The simulated sensors' poses; one the config cannot give is left out here
    (`SimSensor.from_config` reports it to the service)."""
    poses = {}
    for name in names:
        try:
            poses[name] = sim_pose(config, name)
        except ConfigError:
            continue
    return poses


def _serve(config: Config, start_s: float, buffer_names: dict[str, str],
           pipes: dict[str, Connection], control: Connection, to_physics: Connection,
           parent_pid: int, serving: multiprocessing.synchronize.Event) -> None:
    _end_with_parent(parent_pid)
    world = SimWorld(config)  # its first load is the physics process's: same seed, same rocks
    world.start_s = start_s
    # cast every view before the first request: first frames come together
    for name, pose in _poses(config, pipes).items():
        world.render(name, pose, seq=0, timestamp_s=start_s)
    physics = _PhysicsLink(world, to_physics)
    buffers = {name: SharedMemory(name=buffer_name) for name, buffer_name in buffer_names.items()}
    threads = [threading.Thread(target=_serve_sensor, name=f"station-{name}", daemon=True,
                                args=(world, name, pipes[name], buffers[name],
                                      _Layout(config, name), camera_priority(config)))
               for name in pipes]
    for thread in threads:
        thread.start()
    # niced once up: at 10 from the start, a loaded machine's other work kept the imports,
    # scene and first casts from the processors for tens of seconds
    os.nice(NICENESS)
    serving.set()
    while True:
        try:
            number, op, argument = control.recv()
        except (EOFError, OSError):
            break
        try:
            value = physics.strike(argument) if op == "break" else world.truth_rocks()
        except Exception as exc:  # a simulator bug is the caller's error, not the child's end
            control.send((number, "error", f"{type(exc).__name__}: {exc}"))
            continue
        control.send((number, "ok", value))
    to_physics.close()
    for thread in threads:
        thread.join(CLOSE_TIMEOUT_S)
    for buffer in buffers.values():
        buffer.close()


def camera_priority(config: Config) -> int:
    """The SCHED_FIFO priority of the render threads (the cameras): one above the
    service's frame path (`service.realtime_priority`) with `[sim] realtime_cameras`,
    else 0 (normal priority), as without a real-time frame path.

    A camera images on its own hardware: its frame is out a fixed time after the
    trigger whatever the host does. A render thread at normal priority on the
    service's processors instead waited for every frame-path thread at SCHED_FIFO to
    block (a heavy pile's segmentation, the other sensor's crop): on a full grate the
    frames reached the service 20-25 ms after their trigger against 9-11 ms on a light
    one, the largest part of a plan's latency. One above the frame path, a frame's
    render preempts the stages of the one before, as a camera's imaging does not wait
    for them."""
    service_priority = config.service.realtime_priority
    if not config.sim.realtime_cameras or service_priority <= 0:
        return 0
    return min(service_priority + 1, 99)


def _enter_fifo(priority: int) -> None:
    """The calling thread at SCHED_FIFO `priority` (0: left as it is); refused (no
    CAP_SYS_NICE, no RLIMIT_RTPRIO), it renders at normal priority and says so."""
    if priority <= 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.warning("simulated camera: SCHED_FIFO %d refused (%s); rendering at normal "
                    "priority", priority, exc.strerror or exc)


def _serve_sensor(world: SimWorld, name: str, pipe: Connection, buffer: SharedMemory,
                  layout: _Layout, priority: int = 0) -> None:
    _enter_fifo(priority)
    while True:
        try:
            number, pose, seq, timestamp_s, dust = pipe.recv()
        except (EOFError, OSError):
            return
        try:
            frame = world.render(name, pose, seq=seq, timestamp_s=timestamp_s, dust=dust)
            for field, view in _frame_views(buffer.buf, layout).items():
                view[...] = frame.images[field] if field in frame.images else getattr(frame,
                                                                                      field)
        except Exception as exc:
            pipe.send((number, "error", f"{type(exc).__name__}: {exc}"))
            continue
        pipe.send((number, "ok", world.version))


class _PhysicsLink:
    """The render process's end of the physics process: each change it sends is adopted
    by the world as it arrives (a listening thread), a strike answered after its change."""

    def __init__(self, world: SimWorld, pipe: Connection) -> None:
        self._world = world
        self._pipe = pipe
        self._replies: queue.Queue[tuple[str, object]] = queue.Queue()
        threading.Thread(target=self._listen, name="physics-link", daemon=True).start()

    def strike(self, point_m: np.ndarray) -> bool:
        """`SimWorld.break_rock_near` in the physics process; its change is adopted here
        before this returns. Called by the control loop only (one request at a time)."""
        try:
            self._pipe.send(point_m)
        except OSError:
            raise RuntimeError("simulated physics process ended") from None
        status, value = self._replies.get()
        if status == "error":
            raise RuntimeError(str(value))
        return bool(value)

    def _listen(self) -> None:
        while True:
            try:
                kind, payload = self._pipe.recv()
            except (EOFError, OSError):
                self._replies.put(("error", "simulated physics process ended"))
                return
            if kind == "change":
                version, order, changed, updates = payload
                current = {rock.id: rock for rock in self._world.rocks}
                try:
                    self._world.adopt(version, tuple(
                        changed[i] if i in changed else current[i] for i in order), updates)
                except Exception:  # a simulator bug: the cameras keep the last scene
                    log.exception("simulated station: change to version %d not adopted",
                                  version)
            else:
                self._replies.put(payload)


# --- the physics process --------------------------------------------------------------


def _serve_physics(config: Config, start_s: float, pipe: Connection, parent_pid: int
                   ) -> None:
    """Strikes on request, loads when due on the station's clock; every change sent to
    the render process as the rocks' order, those rocks that are new or moved, and what
    it did to the cameras' views (cast here, at this process's priority)."""
    _end_with_parent(parent_pid)
    world = SimWorld(config)
    world.start_s = start_s
    simulated = [name for name in config.sensors if is_sim_tof(config, name)]
    for name, pose in _poses(config, simulated).items():
        world.view(name, pose)  # from now on every change keeps it current
    sent = world.rocks
    sent_version, sent_views = world.views()
    os.nice(PHYSICS_NICENESS)  # once up, as the render process
    while True:
        try:
            point_m = pipe.recv() if pipe.poll(ADVANCE_PERIOD_S) else None
        except (EOFError, OSError):
            return
        reply: tuple[str, object] | None = None
        if point_m is None:
            try:
                world.advance(time.monotonic())
            except Exception:  # a simulator bug costs that load, not the station
                log.exception("simulated station: a load failed")
        else:
            try:
                reply = ("ok", world.break_rock_near(point_m))
            except Exception as exc:  # the caller's error, not the station's end
                reply = ("error", f"{type(exc).__name__}: {exc}")
        rocks = world.rocks
        try:
            if rocks is not sent:
                before = {rock.id: rock for rock in sent}
                version, views = world.views()
                updates = {name: (pose, sent_version, ViewUpdate.between(sent_views[name][1],
                                                                         view))
                           for name, (pose, view) in views.items() if name in sent_views}
                pipe.send(("change", (version, [rock.id for rock in rocks],
                                      {rock.id: rock for rock in rocks
                                       if before.get(rock.id) is not rock}, updates)))
                sent, sent_version, sent_views = rocks, version, views
            if reply is not None:
                pipe.send(("reply", reply))
        except OSError:
            return
