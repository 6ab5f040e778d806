"""The perception worker's two stages: fusion of frame set N+1 overlaps segmentation of N,
each stage works on the newest item, drops are counted once per sensor, a failing stage
costs one frame set, and a hung stage is the one named by the heartbeats."""

from __future__ import annotations

import threading
import time

import numpy as np
from test_service_plans import PassGate, RecordingLink

from edge.config import load_config
from edge.metrics import Metrics
from edge.model import Frame, FrameSet, FusedCloud, Plan, Segmentation
from edge.service.heartbeat import Heartbeats
from edge.service.perception import FUSION_STAGE, SEGMENTATION_STAGE, Fused, PerceptionWorker

SENSORS = ("left", "right")
WAIT_S = 10.0  # generous: these waits end on events, the limit only catches a deadlock


def frame_set(number: int, age_s: float = 0.0) -> FrameSet:
    """A two-sensor frame set taken `age_s` ago."""
    taken_s = time.monotonic() - age_s
    return FrameSet(number, {name: Frame(name, "SIM", number, taken_s,
                                         np.zeros((1, 1, 3), np.float32))
                             for name in SENSORS})


class Script:
    """Stand-ins for fusion, segmentation and planning that record who ran on what."""

    def __init__(self) -> None:
        self.fused: list[int] = []
        self.segmented: list[int] = []
        self.fuse_hook = lambda number: None
        self.segment_hook = lambda number: None

    def fuse(self, frame_set: FrameSet, transforms, config) -> FusedCloud:
        self.fuse_hook(frame_set.id)
        self.fused.append(frame_set.id)
        return FusedCloud(frame_set.id, frame_set.timestamp_s, np.zeros((0, 3)))

    def segment(self, cloud: FusedCloud) -> Segmentation:
        self.segment_hook(cloud.frame_set_id)
        self.segmented.append(cloud.frame_set_id)
        return Segmentation(np.zeros(0, np.int32), [])

    @staticmethod
    def make_plan(cloud: FusedCloud, segmentation, config) -> Plan:
        return Plan(cloud.frame_set_id, cloud.timestamp_s, [], [], [])


def scripted_worker(metrics: Metrics, heartbeats: Heartbeats | None = None,
                    processed: list[int] | None = None) -> tuple[PerceptionWorker, Script]:
    script = Script()
    done = processed if processed is not None else []
    worker = PerceptionWorker(
        config=load_config(), transforms={}, segmenter=script, gate=PassGate(),
        link=RecordingLink(), metrics=metrics, heartbeats=heartbeats or Heartbeats(8.0),
        targets_allowed=lambda: True,
        on_processed=lambda frame_set, plan: done.append(frame_set.id))
    worker._fuse = script.fuse
    worker._make_plan = script.make_plan
    return worker, script


def stale(metrics: Metrics, sensor: str) -> float:
    return metrics.registry.get_sample_value("rockbreaker_frames_dropped_total",
                                             {"sensor": sensor, "reason": "stale"})


def wait_until(predicate, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_the_next_frame_set_is_fused_while_the_previous_one_is_segmented() -> None:
    metrics = Metrics(SENSORS)
    processed: list[int] = []
    worker, script = scripted_worker(metrics, processed=processed)
    second_fusing = threading.Event()
    overlapped = threading.Event()

    def fuse_hook(number: int) -> None:
        if number == 1:
            second_fusing.set()

    def segment_hook(number: int) -> None:
        # segmentation of set 0 only finishes once fusion of set 1 has begun: a worker that
        # ran the stages one after the other would never get there
        if number == 0 and second_fusing.wait(WAIT_S):
            overlapped.set()

    script.fuse_hook, script.segment_hook = fuse_hook, segment_hook
    worker.start()
    try:
        worker.inbox.put(frame_set(0))
        wait_until(lambda: script.fused == [0], "set 0 fused")
        worker.inbox.put(frame_set(1))
        wait_until(lambda: processed == [0, 1], "both sets through")
    finally:
        worker.stop()
    assert overlapped.is_set()
    assert stale(metrics, "left") == 0


def test_a_fused_set_overtaken_while_segmentation_is_busy_is_stale_once_per_sensor() -> None:
    metrics = Metrics(SENSORS)
    processed: list[int] = []
    worker, script = scripted_worker(metrics, processed=processed)
    release = threading.Event()
    script.segment_hook = lambda number: release.wait(WAIT_S) if number == 0 else None
    worker.start()
    try:
        worker.inbox.put(frame_set(0))
        wait_until(lambda: script.fused == [0], "set 0 fused")
        for number in (1, 2):  # both fused while set 0 is still being segmented
            worker.inbox.put(frame_set(number))
            wait_until(lambda n=number: script.fused[-1] == n, f"set {number} fused")
        release.set()
        wait_until(lambda: processed[-1:] == [2], "set 2 through")
    finally:
        worker.stop()
    assert processed == [0, 2]
    assert stale(metrics, "left") == stale(metrics, "right") == 1


def test_a_frame_set_replaced_before_fusion_is_stale_once_per_sensor() -> None:
    metrics = Metrics(SENSORS)
    worker, _ = scripted_worker(metrics)
    worker.inbox.put(frame_set(0))
    worker.inbox.put(frame_set(1))  # the workers are not started: set 0 waits, is replaced
    assert worker.inbox.take(0.0).id == 1
    assert stale(metrics, "left") == stale(metrics, "right") == 1


def test_a_failing_fusion_costs_one_frame_set_and_the_next_goes_through() -> None:
    metrics = Metrics(SENSORS)
    processed: list[int] = []
    worker, script = scripted_worker(metrics, processed=processed)

    def fuse_hook(number: int) -> None:
        if number == 0:
            raise ValueError("degenerate frame")

    script.fuse_hook = fuse_hook
    worker.start()
    try:
        worker.inbox.put(frame_set(0))
        wait_until(lambda: metrics.perception_errors._value.get() == 1, "the error counted")
        worker.inbox.put(frame_set(1))
        wait_until(lambda: processed == [1], "set 1 through")
    finally:
        worker.stop()
    assert stale(metrics, "left") == 0


def test_a_hung_fusion_stage_is_named_while_segmentation_keeps_beating() -> None:
    heartbeats = Heartbeats(hang_s=1.0)
    worker, script = scripted_worker(Metrics(SENSORS), heartbeats)
    entered, release = threading.Event(), threading.Event()

    def hang(number: int) -> None:
        entered.set()
        release.wait(WAIT_S)

    script.fuse_hook = hang
    worker.start()
    try:
        worker.inbox.put(frame_set(0))
        assert entered.wait(WAIT_S)
        time.sleep(2.0)  # twice the hang limit; the idle segmentation stage beats every 0.25 s
        hung = [result.name for result in heartbeats.hung(time.monotonic())]
    finally:
        release.set()
        worker.stop()
    assert hung == [f"stage {FUSION_STAGE}"]
    assert set(heartbeats.stages) == {FUSION_STAGE, SEGMENTATION_STAGE}


def test_a_frame_set_past_the_deadline_at_a_stage_entry_is_dropped_as_stale() -> None:
    metrics = Metrics(SENSORS)
    worker, script = scripted_worker(metrics)
    fusion, segmentation = worker.threads
    old = frame_set(0, age_s=10.0)  # far beyond service.deadline_s (0.2 s): no timing luck
    assert not fusion.in_time(old, time.monotonic())
    assert not segmentation.in_time(Fused(old, script.fuse(old, {}, None)), time.monotonic())
    assert fusion.in_time(frame_set(1), time.monotonic())
    assert stale(metrics, "left") == stale(metrics, "right") == 2
