"""What `edge run --duration` says when it ends: frame sets processed and dropped, rocks,
plans and targets, frame-to-plan latency, the state timeline, where to look.

The figures come from the same counters the metrics export (read from the
service's registry), so the summary and a scrape at the end agree; latency
quantiles come from the plans' own latencies, the latest `LATENCY_CAPACITY`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from prometheus_client import CollectorRegistry

from edge.metrics import DROP_REASONS
from edge.model import ServiceState

#: plans whose latency the summary's quantiles cover (the latest; ~1 h at 30 Hz)
LATENCY_CAPACITY = 120_000


@dataclass(frozen=True, slots=True)
class StateChange:
    at_s: float  # seconds since start
    state: ServiceState
    reason: str


class RunRecord:
    """Collected while the service runs: state changes and per-plan latency and rocks."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latency_s = np.zeros(LATENCY_CAPACITY, dtype=np.float32)
        self._plans = 0
        self.most_rocks = 0
        # the service starts in BOOT; the supervisor's first round may already leave it
        self.timeline: list[StateChange] = [StateChange(0.0, ServiceState.BOOT, "starting")]

    def plan(self, latency_s: float, rocks: int) -> None:
        with self._lock:
            self._latency_s[self._plans % LATENCY_CAPACITY] = latency_s
            self._plans += 1
            self.most_rocks = max(self.most_rocks, rocks)

    def state(self, at_s: float, state: ServiceState, reason: str) -> None:
        with self._lock:
            if not self.timeline or self.timeline[-1].state != state:
                self.timeline.append(StateChange(at_s, state, reason))

    def latency_quantiles_s(self) -> tuple[float, float] | None:
        """(p50, p99) of frame-to-plan latency; None before the first plan."""
        with self._lock:
            held = self._latency_s[:min(self._plans, LATENCY_CAPACITY)]
            if not len(held):
                return None
            p50, p99 = np.percentile(held, [50, 99])
            return float(p50), float(p99)


def summary_lines(record: RunRecord, registry: CollectorRegistry, link: dict[str, object],
                  duration_s: float, addresses: dict[str, str]) -> list[str]:
    """The summary, one fact a line."""
    def value(name: str, **labels: str) -> float:
        return registry.get_sample_value(name, labels) or 0.0

    formed = value("rockbreaker_frame_sets_total")
    processed = value("rockbreaker_frame_sets_processed_total")
    dropped = {reason: sum(value("rockbreaker_frames_dropped_total", sensor=s, reason=reason)
                           for s in _sensors(registry))
               for reason in DROP_REASONS}
    dropped_text = ", ".join(f"{reason} {int(n)}" for reason, n in dropped.items() if n)
    lines = [
        f"ran {duration_s:.1f} s: {int(formed)} frame sets formed, {int(processed)} processed",
        f"frames dropped: {dropped_text or 'none'}",
        f"rocks: up to {record.most_rocks} in one plan",
        f"plans sent {link.get('plans_sent', 0)}, targets sent {link.get('targets_sent', 0)}, "
        f"plans acknowledged {link.get('plans_acked', 0)}",
    ]
    quantiles = record.latency_quantiles_s()
    if quantiles is not None:
        lines.append(f"frame to plan: p50 {quantiles[0] * 1e3:.1f} ms, "
                     f"p99 {quantiles[1] * 1e3:.1f} ms")
    timeline = ", ".join(f"{change.state.name} at {change.at_s:.1f} s"
                         for change in record.timeline)
    lines.append(f"states: {timeline or 'none'}")
    for change in record.timeline:
        if change.state not in (ServiceState.OK, ServiceState.BOOT, ServiceState.STOPPING):
            lines.append(f"  {change.state.name} at {change.at_s:.1f} s: {change.reason}")
    lines += [f"{what}: {where}" for what, where in addresses.items()]
    return lines


def _sensors(registry: CollectorRegistry) -> list[str]:
    names = set()
    for family in registry.collect():
        if family.name == "rockbreaker_frames_dropped":
            names.update(sample.labels["sensor"] for sample in family.samples)
    return sorted(names)
