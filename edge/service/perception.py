"""The perception pipeline: frames cropped on arrival, frame sets through two stages.

    frames ─> crop (each sensor's acquisition thread, `FrameCrops.add`)
    frame sets ─mailbox─> perception stage (join the crops → segment)
               ─mailbox─> planning stage (plan → gate → boom link)

Each frame is moved to the world frame, cropped and, where the pipeline reads image
normals (`fusion.image_normals`), given its normals by its own sensor's acquisition
thread as it arrives (numpy, OpenCV and numba release the GIL): the two sensors' crops
run side by side, the first while the second frame is still on its way. Joining the
crops of a frame set then costs about a millisecond, so the perception stage fuses the
frame set it takes: it always starts on the newest one. (A fusion thread of its own,
ahead of segmentation, fused a set the moment segmentation took the previous one, and on
heavy scenes that set then aged a whole segmentation time in a mailbox;
docs/operations.md has the figures.) Planning is the other way round: it follows
segmentation, so a segmented set never waits for it, and while it plans one frame set
the perception stage already segments the next, on the other core. On a full pile the
two in one thread took longer than a frame period, and frame sets waited.

A stage takes the newest item waiting: one overtaken while the stage was busy
is dropped as `stale` (once per sensor in its frame set) by the mailbox. Age
alone never drops the newest data: a frame set older than `service.deadline_s`
at the perception stage's entry is dropped (stale) only when a newer one is
already waiting; else it is processed and counted in
`rockbreaker_frame_sets_late_total`. On a starved CPU every frame set can be
older than the deadline before it is even paired, and dropping them all left the
service planning nothing while it still could. Whether targets may leave from
old data is the gate's call (`planning.max_age_s`), not this one's.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from edge.config import Config
from edge.metrics import Metrics
from edge.model import Frame, FrameSet, FusedCloud, Plan, Segmentation
from edge.perception.fusion import FrameCrop, crop_frame
from edge.service.byte_budget import NewestWithin, array_bytes
from edge.service.heartbeat import Heartbeats
from edge.service.mailbox import Mailbox
from edge.service.realtime import enter_realtime
from edge.stereo.sensor import has_stereo

log = logging.getLogger(__name__)

#: heartbeat names of the stage threads (stage-hang detection, stall metrics)
PERCEPTION_STAGE = "perception"
PLANNING_STAGE = "planning"
STAGES = (PERCEPTION_STAGE, PLANNING_STAGE)
#: the longest an idle stage waits without a heartbeat
IDLE_WAIT_S = 0.25
#: a repeating perception failure is logged once per this many occurrences
LOG_EVERY = 100

T = TypeVar("T")


class Link(Protocol):
    def ready_for_plan(self, frame_set_timestamp_s: float) -> bool: ...
    def offer_plan(self, plan: Plan) -> int | None: ...


@dataclass(frozen=True, slots=True)
class Segmented:
    """A frame set between the stages: its cloud and segmentation, with the perception
    stage's clock readings (monotonic seconds) for the latency per stage."""

    frame_set: FrameSet
    cloud: FusedCloud
    segmentation: Segmentation
    started_s: float
    fused_s: float
    segmented_s: float


