"""`edge detect`: the docs/formats.md contract on simulated scenes, PCD files and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
from perception_support import cloud_points

from edge.cli import main

ROCK_KEYS = {"id", "centroid", "extent", "n_points", "oversize", "break_point", "normal",
             "difficulty", "order"}


def _check_plan(path: Path, labels_path: Path, input_points: int) -> dict:
    plan = json.loads(path.read_text())
    assert plan["pipeline"] == "geometric"
    assert isinstance(plan["frame_id"], int)
    assert "total" in plan["timing_ms"] and "flood_fill" in plan["timing_ms"]
    labels = np.load(labels_path)
    assert labels.dtype == np.int32 and labels.shape == (input_points,)
    assert labels.min() >= -1 and labels.max() < len(plan["rocks"])
    orders = []
    for index, rock in enumerate(plan["rocks"]):
        assert set(rock) == ROCK_KEYS and rock["id"] == index
        assert rock["n_points"] == int((labels == index).sum())
        if rock["oversize"]:
            assert len(rock["break_point"]) == 3 and len(rock["normal"]) == 3
            orders.append(rock["order"])
        else:
            assert rock["order"] is None
    assert sorted(orders) == list(range(len(orders)))
    return plan


def test_simulated_scene_through_edge_detect_matches_the_truth(simulated_scene, tmp_path):
    out = tmp_path / "out"
    ply = simulated_scene / "scene_0000.ply"
    assert main(["detect", str(ply), str(simulated_scene / "scene_0000"), "--out", str(out)]) == 0
    points = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
    plan = _check_plan(out / "scene_0000.json", out / "scene_0000.labels.npy", len(points))
    assert plan["source"] == str(ply) and plan["rocks"]
    # Every recorded pixel of both sensors gets a label (sensors in name order).
    _check_plan(out / "scene_0000_000000.json", out / "scene_0000_000000.labels.npy",
                2 * 480 * 640)
    # The biggest rocks found are simulated rocks, not grate or air.
    truth = np.load(simulated_scene / "scene_0000.labels.npy")
    labels = np.load(out / "scene_0000.labels.npy")
    assert (truth[labels == 0] >= 0).mean() > 0.95


def test_a_recording_frame_is_placed_with_its_sensor_pose(simulated_scene, tmp_path):
    frame = simulated_scene / "scene_0000" / "000000_left.npz"
    assert main(["detect", str(frame), "--out", str(tmp_path)]) == 0
    _check_plan(tmp_path / "000000_left.json", tmp_path / "000000_left.labels.npy", 480 * 640)


def test_render_writes_the_view_of_each_plan_beside_it(simulated_scene, tmp_path):
    import cv2

    assert main(["detect", str(simulated_scene / "scene_0000.ply"), "--out", str(tmp_path),
                 "--render"]) == 0
    plan = json.loads((tmp_path / "scene_0000.json").read_text())
    image = cv2.imread(str(tmp_path / "scene_0000.png"), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (600, 600, 3)  # 3 m grate, 10 mm cells, 2 px
    oversize = sum(rock["oversize"] for rock in plan["rocks"])
    red = (image[:, :, 2] > 200) & (image[:, :, 1] < 60) & (image[:, :, 0] < 60)
    assert (red.sum() > 200) == (oversize > 0)  # oversize outlines drawn in red


def test_a_recordings_labels_cover_the_pixels_the_checkerboard_left_out(simulated_scene, tmp_path):
    out = tmp_path / "out"
    assert main(["detect", str(simulated_scene / "scene_0000"), "--out", str(out)]) == 0
    labels = np.load(out / "scene_0000_000000.labels.npy").reshape(2, 480, 640)
    rows, cols = np.indices((480, 640))
    sampled = (rows + cols) % 2 == 0  # the default pixel_stride = 2
    for index, name in enumerate(["left", "right"]):
        truth = np.load(simulated_scene / "scene_0000" / f"000000_{name}.npz")["truth_ids"]
        found = labels[index] >= 0
        on_rock = truth >= 0
        assert found[on_rock & sampled].mean() > 0.8
        # a rock's unsampled pixels are labelled as often as its sampled ones
        assert found[on_rock & ~sampled].mean() > 0.97 * found[on_rock & sampled].mean()
        # and with the rock their sampled neighbours have
        left_neighbour = np.roll(labels[index], 1, axis=1)
        both = found & ~sampled & (np.roll(found, 1, axis=1)) & on_rock
        assert (labels[index][both] == left_neighbour[both]).mean() > 0.97


def test_pcd_input_labels_every_point_in_file_order(tmp_path):
    points, ids = cloud_points()
    path = tmp_path / "domes.pcd"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    assert main(["detect", str(path), "--out", str(tmp_path / "out")]) == 0
    plan = _check_plan(tmp_path / "out" / "domes.json", tmp_path / "out" / "domes.labels.npy",
                       len(points))
    labels = np.load(tmp_path / "out" / "domes.labels.npy")
    assert len(plan["rocks"]) == 3
    assert (labels[ids == -1] == -1).all()  # the bars are no rock


def test_bad_inputs_are_reported_one_line_each_and_the_rest_processed(tmp_path, capsys):
    good = tmp_path / "good.ply"
    o3d.io.write_point_cloud(str(good),
                             o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud_points()[0])))
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"\x00\x01 not a cloud")
    empty = tmp_path / "empty.pcd"
    empty.write_text("")
    header_only = tmp_path / "none.ply"
    header_only.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                           "property float y\nproperty float z\nend_header\n")
    broken_npz = tmp_path / "000001_left.npz"
    broken_npz.write_bytes(b"PK nonsense")
    unknown = tmp_path / "cloud.xyz"
    unknown.write_text("0 0 0\n")
    missing = tmp_path / "missing.ply"
    bad = [garbage, empty, header_only, broken_npz, unknown, missing]
    code = main(["detect", *map(str, bad), str(good), "--out", str(tmp_path / "out")])
    assert code == 1
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == len(bad)
    for path, line in zip(bad, errors, strict=True):
        assert line.startswith("edge detect: ") and str(path) in line
    assert (tmp_path / "out" / "good.json").exists()


def test_a_frame_of_a_sensor_without_pose_is_a_bad_input(simulated_scene, tmp_path, capsys):
    frame = np.load(simulated_scene / "scene_0000" / "000000_left.npz")
    strange = tmp_path / "000000_middle.npz"
    np.savez(strange, **{key: frame[key] for key in frame.files})
    assert main(["detect", str(strange), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert str(strange) in err and "'middle'" in err


def test_a_cloud_the_pipeline_cannot_take_is_reported_and_the_rest_processed(tmp_path, capsys):
    huge = tmp_path / "huge.ply"
    o3d.io.write_point_cloud(str(huge), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.array([[-1.0, -1.0, 0.5], [1.0, 1.0, 1.5]]))))
    config = tmp_path / "site.toml"
    config.write_text("[pipeline.geometric]\nvoxel_m = 0.001\n")
    good = tmp_path / "good.ply"
    o3d.io.write_point_cloud(str(good), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.random.default_rng(0).uniform(0.1, 0.11, (50, 3)))))
    code = main(["detect", str(huge), str(good), "--config", str(config),
                 "--out", str(tmp_path / "out")])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(huge) in err[0] and "too large" in err[0]
    assert (tmp_path / "out" / "good.json").exists()


def test_a_bad_config_exits_2(tmp_path, capsys):
    config = tmp_path / "site.toml"
    config.write_text("[pipeline.geometric]\nvoxel = 0.02\n")
    points = tmp_path / "p.ply"
    o3d.io.write_point_cloud(str(points),
                             o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud_points()[0])))
    assert main(["detect", str(points), "--config", str(config), "--out", str(tmp_path)]) == 2
    assert "pipeline.geometric.voxel" in capsys.readouterr().err
