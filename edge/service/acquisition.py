"""One acquisition thread per sensor: read, count, queue; reconnect when the device goes.

The queue between a sensor and the synchroniser holds only the newest frames
(1 or 2): when the consumer is behind, the oldest frame is dropped and counted
as `queue_overflow`, so latency stays bounded instead of growing with a
backlog. A sensor that disconnects, times out for `service.stall_reconnect_s`
in a row, or whose driver fails in a way it did not classify, is closed and
reopened with a capped exponential backoff; the thread never dies because of
its device. A reconnect is counted when frames flow again after a loss.

Every frame is checked before any step uses it, and refused with a reason
counted in `rockbreaker_frames_dropped_total`: `malformed` (per-pixel arrays
whose shapes disagree, a timestamp that is not a number), `repeated` (not newer
than the last frame: a frozen camera repeating one buffer and sequence
number), `future` (stamped more than `FUTURE_TOLERANCE_S` ahead of the host
clock: it would look fresh to every staleness rule downstream). A sensor that
delivers only refused frames for `stall_reconnect_s` is reopened as one that
times out. A change of resolution is accepted (logged); the per-sensor state
that depends on it (the dust monitor's per-pixel history) starts over. A
per-frame step that fails (liveness, crop, dust) costs that frame or that
score, not the thread; anything else that fails in the loop closes and
reopens the sensor. A thread that ends without a stop keeps its heartbeat
registered: the stage goes silent, the supervisor reports it hung, and the
service starts a `successor` that reopens the sensor.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable

from drivers.base import FrameIncomplete, FrameTimeout, Sensor, SensorDisconnected
from edge.config import Config
from edge.metrics import Metrics
from edge.model import Frame
from edge.service.heartbeat import Heartbeats
from edge.service.realtime import enter_realtime

log = logging.getLogger(__name__)

#: the longest a backoff wait goes without a heartbeat
BEAT_SLICE_S = 0.25
#: how often the driver's own counters (Sensor.stats()) are handed to the metrics
STATS_INTERVAL_S = 1.0
#: how far a frame's timestamp may lead the host clock (the device clock mapped to the
#: host's leads by a hair at most); more is a clock fault
FUTURE_TOLERANCE_S = 0.5
#: the per-pixel arrays that must have the range image's height and width
_PIXEL_FIELDS = ("intensity", "confidence", "truth_ids")


def frame_fault(frame: Frame) -> str | None:
    """Why `frame` cannot be used whatever came before it (None: it can)."""
    if not math.isfinite(frame.timestamp_s):
        return f"timestamp {frame.timestamp_s} is not a number"
    if frame.xyz_m is None:
        return None
    shape = getattr(frame.xyz_m, "shape", ())
    if len(shape) != 3 or shape[2] != 3:
        return f"range image of shape {shape}, not H x W x 3"
    for field in _PIXEL_FIELDS:
        array = getattr(frame, field)
        if array is not None and getattr(array, "shape", ()) != shape[:2]:
            return (f"{field} image of shape {getattr(array, 'shape', ())} for a "
                    f"{shape[0]}x{shape[1]} range image")
    return None


def backoff_s(failures: int, min_s: float, max_s: float) -> float:
    """Wait before the next reopen after `failures` failed ones: doubling, capped, so a
    camera that is gone for long costs one attempt per `max_s` instead of a busy loop."""
    return min(max_s, min_s * 2.0 ** min(failures, 30))


class LatestFrames:
    """Bounded queue of the newest frames of every sensor, with one condition to wait on.

    `put` never blocks: beyond `size` frames of one sensor the oldest is
    discarded and reported to `on_overflow`.
    """

    def __init__(self, sensors: list[str], size: int,
                 on_overflow: Callable[[str], None]) -> None:
        self._queues = {name: collections.deque[Frame]() for name in sensors}
        self._size = size
        self._on_overflow = on_overflow
        self.changed = threading.Condition()

    def put(self, frame: Frame) -> None:
        with self.changed:
            queue = self._queues[frame.sensor]
            if len(queue) >= self._size:
                queue.popleft()
                self._on_overflow(frame.sensor)
            queue.append(frame)
            self.changed.notify_all()

    def take_all(self, timeout_s: float) -> list[Frame]:
        """Every queued frame, oldest first; waits up to `timeout_s` for the first one."""
        with self.changed:
            if not any(self._queues.values()):
                self.changed.wait(timeout_s)
            frames = [frame for queue in self._queues.values() for frame in queue]
            for queue in self._queues.values():
                queue.clear()
        frames.sort(key=lambda frame: frame.timestamp_s)
        return frames


class Acquisition(threading.Thread):
    """Owns one sensor: opens it, reads it, and reconnects it with backoff."""

    def __init__(self, sensor: Sensor, config: Config, frames: LatestFrames, metrics: Metrics,
                 heartbeats: Heartbeats, stop: threading.Event,
                 on_frame: Callable[[Frame], None], *, opened: bool = False,
                 prepare: Callable[[Frame], None] | None = None,
                 after_queued: Callable[[Frame], None] | None = None) -> None:
        """`on_frame`: health bookkeeping of every frame delivered (liveness); `prepare`:
        work on the frame in this thread before it is queued for pairing (perception's
        crop); `after_queued`: work perception need not wait for (the dust scores)."""
        super().__init__(name=f"acquire-{sensor.name}", daemon=True)
        self.sensor = sensor
        self.stage = f"acquire:{sensor.name}"
        self._config = config
        self._service = config.service
        self._frames = frames
        self._metrics = metrics
        self._heartbeats = heartbeats
        self._halt = stop
        self._on_frame = on_frame
        self._prepare = prepare
        self._after_queued = after_queued
        self._open = opened
        self._lost_since: float | None = None if opened else time.monotonic()
        self._ever_delivered = False
        self._last_frame_s = time.monotonic()
        self._last_seq: int | None = None
        self._last_timestamp_s: float | None = None
        self._resolution: tuple[int, ...] | None = None
        self._stats_due_s = 0.0
        self._stats_failed = False
        #: refusals told since the last frame accepted, steps failing since they last
        #: worked: each logged once a streak
        self._told: set[str] = set()
        self._failing: set[str] = set()
        self.connected = threading.Event()
        if opened:
            self.connected.set()
        heartbeats.register(self.stage)

    def successor(self) -> Acquisition:
        """A new thread for this one's sensor, once this one has ended without a stop: it
        reopens the sensor and counts the reconnect when frames flow again."""
        thread = Acquisition(self.sensor, self._config, self._frames, self._metrics,
                             self._heartbeats, self._halt, self._on_frame,
                             prepare=self._prepare, after_queued=self._after_queued)
        thread._lost_since = self._lost_since or time.monotonic()
        thread._ever_delivered = self._ever_delivered
        return thread

    def run(self) -> None:
        enter_realtime(self._service.realtime_priority)
        failures = 0
        try:
            while not self._halt.is_set():
                self._heartbeats.beat(self.stage)
                try:
                    self._publish_stats()
                    if not self._open:
                        if self._try_open():
                            failures = 0
                        else:
                            self._wait(backoff_s(failures, self._service.reconnect_min_s,
                                                 self._service.reconnect_max_s))
                            failures += 1
                        continue
                    self._read_once()
                except Exception:  # a bug of ours here must not end acquisition
                    log.exception("%s: acquisition failed; reopening the sensor",
                                  self.sensor.name)
                    self._lost()
                    self._wait(self._service.reconnect_min_s)
        finally:
            self._close()
            self._publish_stats(force=True)
            if self._halt.is_set():
                self._heartbeats.unregister(self.stage)
            else:  # left registered: the stage goes silent and the supervisor sees it
                log.critical("%s: acquisition thread ended without a stop", self.sensor.name)

    def _publish_stats(self, force: bool = False) -> None:
        """Hand the driver's counters to the metrics from this, the sensor's own, thread."""
        now_s = time.monotonic()
        if not force and now_s < self._stats_due_s:
            return
        self._stats_due_s = now_s + STATS_INTERVAL_S
        try:
            self._metrics.driver_stats.update(self.sensor.name, dict(self.sensor.stats()))
        except Exception as exc:  # a driver bug costs its counters, not acquisition
            if not self._stats_failed:
                log.warning("%s: driver stats unavailable: %s", self.sensor.name, exc)
            self._stats_failed = True

    def _try_open(self) -> bool:
        try:
            self.sensor.open()
        except SensorDisconnected as exc:
            log.debug("%s: still unavailable: %s", self.sensor.name, exc)
            return False
        except Exception as exc:  # a driver bug must not end acquisition for good
            log.warning("%s: open failed: %s", self.sensor.name, exc)
            return False
        self._open = True
        self._last_seq = None
        self._last_frame_s = time.monotonic()
        self.connected.set()
        return True

    def _read_once(self) -> None:
        name = self.sensor.name
        try:
            frame = self.sensor.read(self._service.read_timeout_s)
        except FrameTimeout:
            self._refuse("timeout")
            return
        except FrameIncomplete:
            self._refuse("incomplete")
            return
        except SensorDisconnected as exc:
            log.warning("%s: disconnected: %s", name, exc)
            self._lost()
            return
        except Exception as exc:
            log.exception("%s: read failed, reconnecting: %s", name, exc)
            self._lost()
            return
        reason, why = self._refusal(frame)
        if reason is not None:
            self._refuse(reason, why)
            return
        if self._last_seq is not None and frame.seq > self._last_seq + 1:
            self._metrics.drop(name, "sequence_gap", frame.seq - self._last_seq - 1)
        self._last_seq, self._last_timestamp_s = frame.seq, frame.timestamp_s
        self._last_frame_s = time.monotonic()
        self._told.clear()
        if self._lost_since is not None:
            if self._ever_delivered:
                self._metrics.reconnects.labels(name).inc()
                log.info("%s: delivering again after %.1f s", name,
                         self._last_frame_s - self._lost_since)
            self._lost_since = None
        self._ever_delivered = True
        self._note_resolution(frame)
        if not self._contained("liveness", self._on_frame, frame):
            self._metrics.drop(name, "malformed")
            return
        self._metrics.frames.labels(name).inc()
        # its age on arrival (device clock mapped to the host's may lead by a hair)
        self._metrics.latency.labels("acquisition").observe(
            max(0.0, time.monotonic() - frame.timestamp_s))
        if self._prepare is not None:
            self._contained("crop", self._prepare, frame)  # perception crops it again
        self._frames.put(frame)
        if self._after_queued is not None:
            self._contained("dust", self._after_queued, frame)

    def _refusal(self, frame: Frame) -> tuple[str | None, str]:
        """The drop reason for a frame that must not be used, and why; (None, "") else."""
        fault = frame_fault(frame)
        if fault is not None:
            return "malformed", fault
        # sequence numbers may start over with a reopen, host-clock timestamps may not
        if (self._last_timestamp_s is not None and frame.timestamp_s <= self._last_timestamp_s
                or self._last_seq is not None and frame.seq <= self._last_seq):
            return "repeated", (f"frame {frame.seq} at {frame.timestamp_s:.3f} s is not newer "
                                f"than frame {self._last_seq} at {self._last_timestamp_s:.3f} s")
        ahead_s = frame.timestamp_s - time.monotonic()
        if ahead_s > FUTURE_TOLERANCE_S:
            return "future", f"frame {frame.seq} is stamped {ahead_s:.1f} s in the future"
        return None, ""

    def _refuse(self, reason: str, why: str = "") -> None:
        """Count a frame not delivered; reopen a sensor that delivered none for
        `stall_reconnect_s` (timeouts, incomplete or refused frames alike)."""
        name = self.sensor.name
        self._metrics.drop(name, reason)
        if why and reason not in self._told:
            self._told.add(reason)
            log.warning("%s: frame refused (%s): %s", name, reason, why)
        silent_s = time.monotonic() - self._last_frame_s
        if silent_s >= self._service.stall_reconnect_s:
            log.warning("%s: no frame for %.1f s, reopening", name, silent_s)
            self._lost()

    def _note_resolution(self, frame: Frame) -> None:
        resolution = None if frame.xyz_m is None else tuple(frame.xyz_m.shape[:2])
        if self._resolution is not None and resolution != self._resolution:
            log.warning("%s: resolution changed from %s to %s; per-sensor state starts over",
                        self.sensor.name, self._resolution, resolution)
        self._resolution = resolution

    def _contained(self, step: str, work: Callable[[Frame], None], frame: Frame) -> bool:
        """Run one per-frame step; a failure costs that step for this frame (told once a
        streak), not the thread."""
        try:
            work(frame)
        except Exception:
            if step not in self._failing:
                self._failing.add(step)
                log.exception("%s: %s of frame %d failed", self.sensor.name, step, frame.seq)
            return False
        self._failing.discard(step)
        return True

    def _lost(self) -> None:
        self._close()
        self.connected.clear()
        if self._lost_since is None:
            self._lost_since = time.monotonic()

    def _close(self) -> None:
        if not self._open:
            return
        self._open = False
        try:
            self.sensor.close()
        except Exception as exc:
            log.warning("%s: close failed: %s", self.sensor.name, exc)

    def _wait(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while not self._halt.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self._halt.wait(min(left, BEAT_SLICE_S))
            self._heartbeats.beat(self.stage)
