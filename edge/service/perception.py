"""The perception worker: frame set -> fusion -> segmentation -> plan -> gate -> boom link.

It always works on the newest frame set. A set that waited while perception
was busy and was overtaken by a newer one, or that is older than
`service.deadline_s` when perception gets to it, is dropped as `stale`
(counted once per sensor in it): processing old data would only produce a
plan that the gate has to refuse anyway, and it would delay the fresh one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from edge.config import Config
from edge.metrics import Metrics
from edge.model import FrameSet, Plan
from edge.service.heartbeat import Heartbeats

log = logging.getLogger(__name__)

STAGE = "perception"
#: the longest the idle worker waits without a heartbeat
IDLE_WAIT_S = 0.25
#: a repeating perception failure is logged once per this many occurrences
LOG_EVERY = 100


class Link(Protocol):
    def ready_for_plan(self, frame_set_timestamp_s: float) -> bool: ...
    def offer_plan(self, plan: Plan) -> int | None: ...


class LatestFrameSet:
    """A one-slot mailbox: a new frame set replaces the waiting one (counted stale)."""

    def __init__(self, on_replaced: Callable[[FrameSet], None]) -> None:
        self._slot: FrameSet | None = None
        self._on_replaced = on_replaced
        self._ready = threading.Condition()

    def put(self, frame_set: FrameSet) -> None:
        with self._ready:
            if self._slot is not None:
                self._on_replaced(self._slot)
            self._slot = frame_set
            self._ready.notify()

    def take(self, timeout_s: float) -> FrameSet | None:
        with self._ready:
            if self._slot is None:
                self._ready.wait(timeout_s)
            frame_set, self._slot = self._slot, None
            return frame_set


class PerceptionWorker(threading.Thread):
    """Runs the pipeline on the newest frame set and offers gated plans to the boom link."""

    def __init__(self, *, config: Config, transforms: dict[str, np.ndarray], segmenter: Any,
                 gate: Any, link: Link, metrics: Metrics, heartbeats: Heartbeats,
                 mailbox: LatestFrameSet, targets_allowed: Callable[[], bool],
                 on_processed: Callable[[FrameSet, Plan], None]) -> None:
        super().__init__(name="perception", daemon=True)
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
        self._heartbeats = heartbeats
        self._mailbox = mailbox
        self._targets_allowed = targets_allowed
        self._on_processed = on_processed
        self._halt = threading.Event()
        self._failures: dict[str, int] = {}
        self._nothing_to_break_sent = False
        heartbeats.register(STAGE)

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        while not self._halt.is_set():
            self._heartbeats.beat(STAGE)
            frame_set = self._mailbox.take(IDLE_WAIT_S)
            if frame_set is None or self._halt.is_set():
                continue
            try:
                self.process(frame_set)
            except Exception as exc:
                # One bad frame set (degenerate cloud, planner bug) costs that set, not the loop.
                self._metrics.perception_errors.inc()
                self._log_failure(frame_set, exc)
            self._heartbeats.beat(STAGE)

    def _log_failure(self, frame_set: FrameSet, exc: Exception) -> None:
        """Traceback for a new kind of failure; a repeating one only every LOG_EVERY times,
        so a systematic failure at 30 fps cannot flood the journal."""
        kind = type(exc).__name__  # by type: messages may carry numbers and never repeat
        self._failures[kind] = self._failures.get(kind, 0) + 1
        count = self._failures[kind]
        if count == 1:
            log.exception("perception failed on frame set %d", frame_set.id)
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

    def process(self, frame_set: FrameSet) -> Plan | None:
        """Run one frame set through the pipeline; None when it was dropped as stale."""
        start_s = time.monotonic()
        if start_s - frame_set.timestamp_s > self._config.service.deadline_s:
            for sensor in frame_set.frames:
                self._metrics.drop(sensor, "stale")
            return None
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
