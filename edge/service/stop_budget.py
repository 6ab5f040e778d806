"""One time budget for every wait of a clean stop.

`App.stop` joins each thread and waits for a black box being written. Each wait
alone is bounded, but their sum is not: with a few threads stuck in a driver the
stop would outlast the unit's `TimeoutStopSec`, and systemd's SIGKILL would cut
the link's STOPPING frames and the sensors' close short. Every wait draws on one
budget instead; what is past it is logged and left to the process exit.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class StopBudget:
    def __init__(self, budget_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._end_s = clock() + budget_s

    def wait_s(self, most_s: float) -> float:
        """How long the next wait may take: at most `most_s`, never past the budget."""
        return max(0.0, min(most_s, self._end_s - self._clock()))
