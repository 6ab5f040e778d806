"""Facts about processes read from /proc: the service's spawned helpers, their
niceness and resident memory (for the tests of the helper processes and the soak)."""

from __future__ import annotations

import os
from pathlib import Path


def _stat_fields(pid: int) -> list[str]:
    """/proc/PID/stat after the command name: [0] state, [1] parent, [16] niceness."""
    return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1]).split()


def spawned_children(parent_pid: int) -> list[int]:
    """Processes that `parent_pid` started with multiprocessing's spawn (not its resource
    tracker)."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            if (int(_stat_fields(int(proc.name))[1]) == parent_pid
                    and b"spawn_main" in (proc / "cmdline").read_bytes()):
                found.append(int(proc.name))
        except OSError:
            continue  # ended meanwhile
    return found


def live_children(parent_pid: int) -> dict[int, str]:
    """The running (not yet ended) child processes of `parent_pid` other than
    multiprocessing's resource tracker (one per interpreter, by design), by pid: their
    command lines. Read before and after every test, so only the children's command lines
    are read."""
    found = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            fields = _stat_fields(int(name))
            if int(fields[1]) != parent_pid or fields[0] == "Z":
                continue
            command = Path(f"/proc/{name}/cmdline").read_bytes().replace(
                b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue  # ended meanwhile
        if "resource_tracker" not in command:
            found[int(name)] = command
    return found


def niceness(pid: int) -> int:
    return int(_stat_fields(pid)[16])


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS in /proc/{pid}/status")
