"""The state machine and the watchdog feed of the supervisor."""

from __future__ import annotations

import pytest

from edge.health.dust import DustLevel
from edge.metrics import Metrics
from edge.model import ServiceState
from edge.service.heartbeat import Heartbeats
from edge.service.notify import Notifier
from edge.service.supervisor import Facts, Supervisor, decide_state

CLEAR = {"left": DustLevel.CLEAR, "right": DustLevel.CLEAR}
BOTH_UP = {"left": True, "right": True}


@pytest.mark.parametrize(
    ("facts", "state"),
    [
        (Facts(BOTH_UP, CLEAR), ServiceState.OK),
        (Facts({"left": True, "right": False}, CLEAR), ServiceState.DEGRADED),
        (Facts({"left": False, "right": False}, CLEAR), ServiceState.FAULT),
        (Facts(BOTH_UP, {"left": DustLevel.DEGRADED, "right": DustLevel.CLEAR}),
         ServiceState.DEGRADED),
        (Facts(BOTH_UP, {"left": DustLevel.BLIND, "right": DustLevel.CLEAR}),
         ServiceState.DEGRADED),
        (Facts(BOTH_UP, {"left": DustLevel.BLIND, "right": DustLevel.BLIND}), ServiceState.BLIND),
        (Facts({"left": True, "right": False}, {"left": DustLevel.BLIND,
                                                 "right": DustLevel.CLEAR}), ServiceState.BLIND),
        (Facts(BOTH_UP, CLEAR, hung_stages=("perception",)), ServiceState.FAULT),
        (Facts(BOTH_UP, CLEAR, link_fault=True), ServiceState.FAULT),
        (Facts(BOTH_UP, CLEAR, first_set_done=False, uptime_s=1.0), ServiceState.BOOT),
        (Facts({"left": False, "right": False}, CLEAR, first_set_done=False, uptime_s=30.0),
         ServiceState.FAULT),
        (Facts(BOTH_UP, CLEAR, hung_stages=("sync",), stopping=True), ServiceState.STOPPING),
    ],
)
def test_state_follows_from_liveness_dust_hangs_and_link(facts: Facts,
                                                         state: ServiceState) -> None:
    assert decide_state(facts)[0] == state


def test_degraded_reason_names_the_lost_sensor() -> None:
    assert decide_state(Facts({"left": True, "right": False}, CLEAR))[1] == "right down"


class _Pings(Notifier):
    def __init__(self) -> None:
        super().__init__({"WATCHDOG_USEC": "200000"})
        self.pings = 0
        self.statuses: list[str] = []

    def watchdog(self) -> None:
        self.pings += 1

    def status(self, text: str) -> None:
        self.statuses.append(text)


def _supervisor(heartbeats: Heartbeats, notifier: Notifier) -> tuple[Supervisor, Metrics]:
    metrics = Metrics(["left"], ["perception"])
    published: list[ServiceState] = []
    supervisor = Supervisor(interval_s=0.1, heartbeats=heartbeats, metrics=metrics,
                            notifier=notifier, sample=lambda: Facts({"left": True},
                                                                    {"left": DustLevel.CLEAR}),
                            publish=lambda state, facts: published.append(state))
    return supervisor, metrics


def test_watchdog_pings_stop_while_a_stage_hangs_and_resume_after() -> None:
    heartbeats = Heartbeats(hang_s=1.0)
    heartbeats.register("perception", now_s=100.0)
    notifier = _Pings()
    supervisor, metrics = _supervisor(heartbeats, notifier)
    assert supervisor.step(100.2) == ServiceState.OK
    assert notifier.pings == 1
    assert supervisor.step(102.0) == ServiceState.FAULT
    assert supervisor.step(102.5) == ServiceState.FAULT
    assert notifier.pings == 1
    assert metrics.stage_stalls.labels("perception")._value.get() == 1
    assert "stage hung: perception" in notifier.statuses[-1]
    heartbeats.beat("perception", now_s=102.9)
    assert supervisor.step(103.0) == ServiceState.OK
    assert notifier.pings == 2
