"""One line naming the machine a benchmark ran on, for the figures the docs quote.

The benchmarks run as scripts (`python benchmarks/bench_X.py`), so this module
is imported from the script's own directory.
"""

from __future__ import annotations

import os
from pathlib import Path


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def describe_machine() -> str:
    """CPU model, core count and load average: the noisy 2-core machines need all three."""
    load = " ".join(f"{value:.1f}" for value in os.getloadavg())
    return f"{cpu_model()}, {os.cpu_count()} CPUs, load average {load}"
