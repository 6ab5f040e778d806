"""The shipped BEV model: loaded without PyTorch, `edge detect --pipeline bev` on a
simulated scene (and `--dataset bev` auto-labels), `edge run` with `bev`."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import open3d as o3d
from bev_dataset_support import check_dataset
from service_support import PROCESS_STARTUP_S

from edge.cli import main

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_CARD = ROOT / "edge" / "models" / "bev.card.json"


def test_detect_bev_on_a_simulated_scene_names_its_model_and_finds_the_rocks(
        simulated_scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    ply = simulated_scene / "scene_0000.ply"
    assert main(["detect", str(ply), str(simulated_scene / "scene_0000"), "--pipeline", "bev",
                 "--out", str(out), "--dataset", "bev"]) == 0
    card = json.loads(SHIPPED_CARD.read_text())
    plan = json.loads((out / "scene_0000.json").read_text())
    assert plan["pipeline"] == "bev"
    assert plan["model"] == {"name": card["name"], "sha256": card["sha256"], "format": "edge"}
    assert {"bev_projection", "inference", "mapping"} <= set(plan["timing_ms"])
    points = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
    labels = np.load(out / "scene_0000.labels.npy")
    assert labels.shape == (len(points),) and labels.max() == len(plan["rocks"]) - 1
    truth = np.load(simulated_scene / "scene_0000.labels.npy")
    document = json.loads((simulated_scene / "scene_0000.json").read_text())
    boulders = [rock["id"] for rock in document["rocks"]
                if not rock["gravel"] and rock["n_points"] > 2000]
    assert boulders
    for boulder in boulders:  # each big boulder is mostly one rock of the plan
        mine = labels[truth == boulder]
        found = np.bincount(mine[mine >= 0]).max() if (mine >= 0).any() else 0
        assert found > 0.8 * len(mine)
    # the recording's frame set also went through, and both became auto-labelled samples
    assert (out / "scene_0000_000000.json").is_file()
    check_dataset(out, 2)


def test_edge_run_with_the_bev_pipeline_plans_and_exports_its_model(tmp_path: Path) -> None:
    site = tmp_path / "site.toml"
    site.write_text('[metrics]\nport = 0\n[ui]\nenabled = false\n[pipeline]\nname = "bev"\n')
    proc = subprocess.Popen([sys.executable, "-m", "edge", "run", "--config", str(site),
                             "--duration", str(2 * PROCESS_STARTUP_S)], cwd=ROOT,
                            stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "NOTIFY_SOCKET": ""})
    lines: list[str] = []
    try:
        deadline = time.monotonic() + PROCESS_STARTUP_S  # ends early; SIGTERM ends the run
        port = None
        while port is None:
            assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)
            line = proc.stderr.readline()
            lines.append(line)
            if m := re.search(r"metrics on http://127\.0\.0\.1:(\d+)/", line):
                port = int(m.group(1))
        threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True).start()
        card = json.loads(SHIPPED_CARD.read_text())
        text = ""
        while not re.search(r"^rockbreaker_frame_sets_processed_total [1-9]", text, re.M):
            assert time.monotonic() < deadline, "no frame set processed:\n" + "".join(lines)
            time.sleep(0.5)
            try:
                text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics",
                                              timeout=5).read().decode()
            except (TimeoutError, urllib.error.URLError):
                continue  # a scrape the loaded machine served late; the deadline still holds
        assert (f'rockbreaker_model_info{{name="{card["name"]}",pipeline="bev",'
                f'sha256="{card["sha256"]}"}} 1.0') in text
        assert re.search(r"^rockbreaker_perception_errors_total 0", text, re.M)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30.0) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_runtime_loads_the_shipped_model_without_torch() -> None:
    code = ("import sys; from edge.config import load_config; "
            "from edge.perception import create_segmenter; "
            "s = create_segmenter(load_config(), 'bev'); "
            "print(s.model_info['sha256']); assert 'torch' not in sys.modules")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    card = json.loads(SHIPPED_CARD.read_text())
    assert done.stdout.strip() == card["sha256"]
