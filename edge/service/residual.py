"""The registration residual, worked out in a worker process at idle priority.

In the service's own interpreter the residual (`calibration.check`) held the
interpreter lock in Open3D's normal estimation and neighbour search for up to
20 ms at a time, 0.2 s of CPU per computation and 0.4-0.5 s of wall time on
the busy cores, and the frame sets in flight waited for it: in a 240-s run, 19
of the 70 slowest 1 % frame-to-plan latencies came within 0.7 s of one
(docs/operations.md). In a process of its own, niced to the bottom, it takes
the processors only when perception leaves them idle and never the lock.

The worker starts on the first computation, not with the service (importing
Open3D costs it a second or two of CPU), and is replaced when it dies or
overruns: a residual that takes longer than `timeout_s` is not worth waiting
for, and the next one starts fresh.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess

import numpy as np

from calibration.check import clouds_rmse_m, sensor_clouds
from edge.model import FrameSet

log = logging.getLogger(__name__)

#: the worker's niceness: the residual is a metric, perception comes first
NICENESS = 19
#: how often a waiting caller looks at its halt event
POLL_S = 0.25
#: how long `close` waits for a request in flight to meet its killed worker
CLOSE_WAIT_S = 5.0


def _serve(requests: Connection) -> None:
    """The worker: one residual per request, until the service closes the pipe."""
    os.nice(NICENESS)
    # Ctrl-C reaches the whole process group; the service ends the worker when it stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            clouds, transforms = _receive_clouds(requests)
        except (EOFError, OSError):
            return
        try:
            reply = ("ok", clouds_rmse_m(clouds, transforms))
        except Exception as exc:  # bad data costs this residual, not the worker
            reply = ("error", f"{type(exc).__name__}: {exc}")
        requests.send(reply)


def _send_clouds(pipe: Connection, clouds: dict[str, np.ndarray],
                 transforms: dict[str, np.ndarray]) -> None:
    """The clouds' layout and poses, then each cloud's bytes straight from its frame's
    buffer: pickling them made a 7 MB copy per residual in the service, and its heap
    kept the high-water mark (RSS floor +28 MiB in 100 s at one residual every 10 s)."""
    arrays = {name: np.ascontiguousarray(xyz) for name, xyz in clouds.items()}
    pipe.send([(name, array.shape, array.dtype.str, transforms[name])
               for name, array in arrays.items()])
    for array in arrays.values():
        pipe.send_bytes(array)


def _receive_clouds(pipe: Connection) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    clouds, transforms = {}, {}
    for name, shape, dtype, transform in pipe.recv():
        clouds[name] = np.empty(shape, dtype=dtype)
        pipe.recv_bytes_into(memoryview(clouds[name]).cast("B"))
        transforms[name] = transform
    return clouds, transforms


class ResidualWorker:
    """`rmse_m` of a frame set, computed in the worker process. Called from one thread
    (the service's registration loop) at a time; `close` may come from another (the
    service's stop) while a request is in flight, and that request then ends with None."""

    def __init__(self) -> None:
        self._process: BaseProcess | None = None
        self._pipe: Connection | None = None
        # held by a request: its pipe is closed only by that request, never under it
        self._in_use = threading.RLock()

    def rmse_m(self, frame_set: FrameSet, transforms: dict[str, np.ndarray], *,
               timeout_s: float, halt: threading.Event) -> float | None:
        """`calibration.check.registration_rmse_m` of the frame set; None as it is, or
        without an answer within `timeout_s` (logged, worker replaced) or once `halt`
        is set (worker left for `close`). RuntimeError when the computation failed."""
        clouds = sensor_clouds(frame_set, transforms)
        if len(clouds) < 2 or halt.is_set():
            return None
        with self._in_use:
            return self._request(frame_set, clouds, transforms, timeout_s=timeout_s,
                                 halt=halt)

    def _request(self, frame_set: FrameSet, clouds: dict[str, np.ndarray],
                 transforms: dict[str, np.ndarray], *, timeout_s: float,
                 halt: threading.Event) -> float | None:
        pipe = self._pipe or self._start()
        try:
            # the worker waits in recv between requests: this returns once it reads
            _send_clouds(pipe, clouds, transforms)
            deadline_s = time.monotonic() + timeout_s
            while not pipe.poll(min(POLL_S, max(0.0, deadline_s - time.monotonic()))):
                if halt.is_set():
                    return None
                if time.monotonic() >= deadline_s:
                    log.warning("registration residual of frame set %d: no answer from the "
                                "worker process in %.0f s; replacing it", frame_set.id,
                                timeout_s)
                    self.close()
                    return None
            status, value = pipe.recv()
        except (EOFError, OSError):
            if not halt.is_set():
                log.warning("registration residual worker ended (exit code %s); "
                            "replacing it", self._process.exitcode if self._process else None)
            self.close()
            return None
        if status == "error":
            raise RuntimeError(f"registration residual worker: {value}")
        return value

    def _start(self) -> Connection:
        context = multiprocessing.get_context("spawn")
        self._pipe, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child,),
                                        name="registration-residual", daemon=True)
        self._process.start()
        child.close()
        return self._pipe

    def close(self) -> None:
        """End the worker process (a computation in progress is abandoned). The kill
        comes first: a request blocked in sending or waiting on the other thread then
        meets a broken pipe and lets go, and only then is the pipe closed."""
        process = self._process
        if process is None:
            return
        process.kill()
        if not self._in_use.acquire(timeout=CLOSE_WAIT_S):
            log.error("registration residual request still in flight %.0f s after its "
                      "worker was killed", CLOSE_WAIT_S)
            return
        try:
            if self._process is process and self._pipe is not None:
                self._pipe.close()
                process.join()
                self._process = self._pipe = None
        finally:
            self._in_use.release()
