"""The service state (BOOT / OK / DEGRADED / BLIND / FAULT / STOPPING) and the watchdog.

The state is decided from facts, not kept as a history: sensor liveness, the
dust level of each live sensor, stage heartbeats and the boom link's fault
flag. Only one rule has memory: BOOT lasts until the first frame set has been
processed (or the boot grace is over), because before that "no sensor up"
means "not yet", not "lost" -- unless every sensor is absent (could not be
opened and never delivered), which is FAULT at once.

READY=1 goes to systemd once, on the first round in which the boom link is
sending EDGE_STATUS and no stage is hung, whatever the sensors' state: a
breaker PC that boots with its cameras unplugged must come up, say FAULT (and
STATUS= what is missing), and recover when they come, not be killed by
TimeoutStartSec and restarted in a loop.

The systemd watchdog is fed from here and only while every stage beats: a hung
stage stops the pings and systemd restarts the process, while a service that
is FAULT for a reason it reports (both sensors lost) keeps pinging, because a
restart would not bring the cameras back and the loop itself is sound.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from edge.health.dust import DustLevel
from edge.metrics import Metrics
from edge.model import ServiceState
from edge.service.heartbeat import Heartbeats
from edge.service.notify import Notifier

log = logging.getLogger(__name__)

#: how long BOOT may last without a processed frame set before the facts decide
BOOT_GRACE_S = 10.0
#: states in which break targets may leave the service
TARGET_STATES = frozenset({ServiceState.OK, ServiceState.DEGRADED})


@dataclass(frozen=True, slots=True)
class Facts:
    """What the state is decided from, sampled at one instant."""

    sensors_up: dict[str, bool]
    dust: dict[str, DustLevel]
    hung_stages: tuple[str, ...] = ()
    link_fault: bool = False
    #: sensors that could not be opened at start and have not delivered a frame since
    absent: tuple[str, ...] = ()
    #: the boom link has sent EDGE_STATUS (the service is up on the bus)
    link_sending: bool = True
    first_set_done: bool = True
    uptime_s: float = 0.0
    stopping: bool = False


def decide_state(facts: Facts) -> tuple[ServiceState, str]:
    """The state for `facts` and a one-line reason (for STATUS= and the log)."""
    up = [name for name, is_up in facts.sensors_up.items() if is_up]
    down = [name for name, is_up in facts.sensors_up.items() if not is_up]
    seeing = [name for name in up if facts.dust.get(name, DustLevel.CLEAR) != DustLevel.BLIND]
    dusty = [name for name in up if facts.dust.get(name, DustLevel.CLEAR) != DustLevel.CLEAR]
    if facts.stopping:
        return ServiceState.STOPPING, "stopping"
    if facts.hung_stages:
        return ServiceState.FAULT, f"stage hung: {', '.join(facts.hung_stages)}"
    if facts.link_fault:
        return ServiceState.FAULT, "boom link fault"
    all_absent = bool(down) and not up and set(down) <= set(facts.absent)
    if not facts.first_set_done and facts.uptime_s < BOOT_GRACE_S and not all_absent:
        return ServiceState.BOOT, "waiting for the first frame set"
    if not up:
        missing = [f"{name} {'absent' if name in facts.absent else 'down'}" for name in down]
        return ServiceState.FAULT, f"no sensor delivers frames: {', '.join(missing)}"
    if not seeing:
        return ServiceState.BLIND, f"dust: {', '.join(up)} blind"
    if not facts.first_set_done:
        return ServiceState.BOOT, "waiting for the first frame set"
    if down or dusty:
        parts = [f"{name} {'absent' if name in facts.absent else 'down'}" for name in down]
        parts += [f"{name} dust {facts.dust[name].name.lower()}" for name in dusty]
        return ServiceState.DEGRADED, ", ".join(parts)
    return ServiceState.OK, f"{len(up)} sensors up"


class Supervisor(threading.Thread):
    """Samples the facts every `interval_s`, publishes the state, feeds the watchdog."""

    def __init__(self, *, interval_s: float, heartbeats: Heartbeats, metrics: Metrics,
                 notifier: Notifier, sample: Callable[[], Facts],
                 publish: Callable[[ServiceState, Facts], None]) -> None:
        super().__init__(name="supervisor", daemon=True)
        self._interval_s = interval_s
        self._heartbeats = heartbeats
        self._metrics = metrics
        self._notifier = notifier
        self._sample = sample
        self._publish = publish
        self._halt = threading.Event()
        self._last_ping_s = 0.0
        self._ready_sent = False
        self._stalled: set[str] = set()
        self.state = ServiceState.BOOT
        self.reason = "starting"

    def run(self) -> None:
        while not self._halt.wait(self._interval_s):
            try:
                self.step(time.monotonic())
            except Exception:
                # No ping this round: if supervision keeps failing, systemd restarts us.
                log.exception("supervision round failed")

    def stop(self) -> None:
        self._halt.set()

    def step(self, now_s: float) -> ServiceState:
        """One supervision round (also called directly by tests)."""
        hung = self._heartbeats.hung(now_s)
        hung_names = {result.name.removeprefix("stage ") for result in hung}
        for stage in sorted(hung_names - self._stalled):
            self._metrics.stage_stalls.labels(stage).inc()
            log.error("stage %s made no progress (%s); state FAULT, watchdog pings stop",
                      stage, next(r.message for r in hung if r.name == f"stage {stage}"))
        for stage in sorted(self._stalled - hung_names):
            log.warning("stage %s is making progress again", stage)
        self._stalled = hung_names
        facts = self._sample()
        if hung_names:
            facts = dataclasses.replace(facts, hung_stages=tuple(sorted(hung_names)))
        state, reason = decide_state(facts)
        self._set(state, reason)
        self._publish(state, facts)
        if not self._ready_sent and facts.link_sending and not hung_names:
            self._notifier.ready(f"{state.name}: {reason}")
            self._ready_sent = True
            log.info("ready (%s: %s)", state.name, reason)
        interval = self._notifier.watchdog_interval_s
        if interval is not None and not hung_names and now_s - self._last_ping_s >= interval:
            self._notifier.watchdog()
            self._metrics.watchdog_pings.inc()
            self._last_ping_s = now_s
        return state

    def _set(self, state: ServiceState, reason: str) -> None:
        if state == self.state and reason == self.reason:
            return
        if state != self.state:
            log.info("state %s -> %s (%s)", self.state.name, state.name, reason)
        self.state, self.reason = state, reason
        self._metrics.set_state(state)
        self._notifier.status(f"{state.name}: {reason}")

