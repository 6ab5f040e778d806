"""The perception pipeline: frames cropped on arrival, frame sets through one stage.

    frames ─> crop (each sensor's acquisition thread, `FrameCrops.add`)
    frame sets ─mailbox─> perception stage
                          (join the crops → segment → plan → gate → boom link)

Each frame is moved to the world frame, cropped and given its normals by its own
sensor's acquisition thread as it arrives (numpy, OpenCV and numba release the
GIL): the two sensors' crops run side by side, the first while the second frame
is still on its way. Joining the crops of a frame set then costs about a
millisecond, so the stage fuses the frame set it takes: it always starts on the
newest one. (A fusion thread of its own, ahead of segmentation, fused a set the
moment segmentation took the previous one, and on heavy scenes that set then
aged a whole segmentation time in a mailbox; docs/operations.md has the figures.)

The stage takes the newest frame set waiting: one overtaken while the stage was
busy is dropped as `stale` (once per sensor in it) by the mailbox. Age alone
never drops the newest data: a frame set older than `service.deadline_s` at the
stage entry is dropped (stale) only when a newer one is already waiting; else it
is processed and counted in `rockbreaker_frame_sets_late_total`. On a starved CPU
every frame set can be older than the deadline before it is even paired, and
dropping them all left the service planning nothing while it still could.
Whether targets may leave from old data is the gate's call (`planning.max_age_s`),
not this one's.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from edge.config import Config
from edge.metrics import Metrics
from edge.model import Frame, FrameSet, Plan
from edge.perception.fusion import FrameCrop, crop_frame
from edge.service.heartbeat import Heartbeats
from edge.service.mailbox import Mailbox

log = logging.getLogger(__name__)

#: heartbeat name of the stage thread (stage-hang detection, stall metrics)
PERCEPTION_STAGE = "perception"
STAGES = (PERCEPTION_STAGE,)
#: the longest an idle stage waits without a heartbeat
IDLE_WAIT_S = 0.25
#: a repeating perception failure is logged once per this many occurrences
LOG_EVERY = 100

class Link(Protocol):
    def ready_for_plan(self, frame_set_timestamp_s: float) -> bool: ...
    def offer_plan(self, plan: Plan) -> int | None: ...


class Stage(threading.Thread):
    """The pipeline thread: the newest frame set from `inbox` through `step`, heartbeat
    each way. An exception in `step` costs that frame set only (counted, logged by
    `on_error`)."""

    def __init__(self, name: str, *, inbox: Mailbox[FrameSet],
                 step: Callable[[FrameSet], object], deadline_s: float,
                 on_stale: Callable[[FrameSet], None],
                 on_error: Callable[[FrameSet, Exception], None],
                 heartbeats: Heartbeats) -> None:
        super().__init__(name=name, daemon=True)
        self.stage = name
        self._inbox = inbox
        self._step = step
        self._deadline_s = deadline_s
        self._on_stale = on_stale
        self._on_error = on_error
        self._heartbeats = heartbeats
        self._halt = threading.Event()
        heartbeats.register(name)

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        while not self._halt.is_set():
            self._heartbeats.beat(self.stage)
            frame_set = self._inbox.take(IDLE_WAIT_S)
            if frame_set is None or self._halt.is_set():
                continue
            frame_set = self.newest_in_time(frame_set, time.monotonic())
            try:
                self._step(frame_set)
            except Exception as exc:
                # One bad frame set (degenerate cloud, planner bug) costs that set, not the loop.
                self._on_error(frame_set, exc)
            self._heartbeats.beat(self.stage)

    def newest_in_time(self, frame_set: FrameSet, now_s: float) -> FrameSet:
        """`frame_set`, or when it is past the deadline at `now_s` and a newer one is
        already waiting, that newer one (the older counts as stale). One past the deadline
        with nothing newer to take stays: the newest data is never dropped for age."""
        while now_s - frame_set.timestamp_s > self._deadline_s:
            newer = self._inbox.take(0.0)
            if newer is None:
                return frame_set
            self._on_stale(frame_set)
            frame_set = newer
        return frame_set


class FrameCrops:
    """The newest frames' crops per sensor, made by the sensors' acquisition threads
    (`add`), taken by the fusion stage (`crop`, fusion's `Cropper`). A frame is found by
    (sensor, sequence number, timestamp); taking it discards its sensor's older crops,
    which no frame set will ask for any more (frame sets are fused in order)."""

    #: crops kept per sensor: the frames queued, waiting for a partner and in a mailbox
    KEEP = 4

    def __init__(self, transforms: dict[str, np.ndarray], config: Config,
                 metrics: Metrics) -> None:
        self._transforms = transforms
        self._config = config
        self._metrics = metrics
        self._crops: dict[str, list[tuple[tuple[int, float], FrameCrop]]] = {}
        self._lock = threading.Lock()

    def add(self, frame: Frame) -> None:
        """Crop `frame` now (the acquisition thread). A frame that cannot be cropped is
        left to the perception stage, which crops it again and reports the failure."""
        transform = self._transforms.get(frame.sensor)
        if frame.xyz_m is None or transform is None:
            return
        start_s = time.monotonic()
        try:
            crop = crop_frame(frame, transform, self._config)
        except Exception as exc:
            log.debug("%s: frame %d not cropped on arrival: %s", frame.sensor, frame.seq, exc)
            return
        self._metrics.latency.labels("crop").observe(time.monotonic() - start_s)
        with self._lock:
            kept = self._crops.setdefault(frame.sensor, [])
            kept.append(((frame.seq, frame.timestamp_s), crop))
            del kept[:-self.KEEP]

    def crop(self, frame: Frame, transform: np.ndarray, config: Config) -> FrameCrop:
        """The crop `add` made of `frame`, or one made now."""
        key = (frame.seq, frame.timestamp_s)
        with self._lock:
            kept = self._crops.get(frame.sensor, [])
            for at, (made_for, crop) in enumerate(kept):
                if made_for == key:
                    del kept[:at + 1]
                    return crop
        return crop_frame(frame, transform, config)


class PerceptionWorker:
    """The stage, wired: frame sets in through `inbox`, gated plans out to the link."""

    def __init__(self, *, config: Config, transforms: dict[str, np.ndarray], segmenter: Any,
                 gate: Any, link: Link, metrics: Metrics, heartbeats: Heartbeats,
                 targets_allowed: Callable[[], bool],
                 on_processed: Callable[[FrameSet, Plan], None]) -> None:
        from edge.perception.fusion import fuse
        from edge.planning import make_plan

        #: where the acquisition threads hand their frames to be cropped on arrival
        self.crops = FrameCrops(transforms, config, metrics)
        self._fuse = functools.partial(fuse, crop=self.crops.crop)
        self._make_plan = make_plan
        self._config = config
        self._transforms = transforms
        self.segmenter = segmenter
        self._gate = gate
        self._link = link
        self._metrics = metrics
        self._targets_allowed = targets_allowed
        self._on_processed = on_processed
        self._failures: dict[str, int] = {}
        self._failures_lock = threading.Lock()
        self._nothing_to_break_sent = False
        #: where the synchroniser puts frame sets
        self.inbox: Mailbox[FrameSet] = Mailbox(self.drop_stale)
        self.threads = (Stage(PERCEPTION_STAGE, inbox=self.inbox, step=self.process,
                              deadline_s=config.service.deadline_s, on_stale=self.drop_stale,
                              on_error=self._failed, heartbeats=heartbeats),)

    def start(self) -> None:
        for thread in self.threads:
            thread.start()

    def stop(self) -> None:
        for thread in self.threads:
            thread.stop()

    def drop_stale(self, frame_set: FrameSet) -> None:
        """A frame set given up for a newer one: one `stale` drop per sensor in it."""
        for sensor in frame_set.frames:
            self._metrics.drop(sensor, "stale")

    def _failed(self, frame_set: FrameSet, exc: Exception) -> None:
        """Count the lost frame set; traceback for a new kind of failure, a repeating one
        only every LOG_EVERY times, so a systematic failure at 30 fps cannot flood the
        journal."""
        self._metrics.perception_errors.inc()
        kind = type(exc).__name__  # by type: messages may carry numbers and never repeat
        with self._failures_lock:
            self._failures[kind] = count = self._failures.get(kind, 0) + 1
        if count == 1:
            log.error("perception failed on frame set %d", frame_set.id, exc_info=exc)
        elif count % LOG_EVERY == 0:
            log.error("perception failed %d times with %s, latest: %s", count, kind, exc)

    def _should_offer(self, plan: Plan, gated: Plan, allowed: bool) -> bool:
        """Confirmed targets go out; so does an empty plan ("nothing to break") when this
        frame set saw no oversize rock at all, once, until targets are sent again.
        Unconfirmed rocks produce no plan: an empty plan would claim they are not there."""
        if not (allowed and self._targets_allowed()):
            return False
        if gated.targets:
            return True
        return not plan.targets and not self._nothing_to_break_sent

    def process(self, frame_set: FrameSet) -> Plan:
        """Fuse, segment, plan, gate and offer one frame set: its gated plan."""
        start_s = time.monotonic()
        if start_s - frame_set.timestamp_s > self._config.service.deadline_s:
            self._metrics.frame_sets_late.inc()
        cloud = self._fuse(frame_set, self._transforms, self._config)
        fused_s = time.monotonic()
        segmentation = self.segmenter.segment(cloud)
        segmented_s = time.monotonic()
        plan = self._make_plan(cloud, segmentation, self._config)
        planned_s = time.monotonic()
        allowed = self._targets_allowed() and self._link.ready_for_plan(plan.timestamp_s)
        gated = self._gate.update(plan, planned_s, allowed=allowed)
        if self._should_offer(plan, gated, allowed):
            plan_id = self._link.offer_plan(gated)
            if plan_id is not None:
                self._nothing_to_break_sent = not gated.targets
                self._metrics.last_plan_time.set(time.time())
        done_s = time.monotonic()
        latency = self._metrics.latency
        latency.labels("fusion").observe(fused_s - start_s)
        latency.labels("segmentation").observe(segmented_s - fused_s)
        latency.labels("planning").observe(planned_s - segmented_s)
        latency.labels("gate").observe(done_s - planned_s)
        latency.labels("total").observe(done_s - frame_set.timestamp_s)
        self._metrics.frame_sets_processed.inc()
        self._on_processed(frame_set, gated)
        return gated
