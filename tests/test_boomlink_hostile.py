"""Hostile boom controllers over the virtual bus (SimBoomController's `[boom_sim] fault`
modes): a controller that is frozen, steps its counter by 2, stamps its frames an hour
ahead, or falls silent gets zero targets, from the start or from the moment it turns;
the link alone, and the whole service."""

from __future__ import annotations

import time

import pytest
from boomlink_support import make_config, make_plan, wait_for
from service_support import running, service_config
from service_support import wait_for as wait_until

from edge.boomlink import BoomLink, SimBoomController
from edge.model import ServiceState

FAST_BOOM = {"strike_delay_s": 0.3, "strike_s": 0.1}
FAULTS = ("frozen", "stepping", "future", "silent")


def _rig(fault: str, fault_at_s: float):
    config = make_config(boom_sim={**FAST_BOOM, "fault": fault, "fault_at_s": fault_at_s})
    controller = SimBoomController(config, lambda point: None)
    link = BoomLink(config, ["left"])
    controller.start()
    link.start()
    link.set_status(ServiceState.OK, {"left": True}, False)
    return link, controller


def _offer_for(link: BoomLink, seconds: float) -> int:
    """Offer a fresh plan every 50 ms for `seconds`; how many the link took."""
    taken = 0
    deadline = time.monotonic() + seconds
    frame_set = 0
    while time.monotonic() < deadline:
        frame_set += 1
        if link.offer_plan(make_plan([(0.1 * (frame_set % 5), 0.2, 0.3)],
                                     frame_set_id=frame_set)) is not None:
            taken += 1
        time.sleep(0.05)
    return taken


@pytest.mark.parametrize("fault", FAULTS)
def test_a_controller_hostile_from_the_start_is_never_trusted_and_gets_no_target(fault):
    link, controller = _rig(fault, 0.0)
    try:
        assert _offer_for(link, 2.0) == 0
        stats = link.stats()
        assert stats["targets_sent"] == 0 and stats["frames_sent"]["EDGE_TARGET"] == 0
        assert not stats["controller_alive"] and stats["controller_trust"] != "TRUSTED"
        assert controller.plans_accepted == 0
    finally:
        link.stop()
        controller.stop()


def test_the_same_rig_with_a_healthy_controller_sends_targets():
    link, controller = _rig("none", 0.0)
    try:
        assert wait_for(lambda: link.stats()["controller_trust"] == "TRUSTED")
        assert _offer_for(link, 1.0) > 0
        assert wait_for(lambda: controller.plans_accepted >= 1)
    finally:
        link.stop()
        controller.stop()


@pytest.mark.parametrize("fault", FAULTS)
def test_a_controller_that_turns_hostile_gets_no_target_once_the_link_sees_it(fault):
    link, controller = _rig(fault, 1.0)
    try:
        assert wait_for(lambda: link.stats()["controller_alive"])
        assert wait_for(lambda: not link.stats()["controller_alive"], timeout_s=5.0,
                        tick=lambda: link.offer_plan(make_plan([(0.1, 0.2, 0.3)])))
        before = link.stats()
        assert _offer_for(link, 2.0) == 0
        after = link.stats()
        assert after["targets_sent"] == before["targets_sent"]
        assert after["frames_sent"]["EDGE_TARGET"] == before["frames_sent"]["EDGE_TARGET"]
        assert not after["controller_alive"]
        if fault == "silent":
            assert after["controller_timeouts"] >= 1
        else:
            assert after["controller_trust_losses"] == 1
    finally:
        link.stop()
        controller.stop()


def test_the_whole_service_sends_no_target_to_a_frozen_controller(tmp_path):
    """The issue's scenario end to end (stepping, future and silent are the same path
    through the link, pinned above without the service's cost)."""
    config = service_config(tmp_path, '[boom_sim]\nfault = "frozen"\n')
    with running(config) as (app, bus):
        wait_until(lambda: bus.last_state() == ServiceState.OK, 30.0, "the service seeing")
        seeing_s = time.monotonic()
        time.sleep(6.0)  # the observation window: 228 target frames left in it
        stats = app.link.stats()
        statuses = [event for event in bus.snapshot()
                    if event.name == "EDGE_STATUS" and event.t_s > seeing_s]
    assert sum(bus.targets_by_state().values()) == 0
    assert stats["targets_sent"] == 0 and stats["controller_trust"] != "TRUSTED"
    assert len(statuses) >= 30
    assert all(event.signals["ControllerSilent"] == 1 for event in statuses)
    assert stats["rx_rejects"]["repeat"] >= 30
