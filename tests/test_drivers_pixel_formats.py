"""Blaze-format buffers the offline producer cannot make, built byte by byte to the PFNC
definitions (little-endian, interleaved where the format says so), through the parser
the live drivers use."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from drivers.base import FrameIncomplete
from drivers.pixel_formats import Part, Scan3d, decode_image, decode_tof

H, W = 4, 5


def abc32f_bytes(xyz_mm: np.ndarray) -> np.ndarray:
    """Coord3D_ABC32f: per pixel x, y, z as IEEE float32 LE, pixels row by row."""
    packed = b"".join(struct.pack("<3f", *pixel) for pixel in xyz_mm.reshape(-1, 3))
    return np.frombuffer(packed, dtype=np.uint8)


def u16_bytes(values: np.ndarray) -> np.ndarray:
    """Coord3D_C16 / Mono16 / Confidence16: one uint16 LE per pixel."""
    packed = b"".join(struct.pack("<H", int(v)) for v in values.reshape(-1))
    return np.frombuffer(packed, dtype=np.uint8)


def scene_mm() -> np.ndarray:
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-1500, 1500, size=(H, W, 3)).astype(np.float32)
    xyz[..., 2] = rng.uniform(500, 5000, size=(H, W))
    return xyz


def test_interleaved_abc32f_is_millimetres_to_metres_with_invalid_value_as_nan():
    xyz = scene_mm()
    xyz[1, 2] = 0.0  # the blaze's invalid marker: all coordinates 0
    parts = [Part("Coord3D_ABC32f", W, H, abc32f_bytes(xyz))]
    decoded = decode_tof(parts, Scan3d(invalid_value=0.0))
    assert decoded.xyz_m.shape == (H, W, 3) and decoded.xyz_m.dtype == np.float32
    assert np.isnan(decoded.xyz_m[1, 2]).all()
    valid = np.ones((H, W), dtype=bool)
    valid[1, 2] = False
    np.testing.assert_allclose(decoded.xyz_m[valid], xyz[valid] / 1000.0, rtol=1e-6)


def test_a_valid_pixel_on_the_optical_axis_is_kept_with_the_invalid_flag_on():
    xyz = scene_mm()
    xyz[2, 2] = (0.0, 0.0, 2500.0)  # x = y = 0 is the marker value, but the depth is real
    decoded = decode_tof(
        [Part("Coord3D_ABC32f", W, H, abc32f_bytes(xyz))], Scan3d(invalid_value=0.0)
    )
    np.testing.assert_allclose(decoded.xyz_m[2, 2], [0.0, 0.0, 2.5])


def test_zero_is_a_coordinate_when_the_invalid_flag_is_off():
    xyz = scene_mm()
    xyz[0, 0] = (0.0, 0.0, 1000.0)
    decoded = decode_tof([Part("Coord3D_ABC32f", W, H, abc32f_bytes(xyz))], Scan3d())
    np.testing.assert_allclose(decoded.xyz_m[0, 0], [0.0, 0.0, 1.0])


def test_scan3d_scale_and_offset_apply_per_coordinate():
    xyz = scene_mm()
    scan3d = Scan3d(scale=(2.0, 1.0, 0.5), offset=(10.0, 0.0, -100.0))
    decoded = decode_tof([Part("Coord3D_ABC32f", W, H, abc32f_bytes(xyz))], scan3d)
    expected = (xyz * np.array([2.0, 1.0, 0.5]) + np.array([10.0, 0.0, -100.0])) / 1000.0
    np.testing.assert_allclose(decoded.xyz_m, expected, rtol=1e-5)


def test_c16_depth_map_is_back_projected_with_the_camera_intrinsics():
    depth_raw = np.arange(H * W, dtype=np.uint16).reshape(H, W) * 100 + 4000
    depth_raw[3, 4] = 0  # invalid
    scan3d = Scan3d(
        scale=(1.0, 1.0, 0.25),
        offset=(0.0, 0.0, 5.0),
        invalid_value=0.0,
        focal_length_px=2.0,
        principal_point_px=(2.0, 1.5),
    )
    decoded = decode_tof([Part("Coord3D_C16", W, H, u16_bytes(depth_raw))], scan3d)
    v, u = 2, 1
    z_m = (depth_raw[v, u] * 0.25 + 5.0) / 1000.0
    expected = [(u - 2.0) * z_m / 2.0, (v - 1.5) * z_m / 2.0, z_m]
    np.testing.assert_allclose(decoded.xyz_m[v, u], expected, rtol=1e-6)
    assert np.isnan(decoded.xyz_m[3, 4]).all()
    assert np.isfinite(decoded.xyz_m[:3]).all()


def test_c16_without_intrinsics_is_rejected_as_incomplete():
    depth = np.full((H, W), 1000, dtype=np.uint16)
    with pytest.raises(FrameIncomplete, match="Scan3dFocalLength"):
        decode_tof([Part("Coord3D_C16", W, H, u16_bytes(depth))], Scan3d())


def test_confidence16_below_threshold_makes_the_pixel_nan_and_intensity_is_mono16():
    xyz = scene_mm()
    confidence = np.full((H, W), 3000, dtype=np.uint16)
    confidence[0, 1] = 200
    intensity = np.arange(H * W, dtype=np.uint16).reshape(H, W) * 1000
    parts = [
        Part("Coord3D_ABC32f", W, H, abc32f_bytes(xyz)),
        Part("Mono16", W, H, u16_bytes(intensity)),
        Part("Confidence16", W, H, u16_bytes(confidence)),
    ]
    decoded = decode_tof(parts, Scan3d(invalid_value=0.0), confidence_min=1000)
    assert np.isnan(decoded.xyz_m[0, 1]).all()
    assert np.isfinite(decoded.xyz_m).all(axis=-1).sum() == H * W - 1
    np.testing.assert_array_equal(decoded.intensity, intensity)
    np.testing.assert_array_equal(decoded.confidence, confidence)
    assert decoded.intensity.dtype == np.uint16


def test_planar_parts_are_stacked_like_interleaved_ones():
    xyz = scene_mm()
    planar = [
        Part(name, W, H, np.ascontiguousarray(xyz[..., axis]))
        for axis, name in enumerate(("Coord3D_A32f", "Coord3D_B32f", "Coord3D_C32f"))
    ]
    interleaved = [Part("Coord3D_ABC32f", W, H, abc32f_bytes(xyz))]
    a = decode_tof(planar, Scan3d()).xyz_m
    b = decode_tof(interleaved, Scan3d()).xyz_m
    assert a.tobytes() == b.tobytes()


def test_short_buffer_is_incomplete_with_the_sizes_in_the_message():
    data = abc32f_bytes(scene_mm())[:-12]
    with pytest.raises(
        FrameIncomplete, match=r"Coord3D_ABC32f part of 5x4 needs 240 bytes, got 228"
    ):
        decode_tof([Part("Coord3D_ABC32f", W, H, data)], Scan3d())


def test_intensity_of_another_size_than_the_range_is_incomplete():
    parts = [
        Part("Coord3D_ABC32f", W, H, abc32f_bytes(scene_mm())),
        Part("Mono16", W - 1, H, u16_bytes(np.zeros((H, W - 1), dtype=np.uint16))),
    ]
    with pytest.raises(FrameIncomplete, match="Mono16 part is 4x4, range is 5x4"):
        decode_tof(parts, Scan3d())


def test_buffer_without_range_names_the_parts_it_has():
    parts = [Part("Mono16", W, H, u16_bytes(np.zeros((H, W), dtype=np.uint16)))]
    with pytest.raises(FrameIncomplete, match=r"no range data in buffer \(parts: Mono16\)"):
        decode_tof(parts, Scan3d())


def test_unknown_pixel_format_is_incomplete_and_named():
    with pytest.raises(FrameIncomplete, match="unsupported pixel format 'BayerGR12p'"):
        decode_image(Part("BayerGR12p", W, H, np.zeros(W * H * 2, np.uint8)))
    with pytest.raises(FrameIncomplete, match=r"no range data in buffer \(parts: Coord3D_AC32f\)"):
        decode_tof([Part("Coord3D_AC32f", W, H, np.zeros(W * H * 8, np.uint8))], Scan3d())


def test_bayer_rg8_red_pixels_become_red_rgb():
    mosaic = np.zeros((8, 8), dtype=np.uint8)
    mosaic[0::2, 0::2] = 200  # PFNC BayerRG: R at even row, even column
    rgb = decode_image(Part("BayerRG8", 8, 8, mosaic))
    assert rgb.shape == (8, 8, 3)
    assert tuple(rgb[4, 4]) == (200, 0, 0)


def test_rgb8_and_mono8_come_back_as_delivered():
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(decode_image(Part("RGB8", 3, 2, rgb.reshape(-1))), rgb)
    mono = np.arange(6, dtype=np.uint8).reshape(2, 3)
    np.testing.assert_array_equal(decode_image(Part("Mono8", 3, 2, mono.reshape(-1))), mono)


def test_a_3d_format_is_not_a_camera_picture():
    with pytest.raises(FrameIncomplete, match="not a 2D camera format"):
        decode_image(Part("Mono16", W, H, np.zeros(W * H * 2, np.uint8)))
