"""Model cards: the JSON file `NAME.card.json` beside every ONNX model `NAME.onnx`.

Fields: `name`, `task` (`bev-instance` | `image-detect`), `format` (`edge` |
`ultralytics-seg` | `ultralytics-detect`), `input` (channels in order, height, width,
metres per pixel where it applies, whether other sizes run), `classes`, `outputs`,
`trained` (data, seed, epochs, date, ...), `metrics` (on data not used for training)
and `sha256` (of the ONNX file). A model is only run when its card is there, the file's
hash matches and the card fits what the pipeline will feed it (`check_input`); every
refusal is one line naming the file and what does not fit. Needs no PyTorch.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from edge.files import written_whole


class CardError(Exception):
    """A model that cannot be used; the message is one line naming the file."""


class InputSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "image"
    channels: tuple[str, ...]
    height: int = Field(ge=1)
    width: int = Field(ge=1)
    metres_per_pixel: float | None = Field(default=None, gt=0)
    height_range_m: tuple[float, float] | None = None
    #: True: any height and width that are multiples of `multiple` run (fully convolutional)
    dynamic_size: bool = False
    multiple: int = Field(default=1, ge=1)


class ModelCard(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    task: Literal["bev-instance", "image-detect"]
    format: Literal["edge", "ultralytics-seg", "ultralytics-detect"]
    input: InputSpec
    classes: tuple[str, ...] = Field(min_length=1)
    outputs: tuple[str, ...] = ()
    offset_scale_px: float | None = None
    trained: dict[str, Any] = {}
    metrics: dict[str, Any] = {}
    licence: str = ""
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


def card_path(model_path: Path) -> Path:
    """`NAME.card.json` beside `NAME.onnx`."""
    return model_path.with_name(model_path.stem + ".card.json")


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_card(model_path: Path, card: dict[str, Any]) -> ModelCard:
    """Validate `card` (its sha256 filled in from the file) and write it beside the model."""
    document = dict(card, sha256=sha256_of(model_path))
    checked = ModelCard.model_validate(document)
    with written_whole(card_path(model_path)) as temp:
        temp.write_text(json.dumps(checked.model_dump(mode="json"), indent=1) + "\n")
    return checked


def read_card(model_path: Path) -> ModelCard:
    """The card of `model_path`, checked against the file's SHA-256."""
    path = card_path(model_path)
    if not model_path.is_file():
        raise CardError(f"{model_path}: model file not found")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CardError(f"{model_path}: no model card {path.name} beside it") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CardError(f"{path}: unreadable model card ({exc})") from None
    try:
        card = ModelCard.model_validate(document)
    except ValidationError as exc:
        error = exc.errors()[0]
        key = ".".join(str(part) for part in error["loc"]) or "(top level)"
        message = "unknown key" if error["type"] == "extra_forbidden" else error["msg"]
        raise CardError(f"{path}: card key {key}: {message}") from None
    actual = sha256_of(model_path)
    if actual != card.sha256:
        raise CardError(f"{model_path}: SHA-256 {actual[:12]}... does not match its card's "
                        f"{card.sha256[:12]}... (a different or damaged file)")
    return card


def check_input(card: ModelCard, model_path: Path, *, task: str, channels: tuple[str, ...],
                size: tuple[int, int], metres_per_pixel: float | None,
                classes: tuple[str, ...] | None = None) -> None:
    """Refuse (CardError) a model whose card does not fit what the pipeline feeds it:
    task, channels (all among those the pipeline can make, `channels`), image size
    (H, W), pixel size, classes."""
    spec = card.input
    where = f"{model_path}"
    if card.task != task:
        raise CardError(f"{where}: a {card.task!r} model, the pipeline needs {task!r}")
    if not set(spec.channels) <= set(channels):
        raise CardError(f"{where}: model takes channels {list(spec.channels)}, the pipeline "
                        f"makes only {list(channels)}")
    if (metres_per_pixel is not None and spec.metres_per_pixel is not None
            and abs(spec.metres_per_pixel - metres_per_pixel) > 1e-9):
        raise CardError(f"{where}: model was trained at {spec.metres_per_pixel} m per pixel, "
                        f"the config asks for {metres_per_pixel}")
    height, width = size
    if spec.dynamic_size:
        if height % spec.multiple or width % spec.multiple:
            raise CardError(f"{where}: model needs sides that are multiples of "
                            f"{spec.multiple}, got {height} x {width}")
    elif (height, width) != (spec.height, spec.width):
        raise CardError(f"{where}: model takes {spec.height} x {spec.width} images, the "
                        f"pipeline makes {height} x {width}")
    if classes is not None and not set(classes) <= set(card.classes):
        raise CardError(f"{where}: model classes {list(card.classes)} lack "
                        f"{sorted(set(classes) - set(card.classes))}")


def cpu_session(path: Path, threads: int) -> Any:
    """An onnxruntime session on the CPU for the model at `path` (`threads` for one
    operator, one operator at a time, warnings off); CardError when onnxruntime cannot
    load it. onnxruntime is imported here, so a pipeline that never runs a model never
    pays for it."""
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    try:
        return onnxruntime.InferenceSession(str(path), options,
                                            providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise CardError(f"{path}: onnxruntime cannot load it: "
                        f"{str(exc).splitlines()[0]}") from None
