"""BoomLink on python-can's virtual bus against a scripted controller, in real time: the
parts wired (status, plan pages, acknowledgement, the ready rules, timeouts, CAN errors).
The parts' timing rules are pinned on fake time in test_boomlink_bus/receiver/plans."""

from __future__ import annotations

import dataclasses
import errno
import threading
import time

import can
import numpy as np
import pytest
from boomlink_support import ScriptedController, Tap, make_config, make_plan, wait_for

from edge.boomlink import BoomLink, codec
from edge.config import ConfigError
from edge.metrics import Metrics
from edge.model import ServiceState
from edge.service.heartbeat import Heartbeats
from edge.service.notify import Notifier
from edge.service.supervisor import Facts, Supervisor


@pytest.fixture
def rig():
    """A started link (two sensors) with a scripted controller and a listener on its bus."""
    config = make_config({"controller_timeout_s": 0.3})
    controller = ScriptedController(config)
    tap = Tap(config)
    link = BoomLink(config, ["left", "right"])
    link.start()
    link.set_status(ServiceState.OK, {"left": True, "right": False}, False)
    yield config, link, controller, tap
    link.stop()
    controller.close()
    tap.close()


def _heard(link: BoomLink, controller: ScriptedController) -> None:
    assert wait_for(lambda: link.stats()["controller_alive"], tick=controller.send)


def test_status_goes_out_with_consecutive_counters_and_the_services_state(rig):
    config, link, controller, tap = rig
    tap.take(codec.STATUS)
    assert wait_for(lambda: link.stats()["frames_sent"][codec.STATUS] >= 5)
    before = link.stats()["frames_sent"][codec.STATUS]
    assert wait_for(lambda: link.stats()["frames_sent"][codec.STATUS] >= before + 5)
    frames = tap.take(codec.STATUS)
    counters = [counter for counter, _ in frames]
    assert len(counters) >= 5
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:], strict=False))
    _, values = frames[-1]
    assert values["State"] == ServiceState.OK
    assert (values["Sensor1Up"], values["Sensor2Up"], values["SensorCount"]) == (1, 0, 2)
    assert values["ControllerSilent"] == 1


def test_no_plan_goes_out_before_the_controller_is_heard(rig):
    _, link, _, _ = rig
    assert link.offer_plan(make_plan([(0.1, 0.2, 0.3)])) is None
    assert link.stats()["plans_refused"]["not_ready"] == 1


def test_plan_is_repeated_until_acknowledged_then_stops(rig):
    config, link, controller, tap = rig
    _heard(link, controller)
    plan_id = link.offer_plan(make_plan([(0.5, -0.25, 0.3), (1.0, 1.0, 0.2)]))
    assert plan_id == 1
    assert wait_for(lambda: link.stats()["frames_sent"][codec.TARGET] >= 16, tick=controller.send)
    pages = tap.take(codec.TARGET)
    assert {(v["Index"], v["Page"]) for _, v in pages} == {(i, p) for i in (0, 1) for p in range(4)}
    assert all(v["PlanId"] == plan_id for _, v in pages)
    x = [v["X"] for _, v in pages if v["Page"] == 1 and v["Index"] == 0]
    assert x[0] == pytest.approx(0.5)
    controller.accepted_plan_id = plan_id
    assert wait_for(lambda: link.stats()["plan_acked"], tick=controller.send)
    sent = link.stats()["frames_sent"][codec.TARGET]
    for _ in range(4):
        controller.send()
        time.sleep(0.05)
    assert link.stats()["frames_sent"][codec.TARGET] == sent
    assert link.stats()["plans_acked"] == 1
    status = tap.take(codec.STATUS)
    assert status[-1][1]["PlanId"] == plan_id and status[-1][1]["TargetCount"] == 2


def test_a_newer_plan_replaces_the_old_as_a_whole_and_an_old_ack_does_not_count(rig):
    config, link, controller, tap = rig
    _heard(link, controller)
    first = link.offer_plan(make_plan([(0.1, 0.1, 0.1), (0.2, 0.2, 0.2)]))
    second = link.offer_plan(make_plan([(0.9, 0.9, 0.9)], frame_set_id=2))
    assert (first, second) == (1, 2)
    controller.accepted_plan_id = first
    assert wait_for(lambda: link.stats()["frames_sent"][codec.TARGET] >= 8, tick=controller.send)
    time.sleep(0.15)
    pages = tap.take(codec.TARGET)
    assert not link.stats()["plan_acked"]
    later = [v for _, v in pages][-4:]
    assert all(v["PlanId"] == second for v in later)
    assert {v["Index"] for v in later} == {0}


