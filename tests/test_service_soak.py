"""Bounded soak: `edge run` on the default config (two 30 fps sim sensors, geometric
pipeline, virtual CAN) as the unit runs it (MALLOC_ARENA_MAX=1); its resident memory and
its helper processes', read from /proc/PID/status, must stay flat after a warm-up. Both
the warm-up and the span checked after it are counted in frame sets processed as well as
in seconds: a leak grows with the sets the loop processes, and so does the allocator's
high-water mark while it settles, so on a loaded machine, where the loop processes a few
sets a second instead of 30, a warm-up of seconds alone ended before the mark settled
(the floor rose 30.2 MiB against the 30 allowed). A leak of the loop's size (a cloud of
tens of thousands of points, about 0.5 MiB, per frame set) still shows: at least
SPAN_SETS of them exceed the bound. The slow drift a 30-minute run would show is
benchmarks/bench_service.py's to measure.

The scene is held still (no simulated strikes, no new loads): every new load makes the
simulator and Open3D build differently sized scenes and trees, which raises the
allocator's high-water mark over the first loads and would hide a leak of the loop
itself (docs/operations.md has both measurements)."""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from process_support import rss_mib, spawned_children

ROOT = Path(__file__).resolve().parent.parent
#: the service's warm-up, from its first frame set processed, at least WARMUP_S and
#: WARMUP_SETS more sets (perception's allocations reach their high-water mark over the
#: first sets; on a loaded machine the first set comes tens of seconds after start), and
#: the span sampled after it, at least SPAN_S and SPAN_SETS sets
WARMUP_S = 15.0
WARMUP_SETS = 100
SPAN_S = 30.0
SPAN_SETS = 150
SAMPLE_S = 3.0
#: the residual worker starts with the first residual and imports Open3D: its floor counts
#: from the first residual reported, over at least this span (later residuals every 5 s)
HELPERS_SPAN_S = 24.0
#: for the first frame set and the first residual (idle priority) on a loaded machine
FIRST_DEADLINE_S = 180.0
#: for the whole soak: the warm-up's and the span's frame sets at one or two sets a second
SOAK_DEADLINE_S = 600.0
#: allowed rise of the RSS floor (not the peak: allocator noise) from the first to the last
#: third after warm-up; measured on a still scene: about +11 MiB in 100 s
GROWTH_LIMIT_MIB = 30.0


def children_rss_mib(pid: int) -> float:
    """Summed RSS of the service's spawned helper processes: the simulated station's two
    and the registration residual's worker."""
    total = 0.0
    for child in spawned_children(pid):
        try:
            total += rss_mib(child)
        except (OSError, AssertionError):
            continue  # ended meanwhile (a zombie has no VmRSS)
    return total


