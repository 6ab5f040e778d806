"""The machine a benchmark ran on, for the figures the docs quote: one line (CPU, cores,
load) and, where runs on different machines must be told apart, its identity.

The benchmarks run as scripts (`python benchmarks/bench_X.py`), so this module
is imported from the script's own directory.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def cpu_signature() -> str | None:
    """The first processor's family, model, stepping and microcode from /proc/cpuinfo:
    what tells CPU generations (and a host's firmware) apart where the model string is
    masked ("AMD EPYC"); None if unknown."""
    keys = ("cpu family", "model", "stepping", "microcode")
    found: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in keys and key.strip() not in found:
                found[key.strip()] = value.strip()
            if not line.strip() and found:
                break
    except OSError:
        return None
    return " ".join(f"{key.replace('cpu ', '')} {found[key]}" for key in keys
                    if key in found) or None


def describe_machine() -> str:
    """CPU model, core count and load average: the noisy 2-core machines need all three."""
    load = " ".join(f"{value:.1f}" for value in os.getloadavg())
    return f"{cpu_model()}, {os.cpu_count()} CPUs, load average {load}"


def _first_line(path: str) -> str | None:
    try:
        return Path(path).read_text().strip() or None
    except OSError:
        return None


def boot_time_utc() -> str | None:
    """When the kernel booted (/proc/stat's btime), as UTC ISO 8601; None if unknown."""
    try:
        for line in Path("/proc/stat").read_text().splitlines():
            if line.startswith("btime "):
                return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(int(line.split()[1])))
    except OSError:
        pass
    return None


def machine_identity() -> dict[str, str | int | None]:
    """What tells one machine (or one boot of it) from another: the CPU model string, its
    signature (`cpu_signature`) and core count, the kernel release, /etc/machine-id
    (fixed per installed system: two runs with different ids ran on different systems,
    equal ids on the same one or on clones of one image) and the kernel's boot id with
    the boot time (new at every boot). The model string alone cannot: the development
    VMs all report the same one. None where a file is missing (a container may lack
    /etc/machine-id)."""
    return {"cpu_model": cpu_model(), "cpu_signature": cpu_signature(), "cpus": os.cpu_count(),
            "kernel": platform.release(),
            "machine_id": _first_line("/etc/machine-id"),
            "boot_id": _first_line("/proc/sys/kernel/random/boot_id"),
            "booted": boot_time_utc()}