def test_an_unchanged_unacknowledged_plan_keeps_its_id(rig):
    _, link, controller, _ = rig
    _heard(link, controller)
    first = link.offer_plan(make_plan([(0.3, 0.3, 0.3)]))
    again = link.offer_plan(make_plan([(0.3002, 0.3, 0.3)], frame_set_id=2))  # same on the wire
    moved = link.offer_plan(make_plan([(0.31, 0.3, 0.3)], frame_set_id=3))
    assert first == again == 1
    assert moved == 2
    assert link.stats()["plans_sent"] == 2


def test_an_empty_plan_is_sent_as_one_count_zero_page(rig):
    config, link, controller, tap = rig
    _heard(link, controller)
    plan_id = link.offer_plan(make_plan([]))
    assert plan_id is not None
    assert wait_for(lambda: link.stats()["frames_sent"][codec.TARGET] >= 1, tick=controller.send)
    pages = tap.take(codec.TARGET)
    assert pages[0][1]["Count"] == 0 and pages[0][1]["Page"] == 0


def test_no_plan_while_the_boom_moves_and_a_fresh_frame_set_after_it_parks(rig):
    _, link, controller, _ = rig
    _heard(link, controller)
    before_move = time.monotonic()
    assert link.ready_for_plan(before_move)
    controller.state, controller.in_view = codec.BoomState.MOVING, True
    assert wait_for(lambda: not link.ready_for_plan(time.monotonic()), tick=controller.send)
    assert link.offer_plan(make_plan([(0.1, 0.1, 0.1)])) is None
    controller.in_view = False
    controller.state = codec.BoomState.PARKED
    assert wait_for(lambda: link.stats()["boom_state"] == "PARKED", tick=controller.send)
    assert not link.ready_for_plan(before_move)
    assert link.offer_plan(make_plan([(0.1, 0.1, 0.1)], timestamp_s=before_move)) is None
    assert link.ready_for_plan(time.monotonic())


def test_in_view_alone_blocks_plans(rig):
    _, link, controller, _ = rig
    _heard(link, controller)
    controller.in_view = True
    assert wait_for(lambda: link.stats()["boom_in_view"], tick=controller.send)
    assert not link.ready_for_plan(time.monotonic())


def test_a_service_that_cannot_see_sends_no_plan_and_withdraws_the_unacknowledged_one(rig):
    config, link, controller, tap = rig
    _heard(link, controller)
    assert link.offer_plan(make_plan([(0.1, 0.1, 0.1)])) == 1
    link.set_status(ServiceState.BLIND, {"left": True, "right": True}, True)
    assert link.offer_plan(make_plan([(0.2, 0.1, 0.1)])) is None
    assert link.stats()["plans_refused"]["state"] == 1
    assert wait_for(lambda: link.stats()["plan_id"] == 0, tick=controller.send)
    tap.take(codec.TARGET)
    time.sleep(0.25)
    assert tap.take(codec.TARGET) == []
    status = tap.take(codec.STATUS)
    assert status[-1][1]["State"] == ServiceState.BLIND and status[-1][1]["Dust"] == 1
    assert status[-1][1]["PlanId"] == 0


def test_a_plan_stops_between_pages_once_it_is_no_longer_admissible(rig, monkeypatch):
    """Admission is judged before every page: a service that stops seeing while a plan's
    pages are going out (its transmit thread descheduled, say) sends none of the rest."""
    _, link, controller, _ = rig
    _heard(link, controller)
    send = link._bus.send

    def send_then_go_blind(msg: can.Message) -> bool:
        sent = send(msg)
        if msg.arbitration_id == link._target_id:
            link.set_status(ServiceState.BLIND, {"left": True, "right": False}, True)
        return sent

    monkeypatch.setattr(link._bus, "send", send_then_go_blind)
    assert link.offer_plan(make_plan([(0.5, -0.25, 0.3), (1.0, 1.0, 0.2), (1.5, 0.5, 0.4)]))
    assert wait_for(lambda: link.stats()["frames_sent"][codec.TARGET] >= 1)
    time.sleep(0.3)  # several ticks: the withdrawn plan is not sent again either
    assert link.stats()["frames_sent"][codec.TARGET] == 1


def test_controller_silence_times_out_and_blocks_plans(rig):
    config, link, controller, tap = rig
    _heard(link, controller)
    assert link.ready_for_plan(time.monotonic())
    assert wait_for(lambda: link.stats()["controller_timeouts"] == 1)
    assert not link.stats()["controller_alive"]
    assert not link.ready_for_plan(time.monotonic())
    tap.take(codec.STATUS)
    heard: list[tuple[int, dict[str, float]]] = []
    assert wait_for(lambda: bool(heard.extend(tap.take(codec.STATUS)) or heard))
    assert heard[-1][1]["ControllerSilent"] == 1


