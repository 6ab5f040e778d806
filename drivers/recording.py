"""The recording format of DESIGN.md: `meta.json` plus one `SEQ_NAME.npz` per frame and sensor.

Written by `edge record` and `edge simulate`, read by the replay driver and
`edge detect`. Arrays are stored as delivered past the driver (metres, NaN
invalid), so a replay is bit-exact.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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


def frame_file_name(seq: int, sensor: str) -> str:
    return f"{seq:06d}_{sensor}.npz"


class RecordingWriter:
    """Writes frames into a recording directory; `meta.json` is written first."""

    def __init__(self, directory: Path, sensors: dict[str, str]) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        meta = {"sensors": sensors, "units": "m", "software_version": __version__}
        (self.directory / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")

    def write(self, frame: Frame) -> Path:
        if frame.xyz_m is None:
            raise RecordingError(f"{frame.sensor}: only 3D frames can be recorded")
        arrays: dict[str, np.ndarray] = {
            "xyz": np.asarray(frame.xyz_m, dtype=np.float32),
            "timestamp_ns": np.int64(round(frame.timestamp_s * 1e9)),
            "seq": np.int64(frame.seq),
        }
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
    return RecordingMeta(sensors, "m", str(data.get("software_version", "")))


def read_frame(path: Path, sensor: str | None = None, serial: str = "") -> Frame:
    """One recorded frame; the sensor name comes from the file name unless given."""
    path = Path(path)
    match = _FRAME_FILE.match(path.name)
    name = sensor or (match.group(2) if match else path.stem)
    try:
        with np.load(path, allow_pickle=False) as data:
            xyz = np.asarray(data["xyz"], dtype=np.float32)
            frame = Frame(
                sensor=name,
                serial=serial,
                seq=int(data["seq"]),
                timestamp_s=int(data["timestamp_ns"]) * 1e-9,
                xyz_m=xyz,
                intensity=data.get("intensity"),
                confidence=data.get("confidence"),
                truth_ids=data.get("truth_ids"),
            )
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such recording frame") from None
    except (OSError, ValueError, KeyError) as exc:
        raise RecordingError(f"{path}: not a recording frame ({exc})") from None
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise RecordingError(f"{path}: xyz has shape {xyz.shape}, expected H x W x 3")
    return frame


def frame_files(directory: Path) -> Iterator[tuple[int, str, Path]]:
    """(seq, sensor, path) of every frame file, in sequence order."""
    entries = []
    for path in Path(directory).iterdir():
        match = _FRAME_FILE.match(path.name)
        if match:
            entries.append((int(match.group(1)), match.group(2), path))
    yield from sorted(entries)
