"""The 2D rock detector of the `image` pipeline: rectified left picture -> boxes.

The model is an ONNX file with a card (`edge.learning.card`, task `image-detect`, format
`edge`): its input is the picture at the card's height x width, 0..1, either one `grey`
channel (the picture averaged down to it) or `FOLDED_CHANNELS` (the picture at `FOLD`
times the card's size, every `FOLD` x `FOLD` block of pixels laid into as many channels
of one model pixel: the network sees the rocks' edges at the picture's own resolution
for the cost of a wider first layer); its outputs are the `edge` instance planes of the
BEV pipeline (foreground, centre heatmap, offsets to the centre;
`instance_decode.decode_edge`), with four box planes after them in a model whose card's
outputs are `BOX_OUTPUTS`, and the foreground at the picture's own resolution after
those in one whose outputs are `FINE_OUTPUTS` (`FINE_PLANES`, folded as the input is).
Each instance is one detection (pieces under a fifth of its largest are strays and left
out), its score the highest centre-heatmap value among its pixels; one whose score is
under the decoder's `centre_min` (the centre it joined lies outside it) is dropped. Its box, edges
exclusive, scaled back to the picture: with box planes, each of its pixels votes for a
box (the logarithms of the distances from the pixel's centre to the box's left, top,
right and bottom edges, in model pixels) and each edge is the median of the votes, so a
pixel the mask misses does not shrink it; without them (or with `boxes = "masks"`), the
bounding box of its pixels: with fine planes the picture pixels of its model pixels
and of the free ones beside them that the fine foreground holds, so a box is as fine
as the picture, not the model's pixels; else its model pixels'. The shipped model is
`edge/models/image.onnx`, trained by `edge train image`. Needs onnxruntime, not PyTorch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from edge.learning.card import CardError, ModelCard, check_input, cpu_session, read_card
from edge.perception.instance_decode import EDGE_OUTPUTS, PEAK_WINDOW_PX, decode_edge

SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "models" / "image.onnx"
#: a folded input's block side (picture pixels per model pixel)
FOLD = 4
#: a folded input's channels: `grey_RC` of model pixel (y, x) is the picture's pixel
#: (FOLD y + R, FOLD x + C)
FOLDED_CHANNELS = tuple(f"grey_{r}{c}" for r in range(FOLD) for c in range(FOLD))
#: the inputs a detector may take
INPUT_LAYOUTS = (("grey",), FOLDED_CHANNELS)
CHANNELS = tuple(dict.fromkeys(channel for layout in INPUT_LAYOUTS for channel in layout))
CLASSES = ("rock",)
#: an `edge` detector's planes with the box planes (log distances to the box's edges)
BOX_OUTPUTS = (*EDGE_OUTPUTS, "box_left", "box_top", "box_right", "box_bottom")
#: the foreground at the picture's resolution, folded as the input is: `fine_RC` of
#: model pixel (y, x) is the logit of the picture's pixel (FOLD y + R, FOLD x + C)
FINE_PLANES = tuple(f"fine_{r}{c}" for r in range(FOLD) for c in range(FOLD))
#: a detector's planes with the box planes and the fine foreground after them
FINE_OUTPUTS = (*BOX_OUTPUTS, *FINE_PLANES)


@dataclass(frozen=True)
class Detections:
    """One picture's detections, best score first."""

    boxes: np.ndarray  # K x 4 float64: x0, y0, x1, y1 in picture pixels, edges exclusive
    scores: np.ndarray  # K float64, 0..1
    instances: np.ndarray  # h x w int32 at the model's resolution: detection index, -1 none
    scale: tuple[float, float]  # picture pixels per model pixel (x, y)
    #: with fine planes, the detections' picture pixels (the boxes' pixels): FOLD h x
    #: FOLD w int32 (the picture's resolution for a folded input), -1 none
    fine_instances: np.ndarray | None = None


def _sigmoid(values: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-values))


