"""BEV data sets on disk: every file whole (no partial file left), a directory that holds
a data set refused, a data set that cannot be finished removed; tiny samples, no
simulator (`edge simulate --dataset bev` itself is read back in test_bev_cli.py)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.cli import main
from edge.errors import OutputError, UsageError
from edge.files import PARTIAL
from edge.learning.datasets import BevDatasetWriter


def _sample(rocks: int) -> tuple[np.ndarray, np.ndarray]:
    instances = np.full((16, 16), -1, dtype=np.int32)
    for rock in range(rocks):
        instances[2 + 4 * rock:5 + 4 * rock, 3:9] = rock
    return np.random.default_rng(rocks).random((3, 16, 16)), instances


def _writer(out: Path) -> BevDatasetWriter:
    return BevDatasetWriter(out, channels=("height", "intensity", "density"),
                            metres_per_pixel=0.02, source="test")


def _files(out: Path) -> list[str]:
    return sorted(str(path.relative_to(out)) for path in out.rglob("*") if path.is_file())


def test_a_data_set_is_written_whole_and_the_coco_file_last(tmp_path, monkeypatch):
    out = tmp_path / "data"
    order: list[str] = []
    replace = os.replace

    def recording_replace(source, target):
        order.append(Path(target).name)
        replace(source, target)

    monkeypatch.setattr("edge.files.os.replace", recording_replace)
    with _writer(out) as writer:
        assert writer.add("a", *_sample(2)) == 2
        assert writer.add("b", *_sample(1)) == 1
    assert _files(out) == ["annotations.json", "data.yaml", "images/a.png", "images/b.png",
                           "labels/a.txt", "labels/b.txt"]
    assert order[-1] == "annotations.json"
    assert len((out / "labels" / "a.txt").read_text().splitlines()) == 2


def test_a_directory_holding_a_data_set_is_refused(tmp_path, capsys):
    out = tmp_path / "data"
    with _writer(out) as writer:
        writer.add("a", *_sample(1))
    before = _files(out)
    with pytest.raises(UsageError, match="holds a data set already"):
        _writer(out)
    assert main(["simulate", "--dataset", "bev", "--out", str(out), "--scenes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and "annotations.json" in err[0]
    assert _files(out) == before
    stray = tmp_path / "stray"
    (stray / "images").mkdir(parents=True)
    (stray / "images" / "old.png").write_bytes(b"")
    with pytest.raises(UsageError, match="images/"):
        _writer(stray)


def test_a_data_set_that_cannot_be_finished_leaves_no_file(tmp_path, monkeypatch):
    out = tmp_path / "data"
    written = []

    def full_disk(path: str, pixels: np.ndarray) -> bool:
        if written:
            return False  # OpenCV's answer to a full disk
        written.append(path)
        return cv2.imencode(".png", pixels)[1].tofile(path) is None

    monkeypatch.setattr("edge.learning.datasets.cv2.imwrite", full_disk)
    with pytest.raises(OutputError, match="b.png"), _writer(out) as writer:
        writer.add("a", *_sample(1))
        writer.add("b", *_sample(1))
    assert written and _files(out) == []
    assert not [path for path in out.rglob("*") if PARTIAL in path.name]
