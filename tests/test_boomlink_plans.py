"""PlanSlot and TickSchedule on fake time: plan ids, replacement, acknowledgement, withdrawal,
one page burst per status period, and the drift-free status schedule."""

from __future__ import annotations

import dataclasses

from boomlink_support import make_config, make_plan

from edge.boomlink.codec import MAX_PLAN_ID
from edge.boomlink.plans import PlanSlot
from edge.boomlink.records import PlanEncoder
from edge.boomlink.schedule import TickSchedule

ENCODER = PlanEncoder(make_config().can)


def _offer(slot: PlanSlot, points, timestamp_s=0.0, frame_set_id=1) -> int:
    plan = make_plan(points, timestamp_s=timestamp_s, frame_set_id=frame_set_id)
    return slot.offer(ENCODER.records(plan, slot.next_id()), frame_set_id, timestamp_s)


def _always(_plan) -> bool:
    return True


def test_a_plan_equal_on_the_wire_keeps_its_id_and_refreshes_its_age():
    slot = PlanSlot()
    assert _offer(slot, [(0.3, 0.3, 0.3)], timestamp_s=1.0) == 1
    assert _offer(slot, [(0.3002, 0.3, 0.3)], timestamp_s=2.0, frame_set_id=2) == 1
    assert slot.plan.timestamp_s == 2.0 and slot.plan.frame_set_id == 2
    assert _offer(slot, [(0.31, 0.3, 0.3)], timestamp_s=3.0) == 2
    assert slot.plans_sent == 2 and slot.targets_sent == 2


def test_an_acknowledged_plan_stops_and_an_equal_plan_after_it_gets_a_new_id():
    slot = PlanSlot()
    _offer(slot, [(0.3, 0.3, 0.3)])
    slot.acknowledge(2)
    assert not slot.plan.acked
    slot.acknowledge(1)
    assert slot.due(0.0, on_offer=False, admissible=_always) is None
    assert _offer(slot, [(0.3, 0.3, 0.3)]) == 2


def test_plan_ids_wrap_from_4095_to_1_never_0():
    slot = PlanSlot()
    ids = [_offer(slot, [(0.001 * (i % 7), 0.0, 0.0)]) for i in range(MAX_PLAN_ID + 2)]
    assert ids[MAX_PLAN_ID - 1:] == [MAX_PLAN_ID, 1, 2]
    assert 0 not in ids


def test_a_plan_no_longer_admissible_is_withdrawn_once():
    slot = PlanSlot()
    _offer(slot, [(0.1, 0.1, 0.1)])
    assert slot.due(0.0, on_offer=False, admissible=lambda plan: False) is None
    assert slot.plan is None and slot.plans_withdrawn == 1
    assert slot.due(0.1, on_offer=False, admissible=lambda plan: False) is None
    assert slot.plans_withdrawn == 1


def test_ticks_repeat_the_plan_and_offers_between_ticks_send_at_most_one_burst_per_period():
    slot = PlanSlot()
    sent = []
    for step in range(50):  # offers every 20 ms, ticks every 100 ms, for one second
        now = step * 0.02
        if step % 5 == 0 and slot.due(now, on_offer=False, admissible=_always) is not None:
            sent.append(("tick", now))
        _offer(slot, [(0.01 * step, 0.0, 0.2)])
        if slot.due(now + 0.001, on_offer=True, admissible=_always) is not None:
            sent.append(("offer", now))
    periods = [int(round(now * 1000)) // 100 for _, now in sent]
    assert len(periods) == len(set(periods)) == 10  # exactly one burst in each period
    assert [kind for kind, _ in sent] == ["offer"] + ["tick"] * 9


def test_status_ticks_fall_on_start_plus_k_periods_whatever_each_tick_took():
    schedule = TickSchedule(0.1, 50.0)
    deadlines = []
    for duration in (0.0, 0.03, 0.09, 0.001):
        deadlines.append(schedule.deadline_s())
        assert schedule.ticked(schedule.deadline_s() + duration) == 0
    assert [round(d - 50.0, 6) for d in deadlines] == [0.0, 0.1, 0.2, 0.3]
    assert round(schedule.deadline_s() - 50.0, 6) == 0.4


def test_ticks_a_starved_thread_missed_are_skipped_and_counted_not_bunched():
    schedule = TickSchedule(0.1, 50.0)
    assert schedule.ticked(50.0 + 0.35) == 2  # ran 0.35 s late: ticks at 0.1 and 0.2 lost
    assert round(schedule.deadline_s() - 50.0, 6) == 0.3
    assert schedule.ticked(50.31) == 0
    assert round(schedule.deadline_s() - 50.0, 6) == 0.4


def test_a_target_that_stayed_says_so_on_the_wire_and_is_a_new_plan():
    plan = make_plan([(0.3, 0.3, 0.3), (0.8, 0.3, 0.3)])
    stayed = dataclasses.replace(plan, targets=[plan.targets[0], dataclasses.replace(
        plan.targets[1], stayed=True)])
    assert [record.stayed for record in ENCODER.records(stayed, 1)] == [False, True]
    slot = PlanSlot()
    assert slot.offer(ENCODER.records(plan, slot.next_id()), 1, 0.0) == 1
    assert slot.offer(ENCODER.records(stayed, slot.next_id()), 2, 0.1) == 2
