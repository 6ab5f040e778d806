"""The recording format (docs/formats.md): `meta.json` plus one `SEQ_NAME.npz` per frame and sensor.

Written by `edge record` and `edge simulate`, read by the replay driver and
`edge detect`. Arrays are stored as delivered past the driver (metres, NaN
invalid), so a replay is bit-exact.
"""

from __future__ import annotations

import json
import re
import zipfile
import zlib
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
from edge.errors import DataError, UsageError
from edge.files import PARTIAL, output_directory, written_whole
from edge.model import Frame

META_FILE = "meta.json"
_FRAME_FILE = re.compile(r"^(\d+)_(.+)\.npz$")


#: what numpy raises on a frame file that is not a whole .npz (0 bytes, truncated, torn)
NPZ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)
#: the per-pixel arrays of a ToF frame that must have its range image's height and width
_PIXEL_ARRAYS = ("intensity", "confidence", "truth_ids")
#: what a writer may do with a directory that already holds files
EXISTING = ("refuse", "append", "overwrite")


class RecordingError(DataError):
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
    """Writes frames into a recording directory, each file whole or not at all: written
    under a temporary name, fsynced, renamed (`edge.files.written_whole`), so a full disk
    or a crash leaves only whole frames and a whole `meta.json`, written first."""

    def __init__(self, directory: Path, sensors: dict[str, str],
                 stereo: dict[str, StereoCalibration | None] | None = None, *,
                 existing: str = "refuse") -> None:
        """`stereo`: every stereo sensor with its calibration (None: not known), kept in
        `meta.json` (an empty table for None). `existing`, for a directory that already
        holds files: "refuse" (UsageError: two sessions must not mix silently),
        "append" (a recording of the same sensors and serials; sequence numbers go on
        after its last), "overwrite" (its recording files are removed first)."""
        if existing not in EXISTING:
            raise ValueError(f"existing must be one of {EXISTING}, got {existing!r}")
        self.directory = output_directory(Path(directory), option=None)
        self._seq_offset = 0
        present = sorted(self.directory.iterdir())
        if present and existing == "refuse":
            raise UsageError(f"{self.directory}: not empty ({len(present)} entries); "
                             f"--append to add to the recording there, --overwrite to "
                             f"replace it")
        if present and existing == "append":
            self._seq_offset = self._appendable(sensors)
            return
        if present:
            for path in present:
                if path.name == META_FILE or _FRAME_FILE.match(path.name) or (
                        path.name.startswith(".") and PARTIAL in path.name):
                    path.unlink()
        meta: dict[str, object] = {"sensors": sensors, "units": "m",
                                   "software_version": __version__}
        if stereo:
            meta["stereo"] = {name: stereo_table(calibration) if calibration else {}
                              for name, calibration in stereo.items()}
        with written_whole(self.directory / META_FILE) as temp:
            temp.write_text(json.dumps(meta, indent=2) + "\n")

    def _appendable(self, sensors: dict[str, str]) -> int:
        """The sequence-number offset for frames appended to the recording here."""
        try:
            meta = read_meta(self.directory)
        except RecordingError as exc:
            raise UsageError(f"--append: {exc}") from None
        if meta.sensors != sensors:
            raise UsageError(f"--append: {self.directory / META_FILE} records sensors "
                             f"{meta.sensors}, these are {sensors}")
        return max((seq for seq, _, _ in frame_files(self.directory)), default=-1) + 1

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
        seq = frame.seq + self._seq_offset
        arrays["seq"] = np.int64(seq)
        path = self.directory / frame_file_name(seq, frame.sensor)
        with written_whole(path) as temp:
            np.savez_compressed(temp, **arrays)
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
    except NPZ_ERRORS as exc:
        raise RecordingError(f"{path}: not a recording frame ({exc or type(exc).__name__})"
                             ) from None
    if xyz is not None and (xyz.ndim != 3 or xyz.shape[2] != 3):
        raise RecordingError(f"{path}: xyz has shape {xyz.shape}, expected H x W x 3")
    if xyz is not None and not images:
        for field_name in _PIXEL_ARRAYS:
            array = getattr(frame, field_name)
            if array is not None and array.shape != xyz.shape[:2]:
                raise RecordingError(f"{path}: {field_name} has shape {array.shape}, xyz "
                                     f"{xyz.shape[0]} x {xyz.shape[1]} pixels")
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