def test_target_coordinates_leave_in_the_boom_frame_when_configured():
    world_to_boom = [[0.0, -1.0, 0.0, 2.0], [1.0, 0.0, 0.0, -1.0], [0.0, 0.0, 1.0, 0.5],
                     [0.0, 0.0, 0.0, 1.0]]
    config = make_config({"target_frame": "boom", "boom_transform": world_to_boom})
    controller = ScriptedController(config)
    tap = Tap(config)
    link = BoomLink(config, ["left"])
    link.start()
    try:
        link.set_status(ServiceState.OK, {"left": True}, False)
        _heard(link, controller)
        assert link.offer_plan(make_plan([(0.5, 0.25, 0.1)])) is not None
        assert wait_for(lambda: link.stats()["frames_sent"][codec.TARGET] >= 4,
                        tick=controller.send)
        merged: dict[str, float] = {}
        for _, values in tap.take(codec.TARGET)[:4]:
            merged.update(values)
        expected = np.array(world_to_boom) @ np.array([0.5, 0.25, 0.1, 1.0])
        assert (merged["X"], merged["Y"], merged["Z"]) == pytest.approx(tuple(expected[:3]))
        assert merged["TargetFrame"] == 1
    finally:
        link.stop()
        controller.close()
        tap.close()


def test_unencodable_plan_is_refused_as_range(rig):
    _, link, controller, _ = rig
    _heard(link, controller)
    assert link.offer_plan(make_plan([(40.0, 0.0, 0.0)])) is None
    assert link.offer_plan(make_plan([(float("nan"), 0.0, 0.0)])) is None
    assert link.stats()["plans_refused"]["range"] == 2


def test_stop_sends_stopping_and_closes_the_bus():
    config = make_config()
    tap = Tap(config)
    link = BoomLink(config, ["left"])
    link.start()
    link.stop()
    frames = tap.take(codec.STATUS)
    tap.close()
    assert frames[-1][1]["State"] == ServiceState.STOPPING
    assert not any(t.name.startswith("boomlink") for t in threading.enumerate())


class FlakyBus(can.BusABC):
    """A virtual bus whose sends fail like a full socketcan tx queue while `failing` is set."""

    def __init__(self, channel: str) -> None:
        self._inner = can.Bus(interface="virtual", channel=channel)
        self.failing = threading.Event()
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.failing.is_set():
            raise can.CanOperationError("Failed to transmit: No buffer space available",
                                        errno.ENOBUFS)
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        return self._inner.recv(timeout), False

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


def test_send_errors_back_off_raise_link_fault_and_recover_without_losing_the_threads():
    config = make_config({"fault_after_s": 0.2, "retry_max_s": 0.05, "reopen_after": 1000})
    bus = FlakyBus(config.can.channel)
    tap = Tap(config)
    link = BoomLink(config, ["left"], bus_factory=lambda: bus)
    link.start()
    try:
        assert wait_for(lambda: link.stats()["frames_sent"][codec.STATUS] >= 2)
        bus.failing.set()
        assert wait_for(lambda: link.stats()["link_fault"])
        assert link.stats()["can_errors"]["queue_full"] >= 1
        tap.take(codec.STATUS)
        bus.failing.clear()
        assert wait_for(lambda: not link.stats()["link_fault"])
        tap.take(codec.STATUS)
        time.sleep(0.3)
        counters = [c for c, _ in tap.take(codec.STATUS)]
        assert counters and all((b - a) % 16 == 1
                                for a, b in zip(counters, counters[1:], strict=False))
        assert all(t.is_alive() for t in threading.enumerate() if t.name.startswith("boomlink"))
    finally:
        link.stop()
        tap.close()


def test_a_bus_that_cannot_be_opened_is_retried_until_it_can():
    config = make_config({"retry_max_s": 0.05})
    attempts = []

    def factory() -> can.BusABC:
        attempts.append(1)
        if len(attempts) < 3:
            raise can.CanInterfaceNotImplementedError("interface not found")
        return can.Bus(interface="virtual", channel=config.can.channel)

    tap = Tap(config)
    link = BoomLink(config, ["left"], bus_factory=factory)
    link.start()
    try:
        assert wait_for(lambda: link.stats()["frames_sent"][codec.STATUS] >= 1)
        assert link.stats()["can_errors"]["open"] == 2
        assert tap.take(codec.STATUS)
    finally:
        link.stop()
        tap.close()