class ImageDetector:
    """One model, one onnxruntime session; `detect` a picture. A model whose card does
    not fit raises CardError (one line naming the file)."""

    def __init__(self, path: Path, *, threads: int = 1, foreground_min: float = 0.5,
                 centre_min: float = 0.2, min_pixels: int = 6,
                 boxes: Literal["masks", "votes"] = "votes",
                 peak_window_px: int = PEAK_WINDOW_PX) -> None:
        card = read_card(path)
        spec = card.input
        check_input(card, path, task="image-detect", channels=CHANNELS,
                    size=(spec.height, spec.width), metres_per_pixel=None, classes=CLASSES)
        if spec.channels not in INPUT_LAYOUTS:
            raise CardError(f"{path}: an image detector takes channels ['grey'] or the "
                            f"folded {list(FOLDED_CHANNELS[:2])}..., not "
                            f"{list(spec.channels)}")
        if card.format != "edge":
            raise CardError(f"{path}: format {card.format!r}: the image pipeline runs "
                            f"edge-format detectors")
        if card.offset_scale_px is None:
            raise CardError(f"{path}: an edge-format card needs offset_scale_px")
        if card.outputs not in ((), EDGE_OUTPUTS, BOX_OUTPUTS, FINE_OUTPUTS):
            raise CardError(f"{path}: an image detector's outputs are {list(EDGE_OUTPUTS)}, "
                            f"optionally with {list(BOX_OUTPUTS[4:])} and then "
                            f"{list(FINE_PLANES[:2])}... after them, not "
                            f"{list(card.outputs)}")
        self.card: ModelCard = card
        self.path = path
        self._foreground_min = foreground_min
        self._centre_min = centre_min
        self._min_pixels = min_pixels
        self._peak_window_px = peak_window_px
        self._votes = boxes == "votes"
        self._session = cpu_session(path, threads)
        self._input = self._session.get_inputs()[0].name

    def network_input(self, picture: np.ndarray) -> np.ndarray:
        """1 x C x h x w float32 (0..1) of an 8-bit picture for the card's input."""
        spec = self.card.input
        return network_input(picture, spec.channels, (spec.height, spec.width))[None]

    def detect(self, picture: np.ndarray) -> Detections:
        """The boxes of one rectified left picture (8-bit grey, any size)."""
        spec = self.card.input
        height, width = picture.shape[:2]
        planes = self._session.run(None, {self._input: self.network_input(picture)})[0][0]
        return decode_detections(planes, scale=(width / spec.width, height / spec.height),
                                 foreground_min=self._foreground_min,
                                 centre_min=self._centre_min,
                                 offset_scale_px=float(self.card.offset_scale_px or 1.0),
                                 min_pixels=self._min_pixels, votes=self._votes,
                                 peak_window_px=self._peak_window_px)


def network_input(picture: np.ndarray, channels: tuple[str, ...], size: tuple[int, int]
                  ) -> np.ndarray:
    """C x h x w float32 (0..1) of an 8-bit picture (grey, or BGR made grey): for
    `("grey",)` the picture averaged down to `size` (rows, cols); for FOLDED_CHANNELS the
    picture at FOLD times `size` (resized only when it is not), folded."""
    if picture.ndim == 3:
        picture = cv2.cvtColor(picture, cv2.COLOR_BGR2GRAY)
    rows, cols = size
    if channels == FOLDED_CHANNELS:
        if picture.shape[:2] != (FOLD * rows, FOLD * cols):
            picture = cv2.resize(picture, (FOLD * cols, FOLD * rows),
                                 interpolation=cv2.INTER_AREA)
        return folded(picture).astype(np.float32) / np.float32(255)
    if picture.shape[:2] != (rows, cols):
        picture = cv2.resize(picture, (cols, rows), interpolation=cv2.INTER_AREA)
    return (np.asarray(picture, dtype=np.float32) / 255.0)[None]


