"""The `bev` pipeline from the command line: data sets out (`edge simulate --dataset bev`,
`edge detect --dataset bev`), `edge detect --pipeline bev`, `edge run` with `bev`, and a
tiny `edge train bev` end to end."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from edge.cli import main

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_CARD = ROOT / "edge" / "models" / "bev.card.json"


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--out", str(directory), "--scenes", "1", "--seed", "11"]) == 0
    return directory


def _polygon_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))


def _check_dataset(directory: Path, images: int) -> None:
    """COCO's own reader takes the annotations; YOLO lines follow the polygon convention
    and describe the same instances."""
    from pycocotools.coco import COCO

    coco = COCO(str(directory / "annotations.json"))
    assert len(coco.getImgIds()) == images
    assert coco.loadCats(coco.getCatIds()) == [{"id": 1, "name": "rock"}]
    total = 0
    for image in coco.loadImgs(coco.getImgIds()):
        assert (directory / image["file_name"]).is_file()
        annotations = coco.loadAnns(coco.getAnnIds(imgIds=image["id"]))
        lines = (directory / "labels" / (Path(image["file_name"]).stem + ".txt")
                 ).read_text().splitlines()
        assert len(lines) == len(annotations) > 0
        for line, annotation in zip(lines, annotations, strict=True):
            mask = coco.annToMask(annotation)
            assert mask.shape == (image["height"], image["width"]) and mask.any()
            fields = line.split()
            assert fields[0] == "0" and len(fields) % 2 == 1 and len(fields) >= 7
            xy = np.array(fields[1:], dtype=float).reshape(-1, 2)
            assert ((xy >= 0) & (xy <= 1)).all()
            area = _polygon_area(xy * [image["width"], image["height"]])
            assert area == pytest.approx(_polygon_area(
                np.array(annotation["segmentation"][0]).reshape(-1, 2)), rel=1e-3)
        total += len(annotations)
    assert total > 0


def test_simulate_dataset_bev_is_readable_as_coco_and_yolo(tmp_path: Path) -> None:
    out = tmp_path / "data"
    assert main(["simulate", "--dataset", "bev", "--out", str(out), "--scenes", "2",
                 "--seed", "3"]) == 0
    _check_dataset(out, 2)
    assert "names:" in (out / "data.yaml").read_text()


def test_detect_bev_on_a_simulated_scene_names_its_model_and_finds_the_rocks(
        scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    ply = scene / "scene_0000.ply"
    assert main(["detect", str(ply), str(scene / "scene_0000"), "--pipeline", "bev",
                 "--out", str(out), "--dataset", "bev"]) == 0
    card = json.loads(SHIPPED_CARD.read_text())
    plan = json.loads((out / "scene_0000.json").read_text())
    assert plan["pipeline"] == "bev"
    assert plan["model"] == {"name": card["name"], "sha256": card["sha256"], "format": "edge"}
    assert {"bev_projection", "inference", "mapping"} <= set(plan["timing_ms"])
    points = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
    labels = np.load(out / "scene_0000.labels.npy")
    assert labels.shape == (len(points),) and labels.max() == len(plan["rocks"]) - 1
    truth = np.load(scene / "scene_0000.labels.npy")
    document = json.loads((scene / "scene_0000.json").read_text())
    boulders = [rock["id"] for rock in document["rocks"]
                if not rock["gravel"] and rock["n_points"] > 2000]
    assert boulders
    for boulder in boulders:  # each big boulder is mostly one rock of the plan
        mine = labels[truth == boulder]
        found = np.bincount(mine[mine >= 0]).max() if (mine >= 0).any() else 0
        assert found > 0.8 * len(mine)
    # the recording's frame set also went through, and both became auto-labelled samples
    assert (out / "scene_0000_000000.json").is_file()
    _check_dataset(out, 2)


def test_edge_run_with_the_bev_pipeline_plans_and_exports_its_model(tmp_path: Path) -> None:
    site = tmp_path / "site.toml"
    site.write_text('[metrics]\nport = 0\n[pipeline]\nname = "bev"\n')
    proc = subprocess.Popen([sys.executable, "-m", "edge", "run", "--config", str(site),
                             "--duration", "60"], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "NOTIFY_SOCKET": ""})
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60.0
        port = None
        while port is None:
            assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)
            line = proc.stderr.readline()
            lines.append(line)
            if m := re.search(r"metrics on http://127\.0\.0\.1:(\d+)/", line):
                port = int(m.group(1))
        import threading

        threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True).start()
        card = json.loads(SHIPPED_CARD.read_text())
        text = ""
        while not re.search(r"^rockbreaker_frame_sets_processed_total [1-9]", text, re.M):
            assert time.monotonic() < deadline, "no frame set processed:\n" + "".join(lines)
            time.sleep(0.5)
            text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics",
                                          timeout=5).read().decode()
        assert (f'rockbreaker_model_info{{name="{card["name"]}",pipeline="bev",'
                f'sha256="{card["sha256"]}"}} 1.0') in text
        assert re.search(r"^rockbreaker_perception_errors_total 0", text, re.M)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30.0) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_edge_run_refuses_a_model_whose_card_does_not_fit_with_one_line(
        tmp_path: Path) -> None:
    model = tmp_path / "bev.onnx"
    model.write_bytes((ROOT / "edge" / "models" / "bev.onnx").read_bytes())
    card = json.loads(SHIPPED_CARD.read_text())
    card["input"]["channels"] = ["height", "colour"]
    (tmp_path / "bev.card.json").write_text(json.dumps(card))
    site = tmp_path / "site.toml"
    site.write_text(f'[metrics]\nport = 0\n[pipeline]\nname = "bev"\n'
                    f'[pipeline.bev]\nmodel = "{model}"\n')
    done = subprocess.run([sys.executable, "-m", "edge", "run", "--config", str(site)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 2
    errors = [line for line in done.stderr.splitlines() if "pipeline.bev.model" in line]
    assert len(errors) == 1 and "model takes channels ['height', 'colour']" in errors[0]
    assert "Traceback" not in done.stderr


def test_a_tiny_training_run_writes_a_model_the_pipeline_loads(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    out = tmp_path / "tiny.onnx"
    done = subprocess.run([sys.executable, "-m", "edge", "train", "bev", "--out", str(out),
                           "--scenes", "2", "--val-scenes", "1", "--test-scenes", "1",
                           "--epochs", "1", "--seed", "4"], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    from edge.learning.card import read_card

    card = read_card(out)
    assert card.task == "bev-instance" and card.format == "edge"
    assert card.trained["seed"] == 4 and card.trained["epochs"] == 1
    assert card.input.channels == ("height", "intensity", "density")
    assert {"one_to_one", "boulders", "scenes"} <= set(card.metrics)
    assert json.loads(done.stdout.strip().splitlines()[-1])["sha256"] == card.sha256
    assert "epoch 1/1" in done.stderr  # the progress bar
    site = tmp_path / "site.toml"
    site.write_text(f'[pipeline.bev]\nmodel = "{out}"\n')
    from edge.config import load_config
    from edge.perception.bev_segmenter import BevSegmenter

    assert BevSegmenter(load_config(site)).model_info["sha256"] == card.sha256


def test_training_is_deterministic_for_a_seed() -> None:
    torch = pytest.importorskip("torch")
    from edge.learning.trainer import FitSettings, fit

    data = np.random.default_rng(0).normal(size=(32, 3)).astype(np.float32)
    goal = data @ np.array([[1.0], [-2.0], [0.5]], dtype=np.float32)

    def batch(chosen, rng):
        index = np.asarray(chosen, dtype=np.int64)
        return torch.from_numpy(data[index]), torch.from_numpy(goal[index])

    weights = []
    for _ in range(2):
        torch.manual_seed(1)
        model = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(),
                                    torch.nn.Linear(8, 1))
        result = fit(model, batch, 32, batch, 32, torch.nn.functional.mse_loss,
                     FitSettings(epochs=4, batch_size=8, seed=7, progress=False))
        weights.append(torch.cat([p.detach().flatten() for p in model.parameters()]))
        assert result.epochs_run == 4 and len(result.history) == 4
    assert torch.equal(weights[0], weights[1])