class Stage(threading.Thread, Generic[T]):
    """A pipeline thread: the newest item from `inbox` through `step`, heartbeat each
    way. An exception in `step` costs that item's frame set only (counted, logged by
    `on_error`). `frame_set_of`: the frame set an item is of (its age, its drops);
    `deadline_s` None: no item gives way to a newer one for age (it is the newest);
    `realtime_priority`: the thread's SCHED_FIFO priority (edge.service.realtime);
    `prepare`: run once in the thread before its first item (a failure is logged and
    left to the items), `prepared` set when it has (at once without one)."""

    def __init__(self, name: str, *, inbox: Mailbox[T], step: Callable[[T], object],
                 frame_set_of: Callable[[T], FrameSet], deadline_s: float | None,
                 on_stale: Callable[[FrameSet], None],
                 on_error: Callable[[FrameSet, Exception], None],
                 heartbeats: Heartbeats, realtime_priority: int = 0,
                 prepare: Callable[[], object] | None = None) -> None:
        super().__init__(name=name, daemon=True)
        self.stage = name
        self._inbox = inbox
        self._step = step
        self._frame_set_of = frame_set_of
        self._deadline_s = deadline_s
        self._on_stale = on_stale
        self._on_error = on_error
        self._heartbeats = heartbeats
        self._realtime_priority = realtime_priority
        self._prepare = prepare
        self.prepared = threading.Event()
        self._halt = threading.Event()
        heartbeats.register(name)

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        self._heartbeats.beat(self.stage)
        if self._prepare is not None:  # before SCHED_FIFO: nothing waits on it yet
            try:
                self._prepare()
            except Exception:
                log.exception("%s stage: preparing failed", self.stage)
        self.prepared.set()
        enter_realtime(self._realtime_priority)
        while not self._halt.is_set():
            self._heartbeats.beat(self.stage)
            item = self._inbox.take(IDLE_WAIT_S)
            if item is None or self._halt.is_set():
                continue
            item = self.newest_in_time(item, time.monotonic())
            try:
                self._step(item)
            except Exception as exc:
                # One bad frame set (degenerate cloud, planner bug) costs that set, not the loop.
                self._on_error(self._frame_set_of(item), exc)
            self._heartbeats.beat(self.stage)

    def newest_in_time(self, item: T, now_s: float) -> T:
        """`item`, or when its frame set is past the deadline at `now_s` and a newer item
        is already waiting, that newer one (the older counts as stale). One past the
        deadline with nothing newer to take stays: the newest data is never dropped for
        age."""
        if self._deadline_s is None:
            return item
        while now_s - self._frame_set_of(item).timestamp_s > self._deadline_s:
            newer = self._inbox.take(0.0)
            if newer is None:
                return item
            self._on_stale(self._frame_set_of(item))
            item = newer
        return item


class FrameCrops:
    """The newest frames' crops per sensor, made by the sensors' acquisition threads
    (`add`), taken by the fusion stage (`crop`, fusion's `Cropper`). A frame is found by
    (sensor, sequence number, timestamp); taking it discards its sensor's older crops,
    which no frame set will ask for any more (frame sets are fused in order).

    Each sensor keeps at most `KEEP` crops and, of those, as many of the newest as fit
    `[service] crop_budget_mb` (the newest always): a crop grows with the pile (0.1-0.2
    MB light, 1.1-1.5 MB heavy), so a heavy pile keeps fewer instead of holding more
    memory than the lighter piles before it (`edge.service.byte_budget`). A frame whose
    crop was forgotten is cropped again by the perception stage (`cropped_again`)."""

    #: crops kept per sensor at most: the frames queued, waiting for a partner and in a
    #: mailbox
    KEEP = 4

    def __init__(self, transforms: dict[str, np.ndarray], config: Config,
                 metrics: Metrics) -> None:
        self._transforms = transforms
        self._config = config
        self._metrics = metrics
        # decided once: a replayed recording's pair is a stereo sensor by its meta.json
        self._stereo_station = has_stereo(config)
        self._crops: dict[str, NewestWithin[tuple[tuple[int, float], FrameCrop]]] = {}
        self._lock = threading.Lock()
        #: frames the perception stage cropped itself: not cropped on arrival, or their
        #: crop forgotten before their frame set was fused (benchmarks read it)
        self.cropped_again = 0

    def add(self, frame: Frame) -> None:
        """Crop `frame` now (the acquisition thread). A frame that cannot be cropped is
        left to the perception stage, which crops it again and reports the failure."""
        transform = self._transforms.get(frame.sensor)
        if frame.xyz_m is None or transform is None:
            return
        start_s = time.monotonic()
        try:
            crop = crop_frame(frame, transform, self._config,
                              stereo_station=self._stereo_station)
        except Exception as exc:
            log.debug("%s: frame %d not cropped on arrival: %s", frame.sensor, frame.seq, exc)
            return
        self._metrics.latency.labels("crop").observe(time.monotonic() - start_s)
        with self._lock:
            kept = self._crops.get(frame.sensor)
            if kept is None:
                kept = self._crops[frame.sensor] = NewestWithin(
                    self._config.service.crop_budget_mb * 1e6, self.KEEP,
                    size_of=lambda made: array_bytes(made[1]))
            kept.add(((frame.seq, frame.timestamp_s), crop))

    def crop(self, frame: Frame, transform: np.ndarray, config: Config) -> FrameCrop:
        """The crop `add` made of `frame`, or one made now."""
        key = (frame.seq, frame.timestamp_s)
        with self._lock:
            kept = self._crops.get(frame.sensor)
            for at, (made_for, crop) in enumerate(kept or ()):
                if made_for == key:
                    kept.drop_oldest(at + 1)
                    return crop
            self.cropped_again += 1
        return crop_frame(frame, transform, config, stereo_station=self._stereo_station)


