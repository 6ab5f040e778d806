"""Reading a PLY or PCD point-cloud file that can be trusted, for `edge calibrate` and
`edge detect` alike.

Open3D's readers do not fail on a damaged file: a truncated binary PLY or an
ASCII PCD cut short comes back with the header's point count, the missing
points filled with zeros or whatever the buffer held, and only a warning on
the console. A calibration computed from such a cloud is wrong yet passes its
own fit checks, so the file is checked here before and after Open3D reads it:

- the header is parsed and the data it declares must be exactly what the file
  holds (byte size for binary data, rows for ASCII, the decompressed size for
  a compressed PCD);
- the points read must be as many as the header declares;
- runs of exact (0, 0, 0) points are refused (reader padding, or invalid
  pixels written as zeros instead of NaN: either way not a measurement);
- a cloud whose every point is NaN, or that holds infinite values or values
  beyond any sensor's reach (`MAX_ABS_M`), is refused.

Every refusal is a `CloudFileError` whose one-line message names the file and
says what is wrong.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SUFFIXES = (".ply", ".pcd")
#: coordinates beyond this (metres, after the unit scale) are corrupt data: a ToF sensor
#: reaches 10 m, a site is tens of metres; millimetres read as metres still pass (about
#: 1e4) so that the calibration can name that mistake itself
MAX_ABS_M = 1.0e5
#: this many consecutive exact (0, 0, 0) points are padding, not measurements
ZERO_RUN = 4
_HEADER_LIMIT = 64 * 1024
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
              "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
              "float": 4, "float32": 4, "double": 8, "float64": 8}


class CloudFileError(Exception):
    """A point-cloud file that must not be used; the message names the file."""


@dataclass(frozen=True)
class _Layout:
    """What a header declares: the point count and how the data after it must look."""

    points: int
    data_offset: int  # bytes of header
    encoding: str  # "ascii", "binary" or "binary_compressed"
    data_bytes: int | None  # exact size of the binary data, None when it cannot be known
    rows: int  # ASCII: data rows expected


def read_cloud(path: str | Path, scale: float = 1.0) -> np.ndarray:
    """The file's points (N x 3 float64, file order, times `scale`), NaN rows kept.

    Raises CloudFileError for a missing, unreadable, truncated, padded or
    corrupt file, or one without a single finite point.
    """
    path = Path(path)
    if not path.is_file():
        raise CloudFileError(f"{path}: no such file")
    if path.suffix.lower() not in SUFFIXES:
        raise CloudFileError(f"{path}: not a .ply or .pcd point cloud")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CloudFileError(f"{path}: cannot read ({exc.strerror})") from None
    layout = _ply_layout(path, raw) if path.suffix.lower() == ".ply" else _pcd_layout(path, raw)
    _check_data(path, raw, layout)
    points = _open3d_points(path)
    if len(points) != layout.points:
        raise CloudFileError(f"{path}: the reader returned {len(points)} points, the header "
                             f"declares {layout.points}")
    points = points * scale
    check_points(path, points)
    return points


def check_points(path: str | Path, points: np.ndarray) -> None:
    """Refuse clouds whose values cannot be measurements (see the module docstring)."""
    if len(points) == 0:
        raise CloudFileError(f"{path}: the cloud has no points")
    nan_rows = np.all(np.isnan(points), axis=1)
    if nan_rows.all():
        raise CloudFileError(f"{path}: no valid points (all {len(points)} are NaN)")
    with np.errstate(invalid="ignore"):
        wild = ~np.isnan(points) & ~(np.abs(points) <= MAX_ABS_M)
    if wild.any():
        row = int(np.flatnonzero(wild.any(axis=1))[0])
        raise CloudFileError(
            f"{path}: {int(wild.any(axis=1).sum())} points hold infinite or out-of-range "
            f"values (point {row} is {points[row].tolist()}; beyond {MAX_ABS_M:g} m): a "
            f"corrupt file")
    run, start = _longest_zero_run(points)
    if run >= ZERO_RUN:
        raise CloudFileError(
            f"{path}: {run} consecutive points are exactly (0, 0, 0) from point {start}: "
            f"a damaged file padded with zeros, or invalid pixels written as zeros (write "
            f"them as NaN)")


def _longest_zero_run(points: np.ndarray) -> tuple[int, int]:
    """(length, first index) of the longest run of exact (0, 0, 0) rows."""
    zero = np.all(points == 0.0, axis=1).astype(np.int8)
    if not zero.any():
        return 0, 0
    edges = np.diff(np.concatenate(([0], zero, [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    longest = int(np.argmax(ends - starts))
    return int(ends[longest] - starts[longest]), int(starts[longest])


def _header_lines(path: Path, raw: bytes, end_marker: bytes | None) -> tuple[list[str], int]:
    """Header lines and the offset of the first data byte."""
    lines, offset = [], 0
    while True:
        newline = raw.find(b"\n", offset, _HEADER_LIMIT)
        if newline < 0:
            raise CloudFileError(f"{path}: not a {path.suffix[1:].upper()} file (bad header)")
        try:
            line = raw[offset:newline].decode("ascii").strip()
        except UnicodeDecodeError:
            raise CloudFileError(f"{path}: not a {path.suffix[1:].upper()} file "
                                 f"(bad header)") from None
        offset = newline + 1
        lines.append(line)
        if end_marker is not None and line == end_marker.decode():
            return lines, offset
        if end_marker is None and line.split(" ", 1)[0] == "DATA":
            return lines, offset


def _count(path: Path, text: str, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise CloudFileError(f"{path}: header {what} {text!r} is not a count") from None
    if value < 0:
        raise CloudFileError(f"{path}: header {what} {value} is negative")
    return value


def _ply_layout(path: Path, raw: bytes) -> _Layout:
    if not raw.startswith(b"ply"):
        raise CloudFileError(f"{path}: not a PLY file (bad header)")
    lines, offset = _header_lines(path, raw, b"end_header")
    encoding, elements = "", []  # elements: [name, count, row bytes or None (lists)]
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        if words[0] == "format" and len(words) >= 2:
            encoding = words[1]
        elif words[0] == "element" and len(words) == 3:
            elements.append([words[1], _count(path, words[2], f"element {words[1]}"), 0])
        elif words[0] == "property" and elements and len(words) >= 3:
            size = None if words[1] == "list" else _PLY_SIZES.get(words[1])
            if size is None and words[1] != "list":
                raise CloudFileError(f"{path}: header property type {words[1]!r} is unknown")
            row = elements[-1][2]
            elements[-1][2] = None if size is None or row is None else row + size
        else:
            raise CloudFileError(f"{path}: header line {line!r} is not PLY")
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CloudFileError(f"{path}: PLY format {encoding or '(none)'!r} is unknown")
    vertices = next((count for name, count, _ in elements if name == "vertex"), None)
    if vertices is None:
        raise CloudFileError(f"{path}: the PLY header declares no vertex element")
    sizes = [count * row if row is not None else None for _, count, row in elements]
    exact = None if any(size is None for size in sizes) else sum(sizes)  # type: ignore[misc]
    return _Layout(vertices, offset, "ascii" if encoding == "ascii" else "binary", exact,
                   sum(count for _, count, _ in elements))


def _pcd_layout(path: Path, raw: bytes) -> _Layout:
    lines, offset = _header_lines(path, raw, None)
    fields: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if words and not words[0].startswith("#"):
            fields[words[0]] = words[1:]
    for key in ("FIELDS", "SIZE", "COUNT", "WIDTH", "HEIGHT", "DATA"):
        if key not in fields:
            raise CloudFileError(f"{path}: the PCD header has no {key} line")
    width = _count(path, (fields["WIDTH"] or ["?"])[0], "WIDTH")
    height = _count(path, (fields["HEIGHT"] or ["?"])[0], "HEIGHT")
    points = _count(path, (fields.get("POINTS") or [str(width * height)])[0], "POINTS")
    if points != width * height:
        raise CloudFileError(f"{path}: header POINTS {points} is not WIDTH x HEIGHT "
                             f"({width} x {height})")
    sizes = [_count(path, size, "SIZE") for size in fields["SIZE"]]
    counts = [_count(path, count, "COUNT") for count in fields["COUNT"]]
    if len(sizes) != len(fields["FIELDS"]) or len(counts) != len(sizes):
        raise CloudFileError(f"{path}: the PCD header's FIELDS, SIZE and COUNT differ in length")
    encoding = (fields["DATA"] or ["?"])[0]
    if encoding not in ("ascii", "binary", "binary_compressed"):
        raise CloudFileError(f"{path}: PCD DATA {encoding!r} is unknown")
    row = sum(size * count for size, count in zip(sizes, counts, strict=True))
    return _Layout(points, offset, encoding, points * row, points)


def _check_data(path: Path, raw: bytes, layout: _Layout) -> None:
    """The data after the header must be what the header declares, no less, no more."""
    data = len(raw) - layout.data_offset
    if layout.encoding == "ascii":
        rows = sum(1 for line in raw[layout.data_offset:].splitlines() if line.strip())
        if rows != layout.rows:
            raise CloudFileError(f"{path}: {rows} data rows, the header declares "
                                 f"{layout.rows} (a truncated or damaged file)")
    elif layout.encoding == "binary_compressed":
        if data < 8:
            raise CloudFileError(f"{path}: compressed data missing (a truncated file)")
        packed, unpacked = struct.unpack_from("<II", raw, layout.data_offset)
        if unpacked != layout.data_bytes or data != 8 + packed:
            raise CloudFileError(f"{path}: compressed data of {data - 8} bytes (header says "
                                 f"{packed}) unpacking to {unpacked} bytes for "
                                 f"{layout.points} points (a truncated or damaged file)")
    elif layout.data_bytes is not None and data != layout.data_bytes:
        raise CloudFileError(f"{path}: {data} data bytes, the header declares "
                             f"{layout.data_bytes} for {layout.points} points (a truncated "
                             f"or damaged file)")
    elif layout.data_bytes is None and data <= 0 < layout.points:
        raise CloudFileError(f"{path}: no data after the header (a truncated file)")


def _open3d_points(path: Path) -> np.ndarray:
    import open3d as o3d

    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False,
                                            remove_infinite_points=False)
    except (RuntimeError, UnicodeDecodeError) as exc:
        raise CloudFileError(f"{path}: unreadable point cloud ({exc})") from None
    return np.asarray(cloud.points, dtype=np.float64)