def folded(plane: np.ndarray) -> np.ndarray:
    """FOLD^2 x h x w: each FOLD x FOLD block of `plane` (FOLD h x FOLD w) laid into the
    channels of one pixel, channel FOLD R + C its pixel (R, C) (FOLDED_CHANNELS)."""
    rows, cols = plane.shape[0] // FOLD, plane.shape[1] // FOLD
    blocks = plane.reshape(rows, FOLD, cols, FOLD).transpose(1, 3, 0, 2)
    return blocks.reshape(FOLD * FOLD, rows, cols)


def unfolded(planes: np.ndarray) -> np.ndarray:
    """FOLD h x FOLD w: the plane `planes` (FOLD^2 x h x w) is the folding of."""
    rows, cols = planes.shape[1:]
    blocks = planes.reshape(FOLD, FOLD, rows, cols).transpose(2, 0, 3, 1)
    return blocks.reshape(FOLD * rows, FOLD * cols)


def turned_input(image: np.ndarray, turns: int, flipped: bool) -> np.ndarray:
    """A network input (C x h x w) of the picture turned `turns` quarter turns
    (np.rot90) and then, if `flipped`, mirrored left to right: for a folded input each
    block's pixels turn with the blocks (the channels trade places), so the result is
    the folded input of the turned picture."""
    if image.shape[0] != len(FOLDED_CHANNELS):
        image = np.rot90(image, turns, axes=(1, 2))
        return image[:, :, ::-1] if flipped else image
    blocks = image.reshape(FOLD, FOLD, *image.shape[1:])
    blocks = np.rot90(np.rot90(blocks, turns, axes=(2, 3)), turns, axes=(0, 1))
    if flipped:
        blocks = blocks[:, ::-1, :, ::-1]
    return blocks.reshape(len(FOLDED_CHANNELS), *blocks.shape[2:])


#: an instance's pieces smaller than this share of its largest are strays, not its box's
MIN_PIECE_SHARE = 0.2