def floor_growth_mib(samples: list[tuple[float, float]], warmup_s: float) -> float:
    """Rise of the RSS floor from the first to the last third after warm-up."""
    after_warmup = [mib for t, mib in samples if t >= warmup_s]
    third = max(1, len(after_warmup) // 3)
    return min(after_warmup[-third:]) - min(after_warmup[:third])


def high_water_growth_mib(samples: list[tuple[float, float]], since_s: float) -> float:
    """Rise of the high-water mark of the last third after `since_s` over all before it,
    the last third's single highest sample left out. For the helpers, whose residual
    worker frees its cloud between residuals: a floor over a third catches a trough or
    not by where the 3-s samples fall against the 5-s computations (a loaded machine
    stretches them), while a leak raises every peak. One sample that caught a
    computation at its transient top is not a leak (seen in a clean clone's suite: +38
    MiB for one sample, back to the floor at the next), so the second highest counts."""
    after = [mib for t, mib in samples if t >= since_s]
    third = max(2, len(after) // 3)
    return sorted(after[-third:])[-2] - max(after[:-third])


def sample(url: str, name: str) -> float:
    text = urllib.request.urlopen(url, timeout=5).read().decode()
    return sum(float(value) for value in
               re.findall(rf"^{name}(?:{{[^}}]*}})? (\S+)$", text, flags=re.M))


def test_soak_keeps_resident_memory_flat_and_the_loop_alive(tmp_path: Path) -> None:
    site = tmp_path / "site.toml"
    # the registration residual every 5 s: its first full-resolution computation sets
    # the helpers' high-water mark, the later ones must not grow it
    site.write_text('[metrics]\nport = 0\nregistration_interval_s = 5.0\n[ui]\nport = 0\n'
                    '[can]\nchannel = "soak"\n'
                    '[boom_sim]\nenabled = false\n[sim]\nload_interval_s = 1000000.0\n'
                    # the heap reserve's one step before the warm-up ends, not in the span
                    '[service]\nheap_reserve_after_s = 1.0\n')
    env = {**os.environ, "MALLOC_ARENA_MAX": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "edge", "run", "--config", str(site)],
                            cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    stderr: list[str] = []
    threading.Thread(target=lambda: stderr.extend(proc.stderr), daemon=True).start()
    samples: list[tuple[float, float]] = []
    helpers: list[tuple[float, float]] = []
    frames: list[float] = []
    try:
        deadline = time.monotonic() + 30.0
        while not (ports := [m.group(1) for line in list(stderr)
                             if (m := re.search(r"metrics on http://127\.0\.0\.1:(\d+)/",
                                                line))]):
            assert proc.poll() is None and time.monotonic() < deadline, "".join(stderr)
            time.sleep(0.1)
        url = f"http://127.0.0.1:{ports[0]}/metrics"
        start = time.monotonic()
        first_set_s = first_residual_s = None
        warm: tuple[float, float] | None = None  # (s, sets processed) at the warm-up's end
        while True:
            elapsed = time.monotonic() - start
            assert proc.poll() is None, "".join(stderr)
            samples.append((elapsed, rss_mib(proc.pid)))
            helpers.append((elapsed, children_rss_mib(proc.pid)))
            frames.append(sample(url, "rockbreaker_frames_total"))
            processed = sample(url, "rockbreaker_frame_sets_processed_total")
            if first_set_s is None and processed:
                first_set_s = elapsed
            if warm is None and first_set_s is not None and (
                    elapsed >= first_set_s + WARMUP_S and processed >= WARMUP_SETS):
                warm = (elapsed, processed)
            if first_residual_s is None and math.isfinite(
                    sample(url, "rockbreaker_registration_rmse_meters")):
                first_residual_s = elapsed
            if (warm is not None and elapsed >= warm[0] + SPAN_S
                    and processed >= warm[1] + SPAN_SETS
                    and first_residual_s is not None
                    and elapsed >= first_residual_s + HELPERS_SPAN_S):
                break
            started = first_set_s is not None and first_residual_s is not None
            assert started or elapsed < FIRST_DEADLINE_S, \
                "no frame set or no residual: " + "".join(stderr)
            assert elapsed < SOAK_DEADLINE_S, \
                f"{processed:.0f} frame sets processed in {elapsed:.0f} s: " + "".join(stderr)
            time.sleep(SAMPLE_S)
        stalls = sample(url, "rockbreaker_stage_stalls_total")
        residual_m = sample(url, "rockbreaker_registration_rmse_meters")
        proc.send_signal(signal.SIGTERM)
        status = proc.wait(timeout=120.0)  # a stop on a loaded machine: its station's ends
    finally:
        if proc.poll() is None:
            proc.kill()
    assert status == 0, "".join(stderr)
    growth = floor_growth_mib(samples, warm[0])
    assert growth < GROWTH_LIMIT_MIB, f"RSS floor rose {growth:.0f} MiB: {samples}"
    assert all(mib > 0 for t, mib in helpers if t >= first_set_s), helpers  # the station
    growth = high_water_growth_mib(helpers, first_residual_s)
    assert growth < GROWTH_LIMIT_MIB, f"helpers' RSS peak rose {growth:.0f} MiB: {helpers}"
    # the residual worker answered (the two sensors' noise, not misalignment)
    assert 0.0 < residual_m < 0.02
    # the sensors kept streaming to the end (the rate itself depends on the machine's load)
    assert frames[-1] - frames[-2] > SAMPLE_S * 2
    assert stalls == 0
