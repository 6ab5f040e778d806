"""Named health checks in the style of ROS diagnostics: each answers OK / WARN / ERROR
with a one-line reason, so the supervisor, the log and the metrics say the same thing."""

from __future__ import annotations

import collections
import enum
import threading
from dataclasses import dataclass, field


class Level(enum.IntEnum):
    OK = 0
    WARN = 1
    ERROR = 2


@dataclass(frozen=True, slots=True)
class CheckResult:
    name: str
    level: Level
    message: str
    values: dict[str, float] = field(default_factory=dict)


class FrequencyCheck:
    """Rate of events (frames, frame sets, plans) over a sliding window against limits.

    Below `min_hz` (or above `max_hz`) by the `tolerance` fraction is WARN; no
    event in the whole window is ERROR.
    """

    def __init__(self, name: str, min_hz: float, max_hz: float | None = None,
                 window_s: float = 2.0, tolerance: float = 0.1) -> None:
        self.name = name
        self.min_hz = min_hz
        self.max_hz = max_hz
        self.window_s = window_s
        self.tolerance = tolerance
        self._stamps: collections.deque[float] = collections.deque()
        self._lock = threading.Lock()

    def tick(self, now_s: float) -> None:
        with self._lock:
            self._stamps.append(now_s)
            self._trim(now_s)

    def rate_hz(self, now_s: float) -> float:
        with self._lock:
            self._trim(now_s)
            return len(self._stamps) / self.window_s

    def result(self, now_s: float) -> CheckResult:
        rate = self.rate_hz(now_s)
        values = {"rate_hz": rate}
        if rate == 0.0:
            return CheckResult(self.name, Level.ERROR, f"no events in {self.window_s:g} s", values)
        if rate < self.min_hz * (1 - self.tolerance):
            return CheckResult(self.name, Level.WARN,
                               f"{rate:.1f} Hz below {self.min_hz:g} Hz", values)
        if self.max_hz is not None and rate > self.max_hz * (1 + self.tolerance):
            return CheckResult(self.name, Level.WARN,
                               f"{rate:.1f} Hz above {self.max_hz:g} Hz", values)
        return CheckResult(self.name, Level.OK, f"{rate:.1f} Hz", values)

    def _trim(self, now_s: float) -> None:
        while self._stamps and self._stamps[0] < now_s - self.window_s:
            self._stamps.popleft()


class TimestampCheck:
    """Staleness of the newest event: older than `warn_s` is WARN, than `error_s` ERROR.

    Used for sensor liveness (newest frame) and stage heartbeats (a hung stage
    stops beating while it is stuck).
    """

    def __init__(self, name: str, error_s: float, warn_s: float | None = None) -> None:
        self.name = name
        self.error_s = error_s
        self.warn_s = error_s / 2 if warn_s is None else warn_s
        self._last_s: float | None = None
        self._lock = threading.Lock()

    def update(self, stamp_s: float) -> None:
        with self._lock:
            if self._last_s is None or stamp_s > self._last_s:
                self._last_s = stamp_s

    @property
    def last_s(self) -> float | None:
        return self._last_s

    def age_s(self, now_s: float) -> float | None:
        last = self._last_s
        return None if last is None else max(0.0, now_s - last)

    def result(self, now_s: float) -> CheckResult:
        age = self.age_s(now_s)
        if age is None:
            return CheckResult(self.name, Level.ERROR, "never seen")
        values = {"age_s": age}
        if age > self.error_s:
            return CheckResult(self.name, Level.ERROR, f"silent for {age:.1f} s", values)
        if age > self.warn_s:
            return CheckResult(self.name, Level.WARN, f"silent for {age:.1f} s", values)
        return CheckResult(self.name, Level.OK, f"{age * 1000:.0f} ms ago", values)


#: the blaze's TemperatureState values; at Error the camera stops until it cools
TEMPERATURE_LEVELS: dict[str, Level] = {"Ok": Level.OK, "Critical": Level.WARN,
                                        "Error": Level.ERROR}


def temperature_check(name: str, state: str | None) -> CheckResult:
    """The sensor's reported temperature state; sensors that report none are OK."""
    if state is None:
        return CheckResult(name, Level.OK, "temperature not reported")
    level = TEMPERATURE_LEVELS.get(state)
    if level is None:
        return CheckResult(name, Level.WARN, f"unknown temperature state {state!r}")
    return CheckResult(name, level, f"temperature {state}")


def worst(results: list[CheckResult]) -> Level:
    """The most severe level among `results` (OK when there are none)."""
    return max((result.level for result in results), default=Level.OK)
