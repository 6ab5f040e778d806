"""PlanSlot: the one plan the link is sending, its id, acknowledgement and page bursts.

Pure logic (the caller passes the time; the link calls it under its lock).
A newer plan replaces the current one as a whole; a plan equal on the wire
to the unacknowledged current plan keeps that plan's id (only its age is
refreshed), so jitter-free repeats do not churn ids while the controller
assembles the pages. Pages go out right after each status tick that names the
plan, and at once on an offer only when no plan went out in the current
period: at most one burst of pages per period, which bounds the bus load.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from edge.boomlink.codec import MAX_PLAN_ID, TargetRecord
from edge.boomlink.records import same_content


@dataclass(slots=True)
class CurrentPlan:
    plan_id: int
    frame_set_id: int
    timestamp_s: float
    records: tuple[TargetRecord, ...]
    acked: bool = False

    @property
    def count(self) -> int:
        return self.records[0].count


class PlanSlot:
    """The current plan and the plan counters since start."""

    def __init__(self) -> None:
        self.plan: CurrentPlan | None = None
        self._last_plan_id = 0
        self._tick_s = -math.inf
        self._plan_tx_s = -math.inf
        self.plans_sent = 0
        self.targets_sent = 0
        self.plans_withdrawn = 0

    def next_id(self) -> int:
        """The id a new plan gets (1..MAX_PLAN_ID, wrapping; 0 means no plan on the wire)."""
        return self._last_plan_id % MAX_PLAN_ID + 1

    def offer(self, records: tuple[TargetRecord, ...], frame_set_id: int,
              timestamp_s: float) -> int:
        """Make `records` (built for `next_id()`) the current plan; the id it goes out with."""
        current = self.plan
        if current is not None and not current.acked and same_content(current.records, records):
            current.timestamp_s = max(current.timestamp_s, timestamp_s)
            current.frame_set_id = frame_set_id
            return current.plan_id
        plan_id = records[0].plan_id
        self._last_plan_id = plan_id
        self.plan = CurrentPlan(plan_id, frame_set_id, timestamp_s, records)
        self.plans_sent += 1
        self.targets_sent += records[0].count
        return plan_id

    def acknowledge(self, accepted_plan_id: int) -> None:
        """BOOM_STATUS names `accepted_plan_id`: the current plan stops if it is that one."""
        if self.plan is not None and accepted_plan_id == self.plan.plan_id:
            self.plan.acked = True

    def clear(self) -> None:
        self.plan = None

    def due(self, now: float, *, on_offer: bool,
            admissible: Callable[[CurrentPlan], bool]) -> CurrentPlan | None:
        """The plan whose pages go out now, withdrawing it first if it is no longer admissible.

        A tick (`on_offer` False) always repeats an unacknowledged plan; an offer
        between ticks is sent only if no plan went out in this period yet.
        """
        if not on_offer:
            self._tick_s = now
        plan = self.plan
        if plan is None or plan.acked:
            return None
        if not admissible(plan):
            self.plan = None
            self.plans_withdrawn += 1
            return None
        if on_offer and self._plan_tx_s >= self._tick_s:
            return None
        self._plan_tx_s = now
        return plan
