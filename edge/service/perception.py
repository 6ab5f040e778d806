"""The perception pipeline: two stage threads, so that the two cores overlap work.

    frame sets ─mailbox─> fusion stage ─mailbox─> segmentation stage
                          (fuse)                  (segment → plan → gate → boom link)

Frame set N+1 is fused while N is segmented (numpy, cv2 and the numba kernels
release the GIL in their big loops), but not N+2: fusion takes its next frame
set only once segmentation has taken the last one, so it never fuses a set
that would be overtaken unread. Each stage takes the newest item waiting for
it: one overtaken while the stage was busy is dropped as `stale` (once per
sensor in it) by the mailbox. Age alone never drops the newest data: a frame
set older than `service.deadline_s` at a stage entry is dropped (stale) only
when a newer one is already waiting for that stage; else it is processed and
counted in `rockbreaker_frame_sets_late_total`. On a starved CPU every frame
set can be older than the deadline before it is even paired (each GIL hand-over
of the acquisition and sync threads waits for the scheduler; docs/operations.md
has the measurements), and dropping them all left the service planning nothing
while it still could. Whether targets may leave from old data is the gate's
call (`planning.max_age_s`), not this one's.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from edge.config import Config
from edge.metrics import Metrics
from edge.model import FrameSet, FusedCloud, Plan
from edge.service.heartbeat import Heartbeats
from edge.service.mailbox import Mailbox

log = logging.getLogger(__name__)

#: heartbeat names of the two stage threads (stage-hang detection, stall metrics)
FUSION_STAGE = "perception:fusion"
SEGMENTATION_STAGE = "perception:segmentation"
STAGES = (FUSION_STAGE, SEGMENTATION_STAGE)
#: the longest an idle stage waits without a heartbeat
IDLE_WAIT_S = 0.25
#: a repeating perception failure is logged once per this many occurrences
LOG_EVERY = 100

T = TypeVar("T")


class Link(Protocol):
    def ready_for_plan(self, frame_set_timestamp_s: float) -> bool: ...
    def offer_plan(self, plan: Plan) -> int | None: ...


@dataclass(frozen=True, slots=True)
class Fused:
    """What the fusion stage hands on: the frame set and its world-frame cloud."""

    frame_set: FrameSet
    cloud: FusedCloud


class Stage(threading.Thread, Generic[T]):
    """One pipeline thread: the newest item from `inbox`, through `step`, heartbeat each way.

    With `outlet`, the stage takes its next item only once the outlet is empty: work
    that would be replaced unread costs the CPU the next stage needs, and the item
    taken later is the fresher one. An exception in `step` costs that item only
    (counted, logged by `on_error`).
    """

    def __init__(self, name: str, *, inbox: Mailbox[T], step: Callable[[T], None],
                 frame_set_of: Callable[[T], FrameSet], deadline_s: float,
                 on_stale: Callable[[FrameSet], None],
                 on_error: Callable[[FrameSet, Exception], None],
                 heartbeats: Heartbeats, outlet: Mailbox[Any] | None = None) -> None:
        super().__init__(name=name, daemon=True)
        self.stage = name
        self._inbox = inbox
        self._step = step
        self._frame_set_of = frame_set_of
        self._deadline_s = deadline_s
        self._on_stale = on_stale
        self._on_error = on_error
        self._heartbeats = heartbeats
        self._outlet = outlet
        self._halt = threading.Event()
        heartbeats.register(name)

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        while not self._halt.is_set():
            self._heartbeats.beat(self.stage)
            if self._outlet is not None and not self._outlet.wait_empty(IDLE_WAIT_S):
                continue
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
        """`item`, or when it is past the deadline at `now_s` and a newer one is already
        waiting, that newer one (the older counts as stale). An item past the deadline
        with nothing newer to take stays: the newest data is never dropped for age."""
        while now_s - self._frame_set_of(item).timestamp_s > self._deadline_s:
            newer = self._inbox.take(0.0)
            if newer is None:
                return item
            self._on_stale(self._frame_set_of(item))
            item = newer
        return item


class PerceptionWorker:
    """The two stages, wired: frame sets in through `inbox`, gated plans out to the link."""

    def __init__(self, *, config: Config, transforms: dict[str, np.ndarray], segmenter: Any,
                 gate: Any, link: Link, metrics: Metrics, heartbeats: Heartbeats,
                 targets_allowed: Callable[[], bool],
                 on_processed: Callable[[FrameSet, Plan], None]) -> None:
        from edge.perception.fusion import fuse
        from edge.planning import make_plan

        self._fuse = fuse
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
        self._fused: Mailbox[Fused] = Mailbox(lambda fused: self.drop_stale(fused.frame_set))
        deadline_s = config.service.deadline_s
        self.threads: tuple[Stage[FrameSet], Stage[Fused]] = (
            Stage(FUSION_STAGE, inbox=self.inbox, step=lambda frame_set: self._fused.put(
                      self.fuse(frame_set)),
                  frame_set_of=lambda frame_set: frame_set, deadline_s=deadline_s,
                  on_stale=self.drop_stale, on_error=self._failed, heartbeats=heartbeats,
                  outlet=self._fused),
            Stage(SEGMENTATION_STAGE, inbox=self._fused, step=self.plan,
                  frame_set_of=lambda fused: fused.frame_set, deadline_s=deadline_s,
                  on_stale=self.drop_stale, on_error=self._failed, heartbeats=heartbeats),
        )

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
        """Both stages on one frame set in the caller's thread: its gated plan."""
        return self.plan(self.fuse(frame_set))

    def fuse(self, frame_set: FrameSet) -> Fused:
        """The fusion stage's work on one frame set."""
        start_s = time.monotonic()
        cloud = self._fuse(frame_set, self._transforms, self._config)
        self._metrics.latency.labels("fusion").observe(time.monotonic() - start_s)
        return Fused(frame_set, cloud)

    def plan(self, fused: Fused) -> Plan:
        """The segmentation stage's work: segment, plan, gate, offer; the gated plan."""
        frame_set = fused.frame_set
        start_s = time.monotonic()
        if start_s - frame_set.timestamp_s > self._config.service.deadline_s:
            self._metrics.frame_sets_late.inc()
        segmentation = self.segmenter.segment(fused.cloud)
        segmented_s = time.monotonic()
        plan = self._make_plan(fused.cloud, segmentation, self._config)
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
        latency.labels("segmentation").observe(segmented_s - start_s)
        latency.labels("planning").observe(planned_s - segmented_s)
        latency.labels("gate").observe(done_s - planned_s)
        latency.labels("total").observe(done_s - frame_set.timestamp_s)
        self._metrics.frame_sets_processed.inc()
        self._on_processed(frame_set, gated)
        return gated
