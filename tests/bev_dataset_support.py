"""A `bev` training data set checked with COCO's own reader and against the YOLO
polygon convention (tests of `edge simulate --dataset bev` and of the shipped model)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


def _polygon_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))


def check_dataset(directory: Path, images: int) -> None:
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