class PerceptionWorker:
    """The stages, wired: frame sets in through `inbox`, gated plans out to the link.
    `prepare_perception`: run once in the perception stage's thread before its first
    frame set (the service's: the segmenter on the worst case, `edge.warm_up`, so that
    thread's heap grows at start, not with the heaviest pile), `prepare_planning` once
    in the planning stage's thread before its first (the service's: the worst plan,
    `edge.warm_up.plan_worst_case`, so that thread's heap grows at start, not with the
    plan of the most targets); `prepared` is set after both."""

    def __init__(self, *, config: Config, transforms: dict[str, np.ndarray], segmenter: Any,
                 gate: Any, link: Link, metrics: Metrics, heartbeats: Heartbeats,
                 targets_allowed: Callable[[], bool],
                 on_processed: Callable[[FrameSet, Plan], None],
                 prepare_perception: Callable[[], object] | None = None,
                 prepare_planning: Callable[[], object] | None = None) -> None:
        from edge.perception.fusion import fuse
        from edge.planning import make_plan
        from edge.planning.staying import StayWatch

        #: where the acquisition threads hand their frames to be cropped on arrival
        self.crops = FrameCrops(transforms, config, metrics)
        self._fuse = functools.partial(fuse, crop=self.crops.crop)
        #: near-mesh rocks that stay on the bars become targets (docs/planning.md)
        self._stays = StayWatch(config.planning)
        self._make_plan = functools.partial(make_plan, stays=self._stays)
        self._config = config
        self._transforms = transforms
        self.segmenter = segmenter
        self._gate = gate
        self._link = link
        self._metrics = metrics
        self._targets_allowed = targets_allowed
        self._on_processed = on_processed
        self.last_cloud: FusedCloud | None = None
        self._failures: dict[str, int] = {}
        self._failures_lock = threading.Lock()
        self._nothing_to_break_sent = False
        #: where the synchroniser puts frame sets
        self.inbox: Mailbox[FrameSet] = Mailbox(self.drop_stale)
        self._segmented: Mailbox[Segmented] = Mailbox(
            lambda item: self.drop_stale(item.frame_set))
        self.threads: tuple[Stage[Any], ...] = (
            Stage(PERCEPTION_STAGE, inbox=self.inbox, step=self._segment_into_mailbox,
                  frame_set_of=lambda frame_set: frame_set,
                  deadline_s=config.service.deadline_s, on_stale=self.drop_stale,
                  on_error=self._failed, heartbeats=heartbeats,
                  realtime_priority=config.service.realtime_priority,
                  prepare=prepare_perception),
            Stage(PLANNING_STAGE, inbox=self._segmented, step=self.plan,
                  frame_set_of=lambda item: item.frame_set, deadline_s=None,
                  on_stale=self.drop_stale, on_error=self._failed, heartbeats=heartbeats,
                  realtime_priority=config.service.realtime_priority,
                  prepare=prepare_planning))

    def wait_prepared(self, timeout_s: float) -> bool:
        """Whether both stages' threads prepared within `timeout_s` (seconds, in all)."""
        deadline_s = time.monotonic() + timeout_s
        return all(thread.prepared.wait(max(0.0, deadline_s - time.monotonic()))
                   for thread in self.threads)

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

    def _sendable(self, timestamp_s: float) -> bool:
        """Whether targets of a frame set taken at `timestamp_s` may leave now."""
        return self._targets_allowed() and self._link.ready_for_plan(timestamp_s)

    def _should_offer(self, plan: Plan, gated: Plan, allowed: bool) -> bool:
        """Confirmed targets go out; so does an empty plan ("nothing to break") when this
        frame set saw no oversize rock at all, once, until targets are sent again.
        Unconfirmed rocks produce no plan: an empty plan would claim they are not there."""
        if not (allowed and self._targets_allowed()):
            return False
        if gated.targets:
            return True
        return not any(plan.oversize) and not self._nothing_to_break_sent

    def process(self, frame_set: FrameSet) -> Plan:
        """Both stages' work on one frame set, in this thread: its gated plan."""
        return self.plan(self.segment(frame_set))

    def segment(self, frame_set: FrameSet) -> Segmented:
        """The perception stage's work: join the frame set's crops, segment the cloud."""
        start_s = time.monotonic()
        if start_s - frame_set.timestamp_s > self._config.service.deadline_s:
            self._metrics.frame_sets_late.inc()
        cloud = self._fuse(frame_set, self._transforms, self._config)
        fused_s = time.monotonic()
        segmentation = self.segmenter.segment(cloud)
        return Segmented(frame_set, cloud, segmentation, start_s, fused_s, time.monotonic())

    def _segment_into_mailbox(self, frame_set: FrameSet) -> None:
        self._segmented.put(self.segment(frame_set))

    def plan(self, segmented: Segmented) -> Plan:
        """The planning stage's work: plan, gate and offer a segmented frame set."""
        frame_set, cloud = segmented.frame_set, segmented.cloud
        start_s = time.monotonic()
        # The boom is not ready for a plan from this frame set (busy, in view, not heard):
        # no target can leave, so the plan is made without break points. Checked again
        # after planning: readiness can only be lost meanwhile (it needs a frame set taken
        # after the boom parked), the state can change either way.
        aim = self._sendable(cloud.timestamp_s)
        plan = self._make_plan(cloud, segmented.segmentation, self._config, aim=aim)
        if self._stays.newly_stayed:
            self._metrics.rocks_stayed.inc(self._stays.newly_stayed)
        planned_s = time.monotonic()
        allowed = aim and self._sendable(plan.timestamp_s)
        gated = self._gate.update(plan, planned_s, allowed=allowed)
        if self._should_offer(plan, gated, allowed):
            plan_id = self._link.offer_plan(gated)
            if plan_id is not None:
                self._nothing_to_break_sent = not gated.targets
                self._metrics.last_plan_time.set(time.time())
        done_s = time.monotonic()
        latency = self._metrics.latency
        latency.labels("fusion").observe(segmented.fused_s - segmented.started_s)
        latency.labels("segmentation").observe(segmented.segmented_s - segmented.fused_s)
        latency.labels("planning").observe(planned_s - start_s)
        latency.labels("gate").observe(done_s - planned_s)
        latency.labels("total").observe(done_s - frame_set.timestamp_s)
        self._metrics.frame_sets_processed.inc()
        self.last_cloud = cloud  # read by on_processed (the operator's view), same thread
        self._on_processed(frame_set, gated)
        return gated
