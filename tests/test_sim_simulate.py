"""`edge simulate`: the files it writes and their formats, and its argument errors."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from drivers.recording import frame_files, read_frame, read_meta
from edge.cli import main


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenes")
    assert main(["simulate", "--out", str(out), "--scenes", "2", "--seed", "3"]) == 0
    return out


def test_each_scene_has_ply_labels_json_and_recording(scenes):
    for index in range(2):
        stem = scenes / f"scene_{index:04d}"
        for path in (stem.with_suffix(".ply"), scenes / f"{stem.name}.labels.npy",
                     stem.with_suffix(".json"), stem / "meta.json"):
            assert path.exists(), path
    assert not (scenes / "scene_0002.ply").exists()


def test_ply_is_readable_by_open3d_and_labels_match_its_points(scenes):
    cloud = o3d.io.read_point_cloud(str(scenes / "scene_0000.ply"))
    labels = np.load(scenes / "scene_0000.labels.npy")
    points = np.asarray(cloud.points)
    assert labels.dtype == np.int32 and labels.shape == (len(points),)
    assert len(points) > 100_000 and np.isfinite(points).all()
    document = json.loads((scenes / "scene_0000.json").read_text())
    assert document["n_points"] == len(points)
    assert set(np.unique(labels[labels >= 0])) == {rock["id"] for rock in document["rocks"]}


def test_ground_truth_json_gives_visible_centroid_extent_count_and_oversize(scenes):
    document = json.loads((scenes / "scene_0001.json").read_text())
    points = np.asarray(o3d.io.read_point_cloud(str(scenes / "scene_0001.ply")).points)
    labels = np.load(scenes / "scene_0001.labels.npy")
    mesh_m = document["grate"]["mesh_m"]
    assert document["rocks"] and any(rock["oversize"] for rock in document["rocks"])
    for rock in document["rocks"]:
        mine = points[labels == rock["id"]]
        assert rock["n_points"] == len(mine)
        np.testing.assert_allclose(rock["centroid"], mine.mean(axis=0), atol=1e-5)
        np.testing.assert_allclose(rock["extent"], np.ptp(mine, axis=0), atol=1e-5)
        assert rock["oversize"] == (rock["dims"][1] > mesh_m and not rock["gravel"])
    assert set(document["sensors"]) == {"left", "right"}
    for sensor in document["sensors"].values():
        transform = np.array(sensor["transform"])
        assert transform.shape == (4, 4)
        np.testing.assert_allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-6)


def test_recording_holds_one_frame_per_sensor_whose_world_points_are_the_ply(scenes):
    directory = scenes / "scene_0000"
    meta = read_meta(directory)
    assert meta.sensors == {"left": "SIM-LEFT", "right": "SIM-RIGHT"}
    files = list(frame_files(directory))
    assert [(seq, name) for seq, name, _ in files] == [(0, "left"), (0, "right")]
    document = json.loads((scenes / "scene_0000.json").read_text())
    fused = []
    for _, name, path in files:
        frame = read_frame(path)
        assert frame.xyz_m.shape == (480, 640, 3) and frame.truth_ids is not None
        xyz = frame.xyz_m.reshape(-1, 3).astype(float)
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        transform = np.array(document["sensors"][name]["transform"])
        fused.append(xyz @ transform[:3, :3].T + transform[:3, 3])
    ply = np.asarray(o3d.io.read_point_cloud(str(scenes / "scene_0000.ply")).points)
    np.testing.assert_allclose(np.vstack(fused), ply, atol=1e-5)


def test_same_seed_writes_the_same_scene_and_dust_changes_it(scenes, tmp_path):
    assert main(["simulate", "--out", str(tmp_path / "a"), "--scenes", "1", "--seed", "3"]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "a" / "scene_0000.labels.npy"),
                                  np.load(scenes / "scene_0000.labels.npy"))
    assert main(["simulate", "--out", str(tmp_path / "b"), "--scenes", "1", "--seed", "3",
                 "--dust", "0.5"]) == 0
    dusty = json.loads((tmp_path / "b" / "scene_0000.json").read_text())
    clear = json.loads((scenes / "scene_0000.json").read_text())
    assert dusty["dust"] == 0.5 and dusty["n_points"] < clear["n_points"]


@pytest.mark.parametrize("argv, message", [
    (["--scenes", "0"], "--scenes"),
    (["--scenes", "two"], "--scenes"),
    (["--scenes", "1", "--dust", "1.5"], "--dust"),
    (["--scenes", "1", "--seed", "-4"], "--seed"),
])
def test_bad_arguments_are_one_line_errors_with_exit_2(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as stopped:
        code = main(["simulate", "--out", str(tmp_path), *argv])
        raise SystemExit(code)
    assert stopped.value.code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_bad_config_file_is_exit_2(tmp_path, capsys):
    site = tmp_path / "site.toml"
    site.write_text("[sim]\nrocks_per_load = 3\n")
    assert main(["simulate", "--out", str(tmp_path / "o"), "--scenes", "1",
                 "--config", str(site)]) == 2
    assert "sim.rocks_per_load" in capsys.readouterr().err
