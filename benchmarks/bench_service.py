"""Service benchmark: the whole loop with two simulated sensors and the geometric pipeline.

Reports the fraction of frame sets dropped for lack of time (formed but never
processed: overtaken by a newer one while a perception stage was busy), those
processed although past service.deadline_s (late), the mean time per stage and
the mean age of frames at hand-over and at pairing, frame-to-plan latency
percentiles (frame set timestamp = oldest frame's acquisition time, to the plan
decision; over the run, per --window, and over the plans made with break points:
those of frame sets the boom could take, `Plan.aimed`), the plans over the 100 ms
target and the seconds with most of them, and resident memory over time (the
service's, and its helper processes': the simulated station's render and physics
processes and the registration residual's worker, while they run).

    .venv/bin/python benchmarks/bench_service.py --duration 300 [--config FILE] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import threading
import time
from pathlib import Path

import numpy as np
from machine import describe_machine

from edge.config import load_config
from edge.metrics import DROP_REASONS, STAGES
from edge.service.app import App

#: the frame-to-plan p99 target (docs/operations.md)
TARGET_LATENCY_S = 0.1


def rss_mib(pid: int | str = "self") -> float:
    """Resident set size of a process (this one by default) from /proc/PID/status."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status")


#: the service's helper processes, by their multiprocessing names
HELPERS = ("sim-station", "sim-physics", "registration-residual")


