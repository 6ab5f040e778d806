"""What the operator's page costs the loop: frame-to-plan latency with and without open
pages, in one service run.

One service (replay-driven by default, the production-like case of
bench_service: a recording of simulated piles, both sensors preloaded at 30 Hz)
runs through alternating passes of `--duration` seconds: no page open, then
`--pages` pages, `--pairs` times. `--client chromium` opens real pages in
headless Chromium (Debian's chromium and chromium-driver, through selenium):
the browser then renders on the service's two cores, which a control-room
screen does not. `--client poller` makes the page's requests from a separate
process instead (plan and health every 0.4 s, the height map when the frame
changes): the server's own cost, as when the page is viewed from elsewhere.
Per pass: plans, p50 / p99 frame-to-plan latency, the page's updates seen (its
frame id changing); then the medians over the pairs and the with / without
ratios.

    .venv/bin/python benchmarks/bench_ui.py [--duration 60] [--pairs 3] [--pages 2]
        [--client chromium|poller] [--mode replay|sim] [--results DIR | --no-results]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from bench_service import commit, ensure_recording, replay_config
from bench_service import parse_args as service_args
from machine import describe_machine

from edge.config import load_config
from edge.service.app import App

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser_support import open_chromium  # noqa: E402  (the page test's browser)

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def open_page(url: str, profile_dir: Path):
    driver = open_chromium(profile_dir)
    driver.get(url)
    return driver

def frame_shown(driver) -> str | None:
    return driver.execute_script("return document.body.dataset.frameId || null")


POLLER = """
import json, sys, time, urllib.request
url, period_s = sys.argv[1], float(sys.argv[2])
shown = None
while True:
    plan = json.load(urllib.request.urlopen(url + "api/plan", timeout=10))
    urllib.request.urlopen(url + "api/health", timeout=10).read()
    if plan["frame_id"] is not None and plan["frame_id"] != shown:
        shown = plan["frame_id"]
        urllib.request.urlopen(url + f"api/view.png?layer=height&frame={shown}", timeout=10).read()
        print(shown, flush=True)
    time.sleep(period_s)
"""


class Poller:
    """The page's requests, from a process of its own (no browser rendering)."""

    def __init__(self, url: str) -> None:
        self._process = subprocess.Popen([sys.executable, "-c", POLLER, url, "0.4"],
                                         stdout=subprocess.PIPE, text=True)
        self._frames: set[str] = set()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self._process.stdout:
            self._frames.add(line.strip())

    def frames(self) -> set[str]:
        return set(self._frames)

    def quit(self) -> None:
        self._process.terminate()
        self._process.wait(10)


def run(args: argparse.Namespace) -> dict:
    config = load_config(args.config)
    recording = None
    if args.mode == "replay":
        recording_args = service_args(["--scenes", "4", "--frames-per-scene", "15"])
        recording = ensure_recording(recording_args)
        config = replay_config(config, recording, recording_args)
    config = config.model_copy(update={
        "metrics": config.metrics.model_copy(update={"port": 0}),
        "ui": config.ui.model_copy(update={"port": 0})})
    latencies: list[list[float]] = []

    def on_plan(_frame_set, _plan, latency_s: float) -> None:
        if latencies:
            latencies[-1].append(latency_s)

    app = App(config, environ={}, on_plan=on_plan)
    app.start()
    passes = []
    try:
        if not app.first_set_done.wait(120.0):
            raise SystemExit("bench_ui: no frame set within 120 s")
        time.sleep(args.settle)
        url = f"http://127.0.0.1:{app.ui.port}/"
        for pair in range(args.pairs):
            for pages in (0, args.pages):
                if args.client == "chromium":
                    drivers = [open_page(url, Path(tempfile.mkdtemp(prefix="bench-ui-")))
                               for _ in range(pages)]
                else:
                    drivers = [Poller(url) for _ in range(pages)]
                try:
                    time.sleep(2.0 if pages else 0.0)  # pages loaded and polling
                    latencies.append([])
                    seen = [set() for _ in drivers]
                    end_s = time.monotonic() + args.duration
                    while time.monotonic() < end_s:
                        for shown, driver in zip(seen, drivers, strict=True):
                            if isinstance(driver, Poller):
                                shown.update(driver.frames())
                            else:
                                shown.add(frame_shown(driver))
                        time.sleep(0.5)
                    held = np.array(latencies[-1])
                    latencies.append([])  # plans between passes count for none
                finally:
                    for driver in drivers:
                        driver.quit()
                p50, p99 = (np.percentile(held, [50, 99]) * 1e3) if len(held) else (None, None)
                passes.append({"pair": pair, "pages": pages, "plans": int(len(held)),
                               "p50_ms": None if p50 is None else round(float(p50), 1),
                               "p99_ms": None if p99 is None else round(float(p99), 1),
                               "page_updates_seen": [len(s - {None}) for s in seen]})
                print(json.dumps(passes[-1]), flush=True)
    finally:
        app.stop()
        if recording is not None:
            shutil.rmtree(recording, ignore_errors=True)
    ratios = {}
    for key in ("p50_ms", "p99_ms"):
        without = [p[key] for p in passes if p["pages"] == 0 and p[key] is not None]
        with_pages = [p[key] for p in passes if p["pages"] and p[key] is not None]
        if without and with_pages:
            ratios[key] = {"without": float(np.median(without)),
                           "with": float(np.median(with_pages)),
                           "ratio": round(float(np.median(with_pages) / np.median(without)), 3)}
    return {"mode": args.mode, "client": args.client, "duration_s": args.duration,
            "pages": args.pages,
            "passes": passes, "medians": ratios}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=("replay", "sim"), default="replay")
    parser.add_argument("--config", default=None)
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per pass")
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--pages", type=int, default=2)
    parser.add_argument("--client", choices=("chromium", "poller"), default="chromium")
    parser.add_argument("--settle", type=float, default=10.0, help="seconds before the first")
    parser.add_argument("--results", type=Path, default=RESULTS_DIR)
    parser.add_argument("--no-results", action="store_true")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    started = datetime.now(UTC)
    result = {"benchmark": "bench_ui", "commit": commit(), "machine": describe_machine(),
              "started": started.isoformat(timespec="seconds"), **run(args)}
    print(json.dumps(result["medians"], indent=2))
    if not args.no_results:
        args.results.mkdir(parents=True, exist_ok=True)
        path = args.results / f"ui-{args.client}-{started.strftime('%Y%m%dT%H%M%SZ')}.json"
        path.write_text(json.dumps(result, indent=2) + "\n")
        print(f"written {path}")


if __name__ == "__main__":
    main()
