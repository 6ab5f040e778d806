"""GenICam pixel formats (PFNC) to numpy, in metres, with invalid pixels as NaN.

Kept free of harvesters so that buffers the offline producer cannot make (the
blaze's interleaved `Coord3D_ABC32f`, `Coord3D_C16` depth maps, `Confidence16`)
go through exactly the code the live drivers use. A `Part` is one component of
a (multi-part) buffer: its PFNC name, its size and its bytes, copied out of the
GenTL buffer before that buffer is queued back.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from drivers.base import FrameIncomplete

#: PFNC name -> (numpy dtype, values per pixel); little-endian as on the wire.
_LAYOUT: dict[str, tuple[str, int]] = {
    "Coord3D_ABC32f": ("<f4", 3),
    "Coord3D_A32f": ("<f4", 1),
    "Coord3D_B32f": ("<f4", 1),
    "Coord3D_C32f": ("<f4", 1),
    "Coord3D_C16": ("<u2", 1),
    "Mono8": ("u1", 1),
    "Mono16": ("<u2", 1),
    "Confidence8": ("u1", 1),
    "Confidence16": ("<u2", 1),
    "RGB8": ("u1", 3),
    "BayerRG8": ("u1", 1),
}
_PLANAR = ("Coord3D_A32f", "Coord3D_B32f", "Coord3D_C32f")
_INTENSITY = ("Mono16", "Mono8")
_CONFIDENCE = ("Confidence16", "Confidence8")
#: Scan3dDistanceUnit -> metres per unit
DISTANCE_UNITS_M = {"Millimeter": 1e-3, "Meter": 1.0, "Centimeter": 1e-2, "Inch": 0.0254}


@dataclass(frozen=True, slots=True)
class Part:
    """One component of a buffer: PFNC name, size in pixels, raw data (any dtype, copied)."""

    pixel_format: str
    width: int
    height: int
    data: np.ndarray


@dataclass(frozen=True, slots=True)
class Scan3d:
    """The camera's Scan3d description of its range data (SFNC feature names).

    `scale`/`offset` are per coordinate A, B, C (raw * scale + offset, in
    `unit_m` metres per unit). `invalid_value` is None unless
    Scan3dInvalidDataFlag is on; it is compared with the raw value. The
    intrinsics (pixels) are needed only for `Coord3D_C16` depth maps.
    """

    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    invalid_value: float | None = None
    unit_m: float = 1e-3
    focal_length_px: float | None = None
    principal_point_px: tuple[float, float] | None = None


@dataclass(frozen=True, slots=True)
class Decoded:
    """A ToF buffer past the driver boundary: metres, sensor frame, NaN invalid."""

    xyz_m: np.ndarray
    intensity: np.ndarray | None
    confidence: np.ndarray | None


def plane(part: Part) -> np.ndarray:
    """The part as an H x W (x C) array of its PFNC type; FrameIncomplete when sizes disagree."""
    try:
        dtype, channels = _LAYOUT[part.pixel_format]
    except KeyError:
        raise FrameIncomplete(f"unsupported pixel format {part.pixel_format!r}") from None
    raw = np.ascontiguousarray(part.data).reshape(-1).view(np.uint8)
    expected = part.width * part.height * channels * np.dtype(dtype).itemsize
    if part.width <= 0 or part.height <= 0 or raw.size < expected:
        raise FrameIncomplete(
            f"{part.pixel_format} part of {part.width}x{part.height} needs {expected} bytes, "
            f"got {raw.size}"
        )
    values = raw[:expected].view(dtype)
    shape = (part.height, part.width, channels) if channels > 1 else (part.height, part.width)
    return values.reshape(shape)


def _range_parts(parts: list[Part]) -> list[np.ndarray]:
    """Raw range planes: [A, B, C] (H x W float32 views) for interleaved or planar
    coordinates, [depth] (H x W uint16) for a C16 depth map."""
    by_format = {part.pixel_format: part for part in parts}
    if "Coord3D_ABC32f" in by_format:
        interleaved = plane(by_format["Coord3D_ABC32f"])
        return [interleaved[..., axis] for axis in range(3)]
    if all(name in by_format for name in _PLANAR):
        planes = [plane(by_format[name]) for name in _PLANAR]
        if len({p.shape for p in planes}) != 1:
            sizes = ", ".join(
                f"{n} {p.shape[1]}x{p.shape[0]}" for n, p in zip(_PLANAR, planes, strict=True)
            )
            raise FrameIncomplete(f"planar range parts differ in size: {sizes}")
        return planes
    if "Coord3D_C16" in by_format:
        return [plane(by_format["Coord3D_C16"])]
    present = ", ".join(sorted(by_format)) or "none"
    raise FrameIncomplete(f"no range data in buffer (parts: {present})")


def _depth_to_xyz(depth: np.ndarray, scan3d: Scan3d, out: np.ndarray) -> None:
    """Pinhole back-projection of a C16 depth map (z along the optical axis) into `out`, m."""
    if scan3d.focal_length_px is None or scan3d.principal_point_px is None:
        raise FrameIncomplete("Coord3D_C16 depth map without Scan3dFocalLength/PrincipalPoint")
    height, width = depth.shape
    z = out[..., 2]
    np.multiply(depth, np.float32(scan3d.scale[2] * scan3d.unit_m), out=z, casting="unsafe")
    if scan3d.offset[2]:
        z += np.float32(scan3d.offset[2] * scan3d.unit_m)
    inv_f = 1.0 / scan3d.focal_length_px
    u = (np.arange(width, dtype=np.float32) - np.float32(scan3d.principal_point_px[0])) * inv_f
    v = (np.arange(height, dtype=np.float32) - np.float32(scan3d.principal_point_px[1])) * inv_f
    np.multiply(z, u[np.newaxis, :], out=out[..., 0])
    np.multiply(z, v[:, np.newaxis], out=out[..., 1])


def decode_tof(parts: list[Part], scan3d: Scan3d, confidence_min: int = 0) -> Decoded:
    """Range (+ intensity, confidence) parts of one ToF buffer to an organized cloud in metres.

    A pixel is NaN when its raw depth equals the invalid value, is not finite,
    or its confidence is below `confidence_min` (the test Basler recommends).
    Works plane by plane into one output array: this runs per frame for every
    sensor, so no temporary H x W x 3 copies.
    """
    planes = _range_parts(parts)
    height, width = planes[0].shape
    xyz_m = np.empty((height, width, 3), dtype=np.float32)
    invalid = np.zeros((height, width), dtype=bool)
    if scan3d.invalid_value is not None:
        # Tested on the depth (C) only: x or y may legitimately equal the marker
        # (0 by default) on the optical axis, a valid depth never does.
        depth = planes[-1]
        invalid |= depth == depth.dtype.type(scan3d.invalid_value)
    if len(planes) == 3:
        for axis, raw in enumerate(planes):
            np.multiply(raw, np.float32(scan3d.scale[axis] * scan3d.unit_m), out=xyz_m[..., axis])
            if scan3d.offset[axis]:
                xyz_m[..., axis] += np.float32(scan3d.offset[axis] * scan3d.unit_m)
    else:
        _depth_to_xyz(planes[0], scan3d, xyz_m)
    invalid |= ~np.isfinite(xyz_m[..., 0] + xyz_m[..., 1] + xyz_m[..., 2])

    intensity = _optional(parts, _INTENSITY, (height, width))
    confidence = _optional(parts, _CONFIDENCE, (height, width))
    if confidence is not None and confidence_min > 0:
        invalid |= confidence < confidence_min
    xyz_m[invalid] = np.nan
    return Decoded(xyz_m, intensity, confidence)


def _optional(
    parts: list[Part], names: tuple[str, ...], shape: tuple[int, int]
) -> np.ndarray | None:
    """The first part in one of `names` as H x W uint16, checked against the range size."""
    for part in parts:
        if part.pixel_format in names:
            values = plane(part)
            if values.shape != shape:
                raise FrameIncomplete(
                    f"{part.pixel_format} part is {values.shape[1]}x{values.shape[0]}, "
                    f"range is {shape[1]}x{shape[0]}"
                )
            return values.astype(np.uint16)
    return None


def decode_image(part: Part) -> np.ndarray:
    """A 2D camera picture: Mono8 as H x W, RGB8 and BayerRG8 as H x W x 3 RGB (uint8)."""
    values = plane(part)
    if part.pixel_format in ("Mono8", "RGB8"):
        return values.copy()
    if part.pixel_format == "BayerRG8":
        # OpenCV names Bayer patterns by the second row's first two pixels, so the
        # PFNC BayerRG (R G / G B) is OpenCV's BG.
        return cv2.cvtColor(values, cv2.COLOR_BayerBG2RGB)
    raise FrameIncomplete(f"pixel format {part.pixel_format!r} is not a 2D camera format")
