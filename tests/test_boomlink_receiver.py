"""BoomReceiver and PlanAdmission on fake time: the controller timeout, late frames, parking,
acknowledgements, and the ready rules judged from the caller's clock."""

from __future__ import annotations

import pytest
from boomlink_support import boom_frame, make_config

from edge.boomlink import codec
from edge.boomlink.admission import PlanAdmission
from edge.boomlink.receiver import BoomReceiver
from edge.model import ServiceState

T0 = 1000.0
WALL = 1.7e9


@pytest.fixture
def rig():
    config = make_config({"controller_timeout_s": 0.5, "plan_hold_s": 2.0})
    receiver = BoomReceiver(config.can, T0)
    return config, receiver, PlanAdmission(config.can, receiver)


def _frame(config, counter, **kwargs):
    msg = boom_frame(config, counter=counter, **kwargs)
    msg.timestamp = WALL
    return msg


def test_the_controller_is_heard_until_exactly_controller_timeout_s_after_its_last_frame(rig):
    config, receiver, _ = rig
    assert receiver.handle(_frame(config, 0), T0, WALL) is not None
    assert receiver.heard(T0 + 0.5)
    assert not receiver.heard(T0 + 0.501)
    receiver.check_timeout(T0 + 0.5)
    assert receiver.timeouts == 0
    receiver.check_timeout(T0 + 0.501)
    receiver.check_timeout(T0 + 2.0)
    assert receiver.timeouts == 1  # one silence, one timeout


def test_no_frame_after_start_is_one_timeout_not_one_per_poll(rig):
    _, receiver, _ = rig
    for step in range(1, 30):
        receiver.check_timeout(T0 + 0.1 * step)
    assert receiver.timeouts == 1
    assert receiver.boom(T0 + 3.0) is None


def test_a_frame_older_than_the_controller_timeout_is_late_and_breaks_no_sequence(rig):
    config, receiver, _ = rig
    receiver.handle(_frame(config, 0), T0, WALL)
    stale = _frame(config, 1)
    stale.timestamp = WALL - 0.6
    assert receiver.handle(stale, T0 + 0.1, WALL + 0.1) is None
    assert receiver.handle(_frame(config, 2), T0 + 0.2, WALL + 0.2) is not None
    assert receiver.rejects["late"] == 1 and receiver.rejects["jump"] == 0


def test_an_acknowledgement_is_counted_once_per_new_plan_id(rig):
    config, receiver, _ = rig
    for counter, plan_id in enumerate((0, 5, 5, 5, 6, 0, 6)):
        receiver.handle(_frame(config, counter, accepted_plan_id=plan_id), T0 + 0.1 * counter,
                        WALL)
    assert receiver.plans_acked == 3  # 5, 6, and 6 again after a status without a plan


def test_ready_needs_a_parked_clear_boom_and_a_frame_set_taken_after_it_parked(rig):
    config, receiver, admission = rig
    receiver.handle(_frame(config, 0, state=codec.BoomState.MOVING, in_view=True), T0, WALL)
    assert not admission.ready(T0, T0)
    receiver.handle(_frame(config, 1), T0 + 0.1, WALL)
    assert not admission.ready(T0 + 0.1, T0 + 0.2)  # taken at the moment it parked
    assert admission.ready(T0 + 0.11, T0 + 0.2)
    receiver.handle(_frame(config, 2, in_view=True), T0 + 0.3, WALL)
    assert not admission.ready(T0 + 0.25, T0 + 0.3)


def test_a_frame_set_is_ready_until_exactly_plan_hold_s_old(rig):
    config, receiver, admission = rig
    now = T0
    for counter in range(30):  # a controller heard every 0.1 s for 3 s
        receiver.handle(_frame(config, counter), now, WALL)
        now += 0.1
    taken = T0 + 0.5
    assert admission.ready(taken, taken + 2.0)
    assert not admission.ready(taken, taken + 2.001)


def test_ready_judges_silence_itself_when_no_timeout_was_declared(rig):
    config, receiver, admission = rig
    receiver.handle(_frame(config, 0), T0, WALL)
    assert admission.ready(T0 + 0.01, T0 + 0.5)
    assert not admission.ready(T0 + 0.01, T0 + 0.51)  # check_timeout never ran: still refused


@pytest.mark.parametrize("state,stopping,fault,reason", [
    (ServiceState.OK, True, False, "stopped"),
    (ServiceState.BLIND, False, False, "state"),
    (ServiceState.FAULT, False, False, "state"),
    (ServiceState.DEGRADED, False, True, "link_fault"),
    (ServiceState.OK, False, False, None),
])
def test_refusal_reasons_in_their_order(rig, state, stopping, fault, reason):
    config, receiver, admission = rig
    receiver.handle(_frame(config, 0), T0, WALL)
    assert admission.refusal(stopping=stopping, state=state, timestamp_s=T0 + 0.01,
                             now=T0 + 0.1, link_fault=fault) == reason
    assert admission.refusal(stopping=False, state=ServiceState.OK, timestamp_s=T0 - 1,
                             now=T0 + 0.1, link_fault=fault) == "not_ready"
