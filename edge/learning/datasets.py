"""BEV data sets on disk in two standard formats, so a site can train on its own data.

    DIR/images/STEM.png       the BEV image, 8 bits per channel; the first three channels
                              as R, G, B (height, intensity, density by default)
    DIR/labels/STEM.txt       YOLO segmentation labels: one instance a line,
                              `class x1 y1 x2 y2 ...`, vertices over width and height (0..1)
    DIR/annotations.json      COCO instances: images, annotations (polygon `segmentation`,
                              `area` in pixels, `bbox` [x, y, w, h], `iscrowd` 0), categories
    DIR/data.yaml             the Ultralytics data file (path, train, val, names)

Polygons are the outer contours of the instance masks (OpenCV), vertices at pixel
centres; an instance in several pieces keeps its largest; one under 3 vertices or
enclosing less than a pixel is left out of the labels (it cannot be a polygon).
Instance ids of a mask are any integers (-1 none). Needs no PyTorch.

Each file is written whole or not at all (`edge.files.written_whole`), the COCO file
last: it lists the images, so a data set with an annotations.json is complete. A
directory that holds a data set already is refused (UsageError): the YOLO reader takes
every image in images/, and a second data set would mix with the first. A writer left
by an exception (a full disk, an interrupt) removes the files it wrote.
"""

from __future__ import annotations

import json
from contextlib import AbstractContextManager
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from edge.errors import UsageError
from edge.files import output_directory, written_whole

CATEGORY = {"id": 1, "name": "rock"}
#: a contour enclosing less (a line, a corner of three pixels) rasterises to nothing
MIN_POLYGON_AREA_PX = 1.0
#: the files and directories of a data set, the ones a second data set would mix with
DATASET_FILES = ("annotations.json", "data.yaml")
DATASET_DIRECTORIES = ("images", "labels")


def mask_polygon(mask: np.ndarray) -> np.ndarray | None:
    """The outer contour (K x 2 float, x then y, pixel centres) of the mask's largest
    piece, or None when it has fewer than 3 vertices or encloses under a pixel."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    largest = max(contours, key=lambda c: (cv2.contourArea(c), len(c)))
    if len(largest) < 3 or cv2.contourArea(largest) < MIN_POLYGON_AREA_PX:
        return None
    return largest.reshape(-1, 2).astype(np.float64) + 0.5


class BevDatasetWriter:
    """Writes samples as they come; `close` writes the data and COCO files. As a context
    manager: closed when the block ends, its files removed when the block raises."""

    def __init__(self, out: Path, *, channels: tuple[str, ...], metres_per_pixel: float,
                 source: str) -> None:
        self.out = out
        held = [name for name in DATASET_FILES if (out / name).exists()] + [
            f"{name}/" for name in DATASET_DIRECTORIES
            if (out / name).is_dir() and any((out / name).iterdir())]
        if held:
            raise UsageError(f"{out}: holds a data set already ({', '.join(held)}); a second "
                             f"would mix with it: write to another --out or remove it")
        for name in DATASET_DIRECTORIES:
            output_directory(out / name, option=None)
        self._written: list[Path] = []
        self._coco: dict[str, Any] = {
            "info": {"description": f"rockbreaker BEV instances ({source})",
                     "channels": list(channels), "metres_per_pixel": metres_per_pixel},
            "images": [], "annotations": [], "categories": [CATEGORY]}

    def add(self, stem: str, image: np.ndarray, instances: np.ndarray) -> int:
        """One sample (C x H x W float 0..1, H x W instance ids); returns instances written."""
        height, width = instances.shape
        planes = np.clip(np.asarray(image[:3], dtype=np.float32), 0.0, 1.0)
        if len(planes) < 3:
            planes = np.concatenate([planes, np.zeros((3 - len(planes), height, width),
                                                      np.float32)])
        pixels = np.round(planes * 255).astype(np.uint8).transpose(1, 2, 0)[:, :, ::-1]
        name = f"images/{stem}.png"
        with self._whole(self.out / name) as temp:
            if not cv2.imwrite(str(temp), np.ascontiguousarray(pixels)):
                raise OSError(f"{self.out / name}: OpenCV could not write the image")
        image_id = len(self._coco["images"]) + 1
        self._coco["images"].append({"id": image_id, "file_name": name, "width": width,
                                     "height": height})
        lines, written = [], 0
        for instance in np.unique(instances[instances >= 0]):
            mask = instances == instance
            polygon = mask_polygon(mask)
            if polygon is None:
                continue
            ys, xs = np.nonzero(mask)
            self._coco["annotations"].append({
                "id": len(self._coco["annotations"]) + 1, "image_id": image_id,
                "category_id": CATEGORY["id"], "iscrowd": 0,
                "segmentation": [polygon.round(2).reshape(-1).tolist()],
                "area": float(mask.sum()),
                "bbox": [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1),
                         float(ys.max() - ys.min() + 1)]})
            normalised = polygon / np.array([width, height])
            lines.append("0 " + " ".join(f"{v:.6f}" for v in normalised.reshape(-1)))
            written += 1
        with self._whole(self.out / "labels" / f"{stem}.txt") as temp:
            temp.write_text("\n".join(lines) + ("\n" if lines else ""))
        return written

    def close(self) -> None:
        with self._whole(self.out / "data.yaml") as temp:
            temp.write_text(f"path: {self.out.resolve()}\ntrain: images\nval: images\n"
                            f"names:\n  0: rock\n")
        with self._whole(self.out / "annotations.json") as temp:  # last: it lists the rest
            temp.write_text(json.dumps(self._coco) + "\n")

    def remove(self) -> None:
        """Remove the files written so far (a data set that cannot be finished)."""
        for path in self._written:
            path.unlink(missing_ok=True)
        self._written.clear()

    def _whole(self, path: Path) -> AbstractContextManager[Path]:
        self._written.append(path)
        return written_whole(path)

    def __enter__(self) -> BevDatasetWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 traceback: TracebackType | None) -> None:
        if kind is None:
            self.close()
        else:
            self.remove()

