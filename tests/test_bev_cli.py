"""The `bev` pipeline from the command line: data sets out (`edge simulate --dataset bev`,
`edge detect --dataset bev`), `edge detect --pipeline bev`, `edge run` with `bev`, and a
tiny `edge train bev` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from bev_dataset_support import check_dataset
from service_support import refused_run
from training_support import train_tiny

from edge.cli import main

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_CARD = ROOT / "edge" / "models" / "bev.card.json"


def test_simulate_dataset_bev_is_readable_as_coco_and_yolo(tmp_path: Path) -> None:
    out = tmp_path / "data"
    assert main(["simulate", "--dataset", "bev", "--out", str(out), "--scenes", "2",
                 "--seed", "3"]) == 0
    check_dataset(out, 2)
    assert "names:" in (out / "data.yaml").read_text()


def test_detect_dataset_bev_writes_the_geometric_pipelines_auto_labels(
        simulated_scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "labelled"
    assert main(["detect", str(simulated_scene / "scene_0000"), "--out", str(out), "--dataset",
                 "bev"]) == 0
    plan = json.loads((out / "scene_0000_000000.json").read_text())
    assert plan["pipeline"] == "geometric" and "model" not in plan
    check_dataset(out, 1)
    coco = json.loads((out / "annotations.json").read_text())
    # one annotation per rock of the plan that is visible from above
    assert 0 < len(coco["annotations"]) <= len(plan["rocks"])
    assert "auto-labels of geometric" in coco["info"]["description"]


def test_edge_run_refuses_a_model_whose_card_does_not_fit_with_one_line(
        tmp_path: Path, capsys, caplog) -> None:
    pytest.importorskip("torch")
    from bev_support import edge_model, edge_planes

    planes = edge_planes(np.full((32, 32), -1, dtype=np.int32), [(1, 1)], 32.0)
    model = edge_model(tmp_path / "odd.onnx", planes, metres_per_pixel=0.02,
                       channels=("height", "colour"))
    site = tmp_path / "site.toml"
    site.write_text(f'[metrics]\nport = 0\n[ui]\nenabled = false\n[pipeline]\nname = "bev"\n'
                    f'[pipeline.bev]\nmodel = "{model}"\n')
    line = refused_run(site, capsys, caplog)
    assert "pipeline.bev.model" in line and "model takes channels ['height', 'colour']" in line


def test_a_tiny_training_run_writes_a_model_the_pipeline_loads(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    out = tmp_path / "tiny.onnx"
    card, _ = train_tiny("bev", out, scenes=2, seed=4, timeout_s=300,
                         options=("--offset-weights", "sqrt", "--widths", "4,4,8,8,8",
                                  "--centre-sigma", "0.03", "--patience", "3"))
    assert card.task == "bev-instance"
    assert card.trained["centre_sigma_m"] == 0.03 and card.trained["patience"] == 3
    assert card.trained["offset_loss"].startswith(
        "L1, a pixel by its instance's size to the power -0.5")
    # five levels: the image is padded to multiples of 16
    assert card.trained["widths"] == [4, 4, 8, 8, 8] and card.input.multiple == 16
    assert card.input.channels == ("height", "intensity", "density")
    assert card.outputs[-1] == "boundary"  # grouped by the instance-boundary plane
    assert {"one_to_one", "boulders", "scenes"} <= set(card.metrics)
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

def test_a_time_limit_ends_the_learning_rate_cycle_by_then() -> None:
    torch = pytest.importorskip("torch")
    from edge.learning.trainer import FitSettings, fit, one_cycle

    assert one_cycle(0.0) == pytest.approx((1 / 25, 0.95))
    assert one_cycle(0.15) == pytest.approx((1.0, 0.85))
    assert one_cycle(1.0) == pytest.approx((1 / 25 / 1e4, 0.95))
    data = np.random.default_rng(0).normal(size=(32, 3)).astype(np.float32)

    def batch(chosen, rng):
        index = np.asarray(chosen, dtype=np.int64)
        return torch.from_numpy(data[index]), torch.from_numpy(data[index, :1])

    ticks = iter(range(10**6))  # a clock one second on at every reading
    model = torch.nn.Linear(3, 1)
    settings = FitSettings(epochs=1000, batch_size=8, seed=7, progress=False,
                           time_limit_s=40.0, clock=lambda: float(next(ticks)))
    result = fit(model, batch, 32, batch, 32, torch.nn.functional.mse_loss, settings)
    rates = [entry["learning_rate"] for entry in result.history]
    assert result.stopped == "time" and result.epochs_run < 20
    assert max(rates) > 0.5 * settings.learning_rate
    assert rates[-1] < 1e-4 * settings.learning_rate
