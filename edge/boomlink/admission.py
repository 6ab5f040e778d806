"""PlanAdmission: whether a plan from a frame set may go to the boom, and why not.

Pure logic (the caller passes the time). A plan may go out only while the
service sees (OK or DEGRADED), the controller is heard, the boom is parked and
out of view, the frame set was taken after the boom last parked (so it cannot
show a rock the boom has just broken), the frame set is at most plan_hold_s
old, and the link is not in fault. The same rules withdraw an unacknowledged
plan that stops being admissible.
"""

from __future__ import annotations

from edge.boomlink.receiver import BoomReceiver, parked_clear
from edge.config import CanConfig
from edge.model import ServiceState

#: reasons offer_plan() refuses a plan, counted in stats()["plans_refused"]
REFUSE_REASONS = ("stopped", "state", "not_ready", "link_fault", "range")
#: service states in which targets may go out
SEEING_STATES = (ServiceState.OK, ServiceState.DEGRADED)


class PlanAdmission:
    """The ready and refusal rules over one receiver's view of the controller."""

    def __init__(self, cfg: CanConfig, receiver: BoomReceiver) -> None:
        self._plan_hold_s = cfg.plan_hold_s
        self._receiver = receiver

    def ready(self, timestamp_s: float, now: float) -> bool:
        """The controller would take a plan from a frame set taken at `timestamp_s`."""
        boom = self._receiver.boom(now)
        return (
            boom is not None
            and parked_clear(boom)
            and timestamp_s > self._receiver.park_s
            and now - timestamp_s <= self._plan_hold_s
        )

    def admissible(self, state: ServiceState, timestamp_s: float, now: float) -> bool:
        """A plan of that frame set may still be sent while the service is in `state`."""
        return state in SEEING_STATES and self.ready(timestamp_s, now)

    def refusal(self, *, stopping: bool, state: ServiceState, timestamp_s: float, now: float,
                link_fault: bool) -> str | None:
        """The REFUSE_REASONS entry for a new plan, None when it may go out."""
        if stopping:
            return "stopped"
        if state not in SEEING_STATES:
            return "state"
        if not self.ready(timestamp_s, now):
            return "not_ready"
        if link_fault:
            return "link_fault"
        return None