def helper_rss_mib() -> dict[str, float]:
    """Resident set size of each of the service's helper processes that is running."""
    sizes = {}
    for child in multiprocessing.active_children():
        if child.name in HELPERS and child.pid is not None:
            try:
                sizes[child.name] = rss_mib(child.pid)
            except (OSError, RuntimeError):
                continue  # ended meanwhile
    return sizes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="site config (default: built-in)")
    parser.add_argument("--duration", type=float, default=180.0, help="seconds to run")
    parser.add_argument("--sample", type=float, default=10.0, help="RSS sample period, s")
    parser.add_argument("--window", type=float, default=300.0,
                        help="latency percentiles also per window of this many seconds")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args()
    config = load_config(args.config)
    fastest_hz = max((sensor.rate_hz for sensor in config.sensors.values()), default=30.0)
    record = PlanRecord(int(args.duration * fastest_hz * 1.1) + 1000)

    def on_plan(_frame_set, plan, latency_s: float) -> None:
        record.add(time.monotonic() - start, latency_s, plan.aimed)

    app = App(config, environ={}, on_plan=on_plan)
    start = time.monotonic()
    app.start()
    rss: list[tuple[float, float]] = []
    helpers_rss: dict[str, list[tuple[float, float]]] = {name: [] for name in HELPERS}

    def sample(elapsed_s: float) -> None:
        rss.append((round(elapsed_s, 1), round(rss_mib(), 1)))
        for name, mib in helper_rss_mib().items():
            helpers_rss[name].append((round(elapsed_s, 1), round(mib, 1)))

    while (elapsed := time.monotonic() - start) < args.duration:
        sample(elapsed)
        time.sleep(min(args.sample, max(0.0, args.duration - elapsed)))
    sample(time.monotonic() - start)
    app.stop()
    registry = app.metrics.registry
    formed = registry.get_sample_value("rockbreaker_frame_sets_total") or 0.0
    processed = registry.get_sample_value("rockbreaker_frame_sets_processed_total") or 0.0
    frames = {name: registry.get_sample_value("rockbreaker_frames_total", {"sensor": name})
              for name in app.names}
    drops = {}
    for name in app.names:
        for reason in DROP_REASONS:
            value = registry.get_sample_value("rockbreaker_frames_dropped_total",
                                              {"sensor": name, "reason": reason})
            if value:
                drops[f"{name}/{reason}"] = value
    stage_ms = {}
    for stage in STAGES:
        count = registry.get_sample_value("rockbreaker_pipeline_latency_seconds_count",
                                          {"stage": stage}) or 0
        total = registry.get_sample_value("rockbreaker_pipeline_latency_seconds_sum",
                                          {"stage": stage}) or 0
        stage_ms[stage] = round(1000 * total / count, 1) if count else None
    planned_at_s, lat, aimed = record.filled()
    if not lat.size:
        lat, aimed = np.array([np.nan]), np.array([True])
    warm = [m for t, m in rss if t >= min(60.0, args.duration / 3)]
    result = {
        "machine": describe_machine(),
        "duration_s": args.duration,
        "sensors": {name: s.rate_hz for name, s in config.sensors.items()},
        "frames": frames,
        "frame_sets_formed": formed,
        "frame_sets_processed": processed,
        "dropped_for_lack_of_time": round(1 - processed / formed, 4) if formed else None,
        "processed_late": registry.get_sample_value("rockbreaker_frame_sets_late_total"),
        "latency_ms": _percentiles(lat),
        "latency_ms_aimed": _percentiles(lat[aimed]),
        "plans_aimed": int(aimed.sum()),
        "latency_ms_by_window": _by_window(planned_at_s, lat, args.window),
        "plans_over_target": int((lat > TARGET_LATENCY_S).sum()),
        "max_latency_at_s": round(float(planned_at_s[np.argmax(lat)]), 1) if planned_at_s.size
        else None,
        "seconds_with_most_plans_over_target": _slowest_seconds(planned_at_s, lat),
        "stage_mean_ms": stage_ms,
        "drops": drops,
        "plans_sent": registry.get_sample_value("rockbreaker_plans_sent_total"),
        "targets_sent": registry.get_sample_value("rockbreaker_targets_sent_total"),
        "rss_mib": rss,
        "rss_growth_after_warmup_mib": round(max(warm) - min(warm), 1) if warm else None,
        "plan_record_grew": record.grown,
        "station_rss_mib": helpers_rss["sim-station"],
        "physics_rss_mib": helpers_rss["sim-physics"],
        "residual_worker_rss_mib": helpers_rss["registration-residual"],
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


class PlanRecord:
    """Each plan's (seconds since start, frame-to-plan latency, whether it was aimed), in
    arrays filled in place: written before the run, so the record's own memory is
    resident from the start and does not show as growth of the service's (a list of
    floats grew by 3.4 MB in 30 minutes). Past its capacity it grows, and says so in
    the figures."""

    def __init__(self, capacity: int) -> None:
        self.at_s = np.full(capacity, np.nan)
        self.latency_s = np.full(capacity, np.nan)
        self.aimed = np.zeros(capacity, dtype=bool)
        self.grown = False
        self._count = 0
        self._lock = threading.Lock()

    def add(self, at_s: float, latency_s: float, aimed: bool) -> None:
        with self._lock:
            if self._count == len(self.at_s):
                self.at_s = np.concatenate([self.at_s, np.full(len(self.at_s), np.nan)])
                self.latency_s = np.concatenate([self.latency_s,
                                                 np.full(len(self.latency_s), np.nan)])
                self.aimed = np.concatenate([self.aimed, np.zeros(len(self.aimed), bool)])
                self.grown = True
            self.at_s[self._count] = at_s
            self.latency_s[self._count] = latency_s
            self.aimed[self._count] = aimed
            self._count += 1

    def filled(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with self._lock:
            count = self._count
            return (self.at_s[:count].copy(), self.latency_s[:count].copy(),
                    self.aimed[:count].copy())


def _percentiles(latency_s: np.ndarray) -> dict[str, float | None]:
    """p50 / p99 / max in milliseconds (None without plans)."""
    if not latency_s.size:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": round(float(np.percentile(latency_s, 50)) * 1000, 1),
            "p99": round(float(np.percentile(latency_s, 99)) * 1000, 1),
            "max": round(float(latency_s.max()) * 1000, 1)}


def _by_window(at_s: np.ndarray, latency_s: np.ndarray, window_s: float) -> list[dict]:
    """p50 / p99 of the frame sets planned in each window: a tail that comes in episodes
    (heavy piles, a busy boom) shows in some windows, not in all."""
    rows = []
    for start_s in np.arange(0.0, float(at_s.max()) if at_s.size else 0.0, window_s):
        inside = latency_s[(at_s >= start_s) & (at_s < start_s + window_s)]
        if inside.size:
            rows.append({"from_s": round(float(start_s)), "frame_sets": int(inside.size),
                         "p50": round(float(np.percentile(inside, 50)) * 1000, 1),
                         "p99": round(float(np.percentile(inside, 99)) * 1000, 1)})
    return rows


def _slowest_seconds(at_s: np.ndarray, latency_s: np.ndarray, count: int = 5) -> list[dict]:
    """The seconds of the run with the most plans over the target, and their worst
    latency: whether the 1 % the p99 allows goes to stalls of seconds or is spread."""
    slow = latency_s > TARGET_LATENCY_S
    seconds = np.floor(at_s[slow]).astype(np.int64)
    if not seconds.size:
        return []
    present, counts = np.unique(seconds, return_counts=True)
    rows = []
    for index in np.argsort(-counts, kind="stable")[:count]:
        inside = latency_s[slow][seconds == present[index]]
        rows.append({"second": int(present[index]), "plans_over_target": int(counts[index]),
                     "max_ms": round(float(inside.max()) * 1000, 1)})
    return rows


if __name__ == "__main__":
    main()