def test_an_unacknowledged_plan_is_withdrawn_after_plan_hold_s():
    config = make_config({"plan_hold_s": 0.3})
    controller = ScriptedController(config)
    link = BoomLink(config, ["left"])
    link.start()
    try:
        link.set_status(ServiceState.OK, {"left": True}, False)
        _heard(link, controller)
        assert link.offer_plan(make_plan([(0.1, 0.2, 0.3)])) == 1
        assert wait_for(lambda: link.stats()["plan_id"] == 0, tick=controller.send)
        assert link.stats()["plans_withdrawn"] == 1
    finally:
        link.stop()
        controller.close()


def test_an_unknown_can_interface_is_a_config_error_naming_the_key():
    with pytest.raises(ConfigError, match=r"config key can.interface: .*'sockettcan'"):
        BoomLink(make_config({"interface": "sockettcan"}), ["left"])


def test_difficulty_beyond_the_wire_range_saturates_instead_of_refusing_the_plan(rig):
    config, link, controller, tap = rig
    _heard(link, controller)
    plan = make_plan([(0.1, 0.1, 0.1)])
    plan.targets[0] = dataclasses.replace(plan.targets[0], difficulty=1e6)
    assert link.offer_plan(plan) is not None
    assert wait_for(lambda: link.stats()["frames_sent"][codec.TARGET] >= 4, tick=controller.send)
    header = next(v for _, v in tap.take(codec.TARGET) if v["Page"] == 0)
    assert header["Difficulty"] == pytest.approx(655.35)


def test_a_bug_in_one_tick_is_counted_and_the_scheduler_keeps_running():
    config = make_config()
    link = BoomLink(config, ["left"])
    real_transmit = link._transmit
    calls = []

    def transmit_with_a_bug(plan):
        calls.append(plan)
        if len(calls) == 2:
            raise RuntimeError("bug")
        real_transmit(plan)

    link._transmit = transmit_with_a_bug
    link.start()
    try:
        assert wait_for(lambda: link.stats()["frames_sent"][codec.STATUS] >= 5)
        assert link.stats()["can_errors"]["internal"] == 1
    finally:
        link.stop()


class DyingBus(FlakyBus):
    """A virtual bus whose receive raises what no CAN error handler expects once `dying` is
    set (a backend bug): the receive thread dies of it."""

    def __init__(self, channel: str) -> None:
        super().__init__(channel)
        self.dying = threading.Event()

    def _recv_internal(self, timeout: float | None):
        if self.dying.is_set():
            raise RuntimeError("backend bug")
        return super()._recv_internal(timeout)


class _Watchdog(Notifier):
    def __init__(self) -> None:
        super().__init__({"WATCHDOG_USEC": "100000"})
        self.pings = 0

    def watchdog(self) -> None:
        self.pings += 1


def test_a_dead_link_thread_goes_silent_as_a_stage_the_supervisor_sees_and_faults_the_link():
    config = make_config({"controller_timeout_s": 0.3})
    bus = DyingBus(config.can.channel)
    heartbeats = Heartbeats(hang_s=0.5)
    link = BoomLink(config, ["left"], bus_factory=lambda: bus, on_beat=heartbeats.beat)
    for stage in link.threads:
        heartbeats.register(stage)
    notifier = _Watchdog()
    supervisor = Supervisor(
        interval_s=0.1, heartbeats=heartbeats, metrics=Metrics(["left"], link.threads),
        notifier=notifier, publish=lambda state, facts: None,
        sample=lambda: Facts({"left": True}, {}, link_fault=bool(link.stats()["link_fault"])))
    controller = ScriptedController(config)
    link.start()
    try:
        link.set_status(ServiceState.OK, {"left": True}, False)
        _heard(link, controller)
        assert supervisor.step(time.monotonic()) == ServiceState.OK
        assert notifier.pings == 1
        bus.dying.set()
        assert wait_for(lambda: link.stats()["dead_threads"] == ["boomlink-rx"])
        stats = link.stats()
        assert stats["link_fault"]
        assert link.offer_plan(make_plan([(0.1, 0.1, 0.1)])) is None
        assert link.stats()["plans_refused"]["link_fault"] == 1
        assert wait_for(lambda: supervisor.step(time.monotonic()) == ServiceState.FAULT
                        and supervisor.reason == "stage hung: boomlink-rx")
        pings = notifier.pings
        for _ in range(3):
            supervisor.step(time.monotonic() + 1.0)
        assert notifier.pings == pings  # systemd's watchdog restarts the service
    finally:
        link.stop()
        controller.close()
