"""Cloud files that cannot be trusted are refused, naming the file, by the shared reader
and so by `edge calibrate` (exit 1) and `edge detect` (exit 1) alike."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from edge.cli import main
from edge.cloud_file import CloudFileError, read_cloud


def _points(count: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-1.0, -1.0, 2.0], [1.0, 1.0, 3.0], (count, 3))


def _write(path: Path, points: np.ndarray, *, ascii_data: bool = False) -> Path:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=ascii_data)
    return path


def _truncate(path: Path) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    return path


def test_a_good_file_reads_back_in_file_order_with_nan_rows_kept(tmp_path):
    points = _points()
    points[5] = np.nan
    for name in ("c.ply", "c.pcd", "a.ply", "a.pcd"):
        path = _write(tmp_path / name, points, ascii_data=name.startswith("a"))
        read = read_cloud(path)
        assert read.shape == points.shape and np.isnan(read[5]).all()
        assert np.allclose(read[6:], points[6:], atol=1e-5)


def test_millimetres_are_scaled_to_metres(tmp_path):
    points = _points()
    read = read_cloud(_write(tmp_path / "mm.ply", points * 1000.0), 0.001)
    assert np.allclose(read, points)


@pytest.mark.parametrize("name", ["bin.ply", "ascii.ply", "bin.pcd", "ascii.pcd"])
def test_a_truncated_file_is_refused_though_open3d_pads_it(name, tmp_path):
    path = _truncate(_write(tmp_path / name, _points(), ascii_data=name.startswith("ascii")))
    padded = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    assert len(padded) in (0, 2000)  # Open3D's own reader does not fail
    with pytest.raises(CloudFileError, match="truncated") as caught:
        read_cloud(path)
    assert str(path) in str(caught.value)


def test_a_file_longer_than_its_header_declares_is_refused(tmp_path):
    path = _write(tmp_path / "long.ply", _points())
    path.write_bytes(path.read_bytes() + b"\x00" * 24)
    with pytest.raises(CloudFileError, match="header declares"):
        read_cloud(path)


def test_a_run_of_zero_points_is_refused_as_padding(tmp_path):
    points = _points()
    points[-100:] = 0.0
    with pytest.raises(CloudFileError, match=r"100 consecutive points are exactly \(0, 0, 0\)"):
        read_cloud(_write(tmp_path / "zeros.ply", points))
    points = _points()
    points[[10, 500]] = 0.0  # isolated: a point may lie at the origin
    assert len(read_cloud(_write(tmp_path / "two.ply", points))) == len(points)


@pytest.mark.parametrize(("value", "message"), [
    (np.nan, "no valid points"),
    (1e30, "out-of-range"),
    (np.inf, "infinite"),
])
def test_nan_only_infinite_and_out_of_range_values_are_refused(value, message, tmp_path):
    points = _points()
    if np.isnan(value):
        points[:] = value
    else:
        points[7, 2] = value
    with pytest.raises(CloudFileError, match=message):
        read_cloud(_write(tmp_path / "bad.ply", points))


def test_a_pcd_whose_points_disagree_with_width_and_height_is_refused(tmp_path):
    path = _write(tmp_path / "c.pcd", _points(), ascii_data=True)
    path.write_text(path.read_text().replace("POINTS 2000", "POINTS 1999"))
    with pytest.raises(CloudFileError, match="not WIDTH x HEIGHT"):
        read_cloud(path)


def _bad_files(tmp_path: Path) -> list[Path]:
    truncated = _truncate(_write(tmp_path / "truncated.ply", _points()))
    padded = _points()
    padded[1000:] = 0.0
    wild = _points()
    wild[3] = 1e30
    return [truncated, _write(tmp_path / "padded.pcd", padded),
            _write(tmp_path / "wild.ply", wild),
            _write(tmp_path / "nan.ply", np.full((50, 3), np.nan))]


def test_edge_detect_refuses_each_bad_file_on_one_line(tmp_path, capsys):
    bad = _bad_files(tmp_path)
    assert main(["detect", *map(str, bad), "--out", str(tmp_path / "out")]) == 1
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == len(bad)
    for path, line in zip(bad, errors, strict=True):
        assert line.startswith("edge detect: ") and str(path) in line
    assert not list((tmp_path / "out").iterdir())


def test_edge_calibrate_refuses_each_bad_file_naming_it_and_writes_nothing(tmp_path, capsys):
    good = _write(tmp_path / "good.ply", _points())
    out = tmp_path / "cal.toml"
    for path in _bad_files(tmp_path):
        code = main(["calibrate", "--ply", f"left={good}", "--ply", f"right={path}",
                     "--out", str(out)])
        error = capsys.readouterr().err.strip().splitlines()
        assert code == 1 and len(error) == 1
        assert "sensor 'right'" in error[0] and str(path) in error[0]
        assert error[0].endswith("nothing written")
        assert not out.exists()
