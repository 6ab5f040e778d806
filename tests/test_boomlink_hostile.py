"""Hostile boom controllers over the virtual bus (SimBoomController's `[boom_sim] fault`
modes): a controller that is frozen, steps its counter by 2, stamps its frames an hour
ahead, or falls silent gets zero targets, from the start or from the moment it turns;
the link alone, and the whole service."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
from boomlink_support import make_config, make_plan, wait_for
from service_support import PATIENT_S, running, service_config
from service_support import wait_for as wait_until

from edge.boomlink import BoomLink, SimBoomController
from edge.config import ConfigError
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


def _on_every_rig(run: Callable[[str], dict]) -> dict[str, dict | BaseException]:
    """`run(fault)` for every fault at once, each on a rig of its own (a channel of its
    own): the four watches take one window of real time instead of four. What each gave,
    or what it raised, by fault."""
    outcomes: dict[str, dict | BaseException] = {}

    def one(fault: str) -> None:
        try:
            outcomes[fault] = run(fault)
        except BaseException as exc:  # re-raised by that fault's own test
            outcomes[fault] = exc

    threads = [threading.Thread(target=one, args=(fault,), name=f"rig-{fault}")
               for fault in FAULTS]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return outcomes


def _outcome(outcomes: dict[str, dict | BaseException], fault: str) -> dict:
    outcome = outcomes[fault]
    if isinstance(outcome, BaseException):
        raise outcome
    return outcome


def _hostile_from_the_start(fault: str) -> dict:
    link, controller = _rig(fault, 0.0)
    try:
        taken = _offer_for(link, 2.0)
        return {"taken": taken, "stats": link.stats(),
                "plans_accepted": controller.plans_accepted}
    finally:
        link.stop()
        controller.stop()


@pytest.fixture(scope="module")
def hostile_from_the_start() -> dict[str, dict | BaseException]:
    return _on_every_rig(_hostile_from_the_start)


@pytest.mark.parametrize("fault", FAULTS)
def test_a_controller_hostile_from_the_start_is_never_trusted_and_gets_no_target(
        fault, hostile_from_the_start):
    outcome = _outcome(hostile_from_the_start, fault)
    assert outcome["taken"] == 0
    stats = outcome["stats"]
    assert stats["targets_sent"] == 0 and stats["frames_sent"]["EDGE_TARGET"] == 0
    assert not stats["controller_alive"] and stats["controller_trust"] != "TRUSTED"
    assert outcome["plans_accepted"] == 0


def test_the_same_rig_with_a_healthy_controller_sends_targets():
    link, controller = _rig("none", 0.0)
    try:
        assert wait_for(lambda: link.stats()["controller_trust"] == "TRUSTED")
        assert _offer_for(link, 1.0) > 0
        assert wait_for(lambda: controller.plans_accepted >= 1)
    finally:
        link.stop()
        controller.stop()


def _turning_hostile(fault: str) -> dict:
    link, controller = _rig(fault, 1.0)
    try:
        alive = wait_for(lambda: link.stats()["controller_alive"])
        seen = alive and wait_for(lambda: not link.stats()["controller_alive"], timeout_s=5.0,
                                  tick=lambda: link.offer_plan(make_plan([(0.1, 0.2, 0.3)])))
        before = link.stats()
        taken = _offer_for(link, 2.0) if seen else None
        return {"alive": alive, "seen": seen, "before": before, "taken": taken,
                "after": link.stats()}
    finally:
        link.stop()
        controller.stop()


@pytest.fixture(scope="module")
def turning_hostile() -> dict[str, dict | BaseException]:
    return _on_every_rig(_turning_hostile)


@pytest.mark.parametrize("fault", FAULTS)
def test_a_controller_that_turns_hostile_gets_no_target_once_the_link_sees_it(
        fault, turning_hostile):
    outcome = _outcome(turning_hostile, fault)
    assert outcome["alive"], "the controller was never heard before it turned"
    assert outcome["seen"], "the link did not see the controller turn within 5 s"
    before, after = outcome["before"], outcome["after"]
    assert outcome["taken"] == 0
    assert after["targets_sent"] == before["targets_sent"]
    assert after["frames_sent"]["EDGE_TARGET"] == before["frames_sent"]["EDGE_TARGET"]
    assert not after["controller_alive"]
    if fault == "silent":
        assert after["controller_timeouts"] >= 1
    else:
        assert after["controller_trust_losses"] == 1


#: what the link counts when it sees each mode
SEEN_AS = {"frozen": ("rx_rejects", "repeat"), "stepping": ("rx_rejects", "jump"),
           "future": ("rx_rejects", "future"), "silent": ("controller_timeouts", None)}
#: how long each mode is watched at least once the link has seen it (a healthy controller
#: got about 38 target frames a second from this service) ...
WINDOW_S = 1.5
#: ... and how many EDGE_STATUS frames at least (10 Hz; a starved transmit thread skips
#: the ticks it missed, so on a loaded machine the window lasts until they came)
WINDOW_STATUSES = 5
#: freshness limits at their widest: on a loaded machine a frame set is seconds old by the
#: time its plan is offered, and the default limits would refuse every plan, leaving the
#: zero-targets assertions below nothing to refuse
LOADED_MACHINE = {"max_age_s": 2.0, "plan_hold_s": 10.0}


def _seen(stats: dict, fault: str) -> int:
    key, reason = SEEN_AS[fault]
    return stats[key][reason] if reason else stats[key]


def _statuses_since(bus, since_s: float) -> int:
    return sum(1 for event in bus.snapshot()
               if event.t_s > since_s and event.name == "EDGE_STATUS")


def _trusted(link: BoomLink) -> bool:
    stats = link.stats()
    return bool(stats["controller_alive"]) and stats["controller_trust"] == "TRUSTED"


def test_the_whole_service_sends_no_target_to_a_frozen_stepping_future_or_silent_controller(
        tmp_path):
    """The hostile-controller scenarios end to end, one service through all four: the
    simulated controller turns hostile, and healthy again between modes. Each mode starts
    from a controller the link trusts (in-sequence frames counted back to TRUSTED), so the
    window sees the hostile mode alone, not a trust still being regained."""
    boom = "".join(f"{key} = {value}\n" for key, value in FAST_BOOM.items())
    config = service_config(tmp_path, f"[boom_sim]\n{boom}[planning]\n"
                                      f"max_age_s = {LOADED_MACHINE['max_age_s']}\n")
    config = config.model_copy(update={"can": config.can.model_copy(
        update={"plan_hold_s": LOADED_MACHINE["plan_hold_s"]})})  # [can] is the helper's
    with running(config) as (app, bus):
        wait_until(lambda: bus.last_state() == ServiceState.OK, PATIENT_S, "the service seeing")
        wait_until(lambda: _trusted(app.link), PATIENT_S, "the link trusting the controller")
        # the healthy controller gets targets: the zero counts below are refusals
        wait_until(lambda: app.link.stats()["targets_sent"] > 0, PATIENT_S,
                   "targets to the healthy controller")
        for fault in FAULTS:
            wait_until(lambda: _trusted(app.link), PATIENT_S,
                       f"the link trusting the healthy controller again before {fault}")
            before = app.link.stats()
            app.controller.turn(fault)
            wait_until(lambda: not app.link.stats()["controller_alive"], PATIENT_S,
                       f"the link seeing {fault}")
            since_s = time.monotonic()
            wait_until(lambda since_s=since_s: time.monotonic() - since_s >= WINDOW_S
                       and _statuses_since(bus, since_s) >= WINDOW_STATUSES, PATIENT_S,
                       f"{WINDOW_STATUSES} EDGE_STATUS frames while {fault}")
            events = [event for event in bus.snapshot() if event.t_s > since_s]
            after = app.link.stats()
            app.controller.turn("none")
            assert not [event for event in events if event.name == "EDGE_TARGET"], fault
            assert after["controller_trust"] != "TRUSTED", fault
            assert all(event.signals["ControllerSilent"] == 1
                       for event in events if event.name == "EDGE_STATUS"), fault
            assert _seen(after, fault) > _seen(before, fault), fault


def test_the_simulated_controller_refuses_a_real_bus():
    """Left enabled in a site config for the breaker PC, it would answer for the boom."""
    with pytest.raises(ConfigError, match=r"boom_sim.enabled: .*socketcan 'can0'"):
        SimBoomController(make_config({"interface": "socketcan", "channel": "can0"}),
                          lambda point: None)
    SimBoomController(make_config({"interface": "socketcan", "channel": "vcan0"}),
                      lambda point: None)  # a Linux virtual CAN device is a simulation too
