"""Replay benchmark: what delivering a recording costs, read from disk and preloaded.

Both sensors of a recording are replayed at rate_hz (30) on the shared trigger grid,
one reading thread each as the service's acquisition threads read them, with
nothing else to do: per way, each sensor's delivered rate, the CPU seconds its
thread spent per delivered frame, the delay from a frame's trigger to its
delivery (p50 / p99), the decoding time at start and the memory held. From disk,
every frame's `.npz` is decompressed when due, on the service's cores; preloaded
(`preload = true`), every frame is decoded once at start.

    .venv/bin/python benchmarks/bench_replay.py --recording DIR [--duration 20] [--json OUT]

DIR: a recording (bench_service.py --recording DIR makes one from the simulator).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import numpy as np
from machine import describe_machine

from drivers.recording import read_meta
from drivers.replay import ReplaySensor
from edge.config import Config


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def replay_way(recording: Path, preload: bool, duration_s: float, rate_hz: float) -> dict:
    names = sorted(read_meta(recording).sensors)
    offsets = {name: index * 0.001 for index, name in enumerate(names)}
    config = Config.model_validate({"sensors": {name: {
        "driver": "replay", "path": str(recording), "preload": preload, "loop": True,
        "replay_pace": "rate_hz", "rate_hz": rate_hz, "sync_offset_s": offsets[name]}
        for name in names}})
    before_mib = rss_mib()
    start = time.monotonic()
    built = time.perf_counter()
    sensors = {name: ReplaySensor(name, config.sensors[name], epoch_s=start)
               for name in names}
    decode_s = time.perf_counter() - built
    held_mib = rss_mib() - before_mib
    results: dict[str, dict] = {}

    def read(name: str) -> None:
        sensor = sensors[name]
        sensor.open()
        delays, cpu0 = [], time.thread_time()
        began = time.monotonic()
        while time.monotonic() - began < duration_s:
            frame = sensor.read(1.0)
            delays.append(time.monotonic() - frame.timestamp_s)
        cpu_s = time.thread_time() - cpu0
        elapsed = time.monotonic() - began
        sensor.close()
        delay_ms = 1000 * np.array(delays)
        results[name] = {"delivered_hz": round(len(delays) / elapsed, 1),
                         "cpu_ms_per_frame": round(1000 * cpu_s / len(delays), 2),
                         "trigger_to_delivery_ms": {
                             "p50": round(float(np.percentile(delay_ms, 50)), 2),
                             "p99": round(float(np.percentile(delay_ms, 99)), 2)}}

    threads = [threading.Thread(target=read, args=(name,), name=f"read-{name}")
               for name in names]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return {"preload": preload, "decode_at_start_s": round(decode_s, 2),
            "held_mib": round(held_mib, 1), "sensors": results}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", type=Path, required=True)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per way")
    parser.add_argument("--rate", type=float, default=30.0, help="rate_hz of each sensor")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    result = {"machine": describe_machine(), "recording": str(args.recording),
              "rate_hz": args.rate,
              "ways": [replay_way(args.recording, preload, args.duration, args.rate)
                       for preload in (False, True)]}
    result["machine_at_end"] = describe_machine()
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