def _main_pieces(instances: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of instance `k`'s connected pieces of at least MIN_PIECE_SHARE of its
    largest; the others become background in `instances`. A few pixels whose offsets
    voted for a far centre would otherwise stretch the box over the pixels between."""
    rr, cc = np.nonzero(instances == k)
    top, left = rr.min(), cc.min()
    mask = np.zeros((rr.max() - top + 1, cc.max() - left + 1), dtype=np.uint8)
    mask[rr - top, cc - left] = 1
    count, pieces, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 2:
        return rr, cc
    areas = stats[1:, cv2.CC_STAT_AREA]
    kept = np.flatnonzero(areas >= MIN_PIECE_SHARE * areas.max()) + 1
    keep = np.isin(pieces[rr - top, cc - left], kept)
    instances[rr[~keep], cc[~keep]] = -1
    return rr[keep], cc[keep]


def _voted_box(log_distances: np.ndarray, rr: np.ndarray, cc: np.ndarray) -> np.ndarray:
    """(x0, y0, x1, y1) in model pixels: per edge, the median of the votes of the pixels
    (`rr`, `cc`) whose box planes are `log_distances` (4 x N: left, top, right,
    bottom)."""
    distance = np.exp(np.clip(log_distances.astype(np.float64), -6.0, 6.0))
    x, y = cc + 0.5, rr + 0.5
    votes = np.stack([x - distance[0], y - distance[1], x + distance[2], y + distance[3]])
    return np.median(votes, axis=1)


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _fine_box(fine_logits: np.ndarray, instances: np.ndarray, k: int, rr: np.ndarray,
              cc: np.ndarray, logit_min: float, fine_instances: np.ndarray) -> np.ndarray:
    """(x0, y0, x1, y1) in model pixels of instance `k` (pixels `rr`, `cc`) at the
    picture's resolution: the bounds of the picture pixels whose fine foreground logit
    (`fine_logits`, FINE_PLANES) is over `logit_min` in the instance's model pixels and
    the free ones beside them, not diagonal (a rock's edge may lie in a model pixel
    mostly background), which become `k` in `fine_instances`; the model pixels' box if
    there are none."""
    rows, cols = instances.shape
    top, left = max(int(rr.min()) - 1, 0), max(int(cc.min()) - 1, 0)
    bottom, right = min(int(rr.max()) + 2, rows), min(int(cc.max()) + 2, cols)
    window = instances[top:bottom, left:right]
    mine = (window == k).astype(np.uint8)
    region = cv2.dilate(mine, _CROSS).astype(bool) & ((window == k) | (window < 0))
    inside = unfolded(fine_logits[:, top:bottom, left:right]) > logit_min
    inside &= np.repeat(np.repeat(region, FOLD, axis=0), FOLD, axis=1)
    fine_instances[FOLD * top:FOLD * bottom, FOLD * left:FOLD * right][inside] = k
    hit_rows, hit_cols = np.flatnonzero(inside.any(axis=1)), np.flatnonzero(inside.any(axis=0))
    if len(hit_rows) == 0:
        return np.array([cc.min(), rr.min(), cc.max() + 1, rr.max() + 1], dtype=np.float64)
    return np.array([left + hit_cols[0] / FOLD, top + hit_rows[0] / FOLD,
                     left + (hit_cols[-1] + 1) / FOLD, top + (hit_rows[-1] + 1) / FOLD])


def decode_detections(planes: np.ndarray, *, scale: tuple[float, float],
                      foreground_min: float, centre_min: float, offset_scale_px: float,
                      min_pixels: int, votes: bool = True,
                      peak_window_px: int = PEAK_WINDOW_PX) -> Detections:
    """Detections from an `edge` model's 4 x h x w planes, 8 with the box planes or 24
    with the fine foreground too (FINE_OUTPUTS): boxes voted by the box planes when
    there are any and `votes`, else the bounds of each instance's pixels, the
    picture's (the fine foreground over `foreground_min`) where there are fine planes,
    else the model's."""
    rows, cols = planes.shape[1:]
    instances = decode_edge(planes[:4], np.ones((rows, cols), dtype=bool),
                            foreground_min=foreground_min, centre_min=centre_min,
                            offset_scale_px=offset_scale_px, min_pixels=min_pixels,
                            peak_window_px=peak_window_px)
    count = int(instances.max()) + 1 if instances.size else 0
    boxes = np.empty((count, 4))
    scores = np.empty(count)
    heat = _sigmoid(planes[1].astype(np.float64))
    voted = votes and planes.shape[0] >= len(BOX_OUTPUTS)
    fine = planes.shape[0] >= len(FINE_OUTPUTS)
    fine_instances = np.full((FOLD * rows, FOLD * cols), -1, dtype=np.int32) if fine else None
    logit_min = float(np.log(foreground_min / (1.0 - foreground_min)))
    for k in range(count):
        rr, cc = _main_pieces(instances, k)
        if voted:
            boxes[k] = _voted_box(planes[4:8, rr, cc], rr, cc)
        elif fine:
            boxes[k] = _fine_box(planes[len(BOX_OUTPUTS):len(FINE_OUTPUTS)], instances, k,
                                 rr, cc, logit_min, fine_instances)
        else:
            boxes[k] = (cc.min(), rr.min(), cc.max() + 1, rr.max() + 1)
        boxes[k] *= (scale[0], scale[1], scale[0], scale[1])
        scores[k] = heat[rr, cc].max()
    order = np.argsort(-scores, kind="stable")
    # a detection whose own pixels hold no centre (its centre pixel is background or a
    # stray piece) is pixels that voted for a centre beside them, not a rock of its own
    order = order[scores[order] >= centre_min]
    renumber = np.full(count + 1, -1, dtype=np.int32)
    renumber[order] = np.arange(len(order), dtype=np.int32)
    return Detections(boxes[order], scores[order], renumber[instances], scale,
                      None if fine_instances is None else renumber[fine_instances])
