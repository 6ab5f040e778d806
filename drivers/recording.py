"""The recording format (docs/formats.md): `meta.json` plus one `SEQ_NAME.npz` per frame and sensor.

Written by `edge record` and `edge simulate`, read by the replay driver and
`edge detect`. Arrays are stored as delivered past the driver (metres, NaN
invalid), so a replay is bit-exact.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.calfile import (
    CalibrationError,
    StereoCalibration,
    stereo_from_table,
    stereo_table,
)
from edge import __version__
from edge.model import Frame

META_FILE = "meta.json"
_FRAME_FILE = re.compile(r"^(\d+)_(.+)\.npz$")


class RecordingError(Exception):
    """A recording that cannot be read; the message names the file."""


@dataclass(frozen=True)
class RecordingMeta:
    sensors: dict[str, str]  # name -> serial
    units: str = "m"
    software_version: str = __version__
    #: stereo sensors: the calibration their pictures need (rectification, depth), None
    #: where it was not known when recording (the calibration file's [stereo] then)
    stereo: dict[str, StereoCalibration | None] = field(default_factory=dict)


def frame_file_name(seq: int, sensor: str) -> str:
    return f"{seq:06d}_{sensor}.npz"


class RecordingWriter:
    """Writes frames into a recording directory; `meta.json` is written first."""

    def __init__(self, directory: Path, sensors: dict[str, str],
                 stereo: dict[str, StereoCalibration | None] | None = None) -> None:
        """`stereo`: every stereo sensor with its calibration (None: not known), kept in
        `meta.json` (an empty table for None)."""
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        meta: dict[str, object] = {"sensors": sensors, "units": "m",
                                   "software_version": __version__}
        if stereo:
            meta["stereo"] = {name: stereo_table(calibration) if calibration else {}
                              for name, calibration in stereo.items()}
        (self.directory / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")

    def write(self, frame: Frame) -> Path:
        """A ToF frame (`xyz`) or a stereo pair (`left`, `right`, and the `xyz` it
        produced when it carries one)."""
        stereo = "left" in frame.images and "right" in frame.images
        if frame.xyz_m is None and not stereo:
            raise RecordingError(f"{frame.sensor}: a frame without xyz or a left/right pair "
                                 f"cannot be recorded")
        arrays: dict[str, np.ndarray] = {
            "timestamp_ns": np.int64(round(frame.timestamp_s * 1e9)),
            "seq": np.int64(frame.seq),
        }
        if frame.xyz_m is not None:
            arrays["xyz"] = np.asarray(frame.xyz_m, dtype=np.float32)
        if stereo:
            arrays["left"] = np.asarray(frame.images["left"])
            arrays["right"] = np.asarray(frame.images["right"])
        if frame.truth_depth_m is not None:
            arrays["truth_depth"] = np.asarray(frame.truth_depth_m, dtype=np.float32)
        if frame.intensity is not None:
            arrays["intensity"] = np.asarray(frame.intensity, dtype=np.uint16)
        if frame.confidence is not None:
            arrays["confidence"] = np.asarray(frame.confidence, dtype=np.uint16)
        if frame.truth_ids is not None:
            arrays["truth_ids"] = np.asarray(frame.truth_ids, dtype=np.int32)
        path = self.directory / frame_file_name(frame.seq, frame.sensor)
        np.savez_compressed(path, **arrays)
        return path


def read_meta(directory: Path) -> RecordingMeta:
    path = Path(directory) / META_FILE
    try:
        data = json.loads(path.read_text())
        sensors = {str(name): str(serial) for name, serial in data["sensors"].items()}
    except FileNotFoundError:
        raise RecordingError(f"{path}: not a recording (no {META_FILE})") from None
    except (json.JSONDecodeError, KeyError, AttributeError, TypeError) as exc:
        raise RecordingError(f"{path}: malformed recording metadata ({exc})") from None
    if data.get("units", "m") != "m":
        raise RecordingError(f"{path}: units {data.get('units')!r}, expected 'm'")
    tables = data.get("stereo", {})
    if not isinstance(tables, dict):
        raise RecordingError(f"{path}: malformed recording metadata (stereo is not a table)")
    try:
        stereo = {str(name): stereo_from_table(table, f"{path}: stereo.{name}") if table
                  else None for name, table in tables.items()}
    except CalibrationError as exc:
        raise RecordingError(str(exc)) from None
    return RecordingMeta(sensors, "m", str(data.get("software_version", "")), stereo)


def read_frame(path: Path, sensor: str | None = None, serial: str = "") -> Frame:
    """One recorded frame; the sensor name comes from the file name unless given."""
    path = Path(path)
    match = _FRAME_FILE.match(path.name)
    name = sensor or (match.group(2) if match else path.stem)
    try:
        with np.load(path, allow_pickle=False) as data:
            images = ({side: np.asarray(data[side]) for side in ("left", "right")}
                      if "left" in data else {})
            xyz = (np.asarray(data["xyz"], dtype=np.float32) if "xyz" in data or not images
                   else None)
            frame = Frame(
                sensor=name,
                serial=serial,
                seq=int(data["seq"]),
                timestamp_s=int(data["timestamp_ns"]) * 1e-9,
                xyz_m=xyz,
                intensity=data.get("intensity"),
                confidence=data.get("confidence"),
                images=images,
                truth_ids=data.get("truth_ids"),
                truth_depth_m=data.get("truth_depth"),
            )
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such recording frame") from None
    except (OSError, ValueError, KeyError) as exc:
        raise RecordingError(f"{path}: not a recording frame ({exc})") from None
    if xyz is not None and (xyz.ndim != 3 or xyz.shape[2] != 3):
        raise RecordingError(f"{path}: xyz has shape {xyz.shape}, expected H x W x 3")
    if images:
        left, right = images["left"], images["right"]
        if (left.shape != right.shape or left.ndim not in (2, 3) or left.dtype != np.uint8
                or right.dtype != np.uint8):
            raise RecordingError(f"{path}: left {left.shape} {left.dtype} and right "
                                 f"{right.shape} {right.dtype} are not one pair of H x W "
                                 f"(x 3) uint8 pictures")
    return frame


def frame_files(directory: Path) -> Iterator[tuple[int, str, Path]]:
    """(seq, sensor, path) of every frame file, in sequence order."""
    entries = []
    for path in Path(directory).iterdir():
        match = _FRAME_FILE.match(path.name)
        if match:
            entries.append((int(match.group(1)), match.group(2), path))
    yield from sorted(entries)
