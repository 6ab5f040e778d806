"""BoomReceiver and PlanAdmission on fake time: trust after N in-sequence frames and its loss,
the controller timeout, late and future frames, parking, acknowledgements, and the ready
rules judged from the caller's clock."""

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


def _trusted(config, receiver, now=T0, first=0, **kwargs) -> float:
    """Three in-sequence frames 0.1 s apart, the last at `now`; the counter of the last."""
    for step in range(3):
        receiver.handle(_frame(config, first + step, **kwargs), now - 0.1 * (2 - step), WALL)
    assert receiver.trust == "TRUSTED"
    return first + 2


def test_the_controller_is_heard_until_exactly_controller_timeout_s_after_its_last_frame(rig):
    config, receiver, _ = rig
    _trusted(config, receiver)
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
    last = _trusted(config, receiver)
    stale = _frame(config, last + 1)
    stale.timestamp = WALL - 0.6
    assert receiver.handle(stale, T0 + 0.1, WALL + 0.1) is None
    assert receiver.handle(_frame(config, last + 2), T0 + 0.2, WALL + 0.2) is not None
    assert receiver.rejects["late"] == 1 and receiver.rejects["jump"] == 0
    assert receiver.trust_losses == 0


def test_an_acknowledgement_is_counted_once_per_new_plan_id(rig):
    config, receiver, _ = rig
    last = _trusted(config, receiver)
    for step, plan_id in enumerate((5, 5, 5, 6, 0, 6), start=1):
        receiver.handle(_frame(config, last + step, accepted_plan_id=plan_id), T0 + 0.1 * step,
                        WALL)
    assert receiver.plans_acked == 3  # 5, 6, and 6 again after a status without a plan


def test_ready_needs_a_parked_clear_boom_and_a_frame_set_taken_after_it_parked(rig):
    config, receiver, admission = rig
    last = _trusted(config, receiver, state=codec.BoomState.MOVING, in_view=True)
    assert not admission.ready(T0, T0)
    receiver.handle(_frame(config, last + 1), T0 + 0.1, WALL)
    assert not admission.ready(T0 + 0.1, T0 + 0.2)  # taken at the moment it parked
    assert admission.ready(T0 + 0.11, T0 + 0.2)
    receiver.handle(_frame(config, last + 2, in_view=True), T0 + 0.3, WALL)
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
    _trusted(config, receiver)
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
    _trusted(config, receiver)
    assert admission.refusal(stopping=stopping, state=state, timestamp_s=T0 + 0.01,
                             now=T0 + 0.1, link_fault=fault) == reason
    assert admission.refusal(stopping=False, state=ServiceState.OK, timestamp_s=T0 - 1,
                             now=T0 + 0.1, link_fault=fault) == "not_ready"


def test_trust_comes_with_the_third_in_sequence_frame_never_the_first(rig):
    config, receiver, admission = rig
    assert receiver.trust == "NO_DATA"
    assert receiver.handle(_frame(config, 7), T0, WALL) is None
    assert receiver.trust == "SYNCING" and not receiver.heard(T0)
    assert receiver.handle(_frame(config, 8), T0 + 0.1, WALL) is None
    assert receiver.handle(_frame(config, 9), T0 + 0.2, WALL) is not None
    assert receiver.heard(T0 + 0.2) and admission.ready(T0 + 0.21, T0 + 0.3)
    assert receiver.frames_syncing == 2 and sum(receiver.rejects.values()) == 0


@pytest.mark.parametrize("step,reason", [(0, "repeat"), (2, "jump")])
def test_a_repeated_or_skipped_counter_drops_trust_until_three_frames_in_sequence(rig, step,
                                                                                   reason):
    config, receiver, admission = rig
    last = _trusted(config, receiver)
    assert receiver.handle(_frame(config, last + step), T0 + 0.1, WALL) is None
    assert receiver.rejects[reason] == 1 and receiver.trust_losses == 1
    assert not receiver.heard(T0 + 0.1) and not admission.ready(T0 + 0.05, T0 + 0.1)
    resumed = last + step
    assert receiver.handle(_frame(config, resumed + 1), T0 + 0.2, WALL) is None
    assert receiver.handle(_frame(config, resumed + 2), T0 + 0.3, WALL) is not None
    assert receiver.trust == "TRUSTED"
    assert not admission.ready(T0 + 0.25, T0 + 0.35)  # a fresh frame set after the regain
    assert admission.ready(T0 + 0.31, T0 + 0.35)


@pytest.mark.parametrize("step,reason", [(0, "repeat"), (2, "jump")])
def test_a_controller_repeating_one_frame_or_stepping_by_2_never_regains_trust(rig, step,
                                                                                reason):
    config, receiver, _ = rig
    last = _trusted(config, receiver)
    now = T0
    for _ in range(600):  # a minute at 10 Hz, timeouts checked between frames
        now += 0.1
        last += step
        receiver.check_timeout(now)
        assert receiver.handle(_frame(config, last), now, WALL) is None
        assert not receiver.heard(now)
    assert receiver.rejects[reason] == 600 and receiver.frames_received == 1
    assert receiver.trust_losses == 1


@pytest.mark.parametrize("step", [0, 2])
def test_after_a_timeout_a_frozen_or_stepping_controller_is_not_trusted_on_its_first_frame(
        rig, step):
    config, receiver, _ = rig
    last = _trusted(config, receiver)
    receiver.check_timeout(T0 + 1.0)
    assert receiver.timeouts == 1 and receiver.trust == "NO_DATA"
    now = T0 + 1.0
    for _ in range(50):
        now += 0.1
        last += step
        receiver.handle(_frame(config, last), now, WALL)
        receiver.check_timeout(now)
        assert not receiver.heard(now)


def test_after_a_timeout_trust_needs_three_frames_even_from_a_healthy_controller(rig):
    config, receiver, _ = rig
    last = _trusted(config, receiver)
    receiver.check_timeout(T0 + 1.0)
    statuses = [receiver.handle(_frame(config, last + 5 + i), T0 + 1.1 + 0.1 * i, WALL)
                for i in range(3)]
    assert [status is not None for status in statuses] == [False, False, True]
    assert receiver.trust_losses == 0  # a timeout, counted as such


def test_a_frame_stamped_beyond_future_tolerance_s_is_refused_and_drops_trust(rig):
    config, receiver, _ = rig
    last = _trusted(config, receiver)
    near = _frame(config, last + 1)
    near.timestamp = WALL + 0.1  # within the tolerance (clock jitter)
    assert receiver.handle(near, T0 + 0.1, WALL) is not None
    ahead = _frame(config, last + 2)
    ahead.timestamp = WALL + 3600.0
    assert receiver.handle(ahead, T0 + 0.2, WALL) is None
    assert receiver.rejects["future"] == 1 and receiver.trust_losses == 1
    assert not receiver.heard(T0 + 0.2)
    for counter in range(last + 3, last + 30):  # stamped ahead for ever: never trusted
        ahead = _frame(config, counter)
        ahead.timestamp = WALL + 3600.0
        assert receiver.handle(ahead, T0 + 0.3, WALL) is None
    assert receiver.trust == "SYNCING"


def test_trust_after_frames_is_configurable():
    config = make_config({"trust_after_frames": 5})
    receiver = BoomReceiver(config.can, T0)
    applied = [receiver.handle(_frame(config, c), T0 + 0.1 * c, WALL) is not None
               for c in range(6)]
    assert applied == [False, False, False, False, True, True]
