"""Which plans the perception worker offers the boom link: confirmed targets, and one
"nothing to break" plan when the grate holds no oversize rock."""

from __future__ import annotations

import logging
import time

import numpy as np
from service_support import PassGate, RecordingLink

from edge.config import load_config
from edge.metrics import Metrics
from edge.model import Frame, FrameSet, FusedCloud, Plan, Rock, Segmentation, Target
from edge.service.heartbeat import Heartbeats
from edge.service.perception import PerceptionWorker


class HoldGate:
    """Confirms nothing yet, as the real gate does for a rock seen only once."""

    def update(self, plan: Plan, now_s: float, *, allowed: bool) -> Plan:
        return Plan(plan.frame_set_id, plan.timestamp_s, plan.rocks, plan.oversize, [])


def scripted_plans(worker: PerceptionWorker, plans: list[Plan]) -> None:
    """Replace fusion, segmentation and planning by a script of plans, one per frame set."""
    cloud = FusedCloud(0, 0.0, np.zeros((0, 3)))
    worker._fuse = lambda frame_set, transforms, config: cloud
    worker.segmenter = type("S", (), {"segment": lambda self, c: Segmentation(
        np.zeros(0, np.int32), [])})()
    queue = list(plans)
    worker._make_plan = lambda cloud, segmentation, config, aim=True: queue.pop(0)


def make_worker(gate: object, link: RecordingLink, allowed: bool = True) -> PerceptionWorker:
    config = load_config()
    return PerceptionWorker(
        config=config, transforms={}, segmenter=None, gate=gate, link=link,
        metrics=Metrics(["left"]), heartbeats=Heartbeats(8.0), targets_allowed=lambda: allowed,
        on_processed=lambda frame_set, plan: None)


def frame_set(number: int) -> FrameSet:
    frame = Frame("left", "SIM", number, time.monotonic(), np.zeros((1, 1, 3), np.float32))
    return FrameSet(number, {"left": frame})


def plan_with(targets: int) -> Plan:
    rocks = [Rock(i, np.zeros(3), np.ones(3), 10, np.arange(10)) for i in range(targets)]
    return Plan(0, time.monotonic(), rocks, [True] * targets,
                [Target(i, np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0, i)
                 for i in range(targets)])


def test_an_empty_grate_sends_one_nothing_to_break_plan_until_targets_come_back() -> None:
    link = RecordingLink()
    worker = make_worker(PassGate(), link)
    scripted_plans(worker, [plan_with(0), plan_with(0), plan_with(2), plan_with(0)])
    for number in range(4):
        worker.process(frame_set(number))
    assert [len(plan.targets) for plan in link.offered] == [0, 2, 0]


def test_unconfirmed_rocks_send_no_plan_at_all() -> None:
    link = RecordingLink()
    worker = make_worker(HoldGate(), link)
    scripted_plans(worker, [plan_with(1), plan_with(1)])
    worker.process(frame_set(0))
    worker.process(frame_set(1))
    assert link.offered == []


def test_nothing_is_offered_while_targets_are_not_allowed() -> None:
    link = RecordingLink()
    worker = make_worker(PassGate(), link, allowed=False)
    scripted_plans(worker, [plan_with(0), plan_with(2)])
    worker.process(frame_set(0))
    worker.process(frame_set(1))
    assert link.offered == []


class BusyBoomLink(RecordingLink):
    """A boom that takes plans only while `ready` (parked, out of view)."""

    def __init__(self) -> None:
        super().__init__()
        self.ready = False

    def ready_for_plan(self, frame_set_timestamp_s: float) -> bool:
        return self.ready


def test_frame_sets_the_boom_cannot_take_are_planned_without_break_points() -> None:
    link = BusyBoomLink()
    worker = make_worker(PassGate(), link)
    aims: list[bool] = []

    def recording_plan(cloud, segmentation, config, aim=True):
        aims.append(aim)
        return plan_with(2) if aim else Plan(0, time.monotonic(), [], [], [], aimed=False)

    scripted_plans(worker, [])
    worker._make_plan = recording_plan
    for number, ready in enumerate((False, True, False)):
        link.ready = ready
        worker.process(frame_set(number))
    assert aims == [False, True, False]
    assert [len(plan.targets) for plan in link.offered] == [2]


def test_a_sensor_rate_hovering_at_the_limit_logs_one_warning_not_a_flood(caplog) -> None:
    from edge.service.app import RATE_WINDOW_S, SensorHealth

    caplog.set_level(logging.INFO, logger="edge.service.app")
    health = SensorHealth("left", load_config(), np.eye(4), Metrics(["left"]))
    now_s = 100.0
    health.first_frame_s = now_s
    for rate_hz in (23.0, 24.4, 23.0, 24.4, 23.0, 29.0):  # limit 24 Hz, recovery at 27 Hz
        for tick in range(int(rate_hz * RATE_WINDOW_S)):
            health.rate.tick(now_s + tick / rate_hz)
        now_s += RATE_WINDOW_S
        health.check_rate(now_s)
    messages = [record.getMessage() for record in caplog.records]
    assert len(messages) == 2
    assert "below 30 Hz" in messages[0]
    assert "below" not in messages[1]


def test_the_rate_window_filling_at_start_up_is_not_reported_as_a_slow_sensor(caplog) -> None:
    from edge.service.app import SensorHealth

    health = SensorHealth("left", load_config(), np.eye(4), Metrics(["left"]))
    health.first_frame_s = 100.0
    for tick in range(30):  # one second of frames at 30 Hz in a 5 s window reads 6 Hz
        health.rate.tick(100.0 + tick / 30)
    health.check_rate(101.0)
    assert caplog.records == []
