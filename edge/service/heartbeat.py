"""Stage heartbeats: every long-lived thread beats while it makes progress, so the
supervisor can tell a stage that is busy from one that hangs."""

from __future__ import annotations

import threading
import time

from edge.health.checks import CheckResult, Level, TimestampCheck


class Heartbeats:
    """One staleness check per stage; `beat(stage)` from the stage's own thread."""

    def __init__(self, hang_s: float) -> None:
        self._hang_s = hang_s
        self._checks: dict[str, TimestampCheck] = {}
        self._lock = threading.Lock()

    def register(self, stage: str, now_s: float | None = None) -> None:
        with self._lock:
            check = TimestampCheck(f"stage {stage}", error_s=self._hang_s)
            check.update(time.monotonic() if now_s is None else now_s)
            self._checks[stage] = check

    def unregister(self, stage: str) -> None:
        with self._lock:
            self._checks.pop(stage, None)

    def beat(self, stage: str, now_s: float | None = None) -> None:
        check = self._checks.get(stage)
        if check is not None:
            check.update(time.monotonic() if now_s is None else now_s)

    @property
    def stages(self) -> list[str]:
        with self._lock:
            return list(self._checks)

    def results(self, now_s: float) -> list[CheckResult]:
        """Every registered stage's check (the operator's page lists them all)."""
        with self._lock:
            checks = list(self._checks.values())
        return [check.result(now_s) for check in checks]

    def hung(self, now_s: float) -> list[CheckResult]:
        """The stages silent for longer than the hang limit."""
        with self._lock:
            checks = list(self._checks.values())
        return [result for result in (check.result(now_s) for check in checks)
                if result.level == Level.ERROR]
