"""Bounded soak: the default config (two 30 fps sim sensors) for a minute,
resident memory sampled from /proc/self/status must stay flat after warm-up."""

from __future__ import annotations

import time
from pathlib import Path

from test_service_faults import counter, running, service_config

from edge.model import ServiceState

WARMUP_S = 20.0
SOAK_S = 60.0
SAMPLE_S = 5.0
#: allowed rise of the RSS floor from the first to the last third after warm-up; the floor
#: (not the peak) because a new simulated load briefly holds a second raycasting scene
GROWTH_LIMIT_MIB = 30.0


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def test_soak_keeps_resident_memory_flat_and_the_loop_alive(tmp_path: Path) -> None:
    config = service_config(tmp_path, rate_hz=30.0)
    samples: list[tuple[float, float]] = []
    frames: list[float] = []
    with running(config) as (app, bus):
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < SOAK_S:
            samples.append((elapsed, rss_mib()))
            frames.append(sum(counter(app, "rockbreaker_frames_total", sensor=name)
                              for name in app.names))
            time.sleep(SAMPLE_S)
        processed = counter(app, "rockbreaker_frame_sets_processed_total")
        stalls = sum(counter(app, "rockbreaker_stage_stalls_total", stage=stage)
                     for stage in app.heartbeats.stages)
        state = bus.last_state()
    after_warmup = [mib for t, mib in samples if t >= WARMUP_S]
    third = max(1, len(after_warmup) // 3)
    growth = min(after_warmup[-third:]) - min(after_warmup[:third])
    assert growth < GROWTH_LIMIT_MIB, f"RSS grew {growth:.0f} MiB: {samples}"
    # the sensors kept streaming to the end (the rate itself depends on the machine's load)
    assert frames[-1] - frames[-2] > SAMPLE_S * 2
    assert processed > 10
    assert stalls == 0
    assert state in (ServiceState.OK, ServiceState.DEGRADED)
