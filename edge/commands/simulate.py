"""Write simulated scenes with ground truth, for benchmarks, tests and demos.

Per scene i: DIR/scene_XXXX.ply (fused world-frame cloud of every simulated sensor,
metres), DIR/scene_XXXX.labels.npy (int32 ground-truth rock id per PLY point, -1 for
grate, floor, flying pixels and dust), DIR/scene_XXXX.json (the rocks seen: id,
visible centroid, extent and point count, oversize flag by the sieve rule; the sensor
poses) and DIR/scene_XXXX/ (one frame per sensor in the recording format). Scene i is
generated from the seed pair (SEED, i), so each scene can be regenerated on its own.
With `[sim.layouts] vary = true` each scene is also on its own station: grate, what
surrounds it and the sensor poses drawn from the seed triple (SEED, i, 1).
"""

from __future__ import annotations

import argparse
import errno
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from tqdm import tqdm

from drivers.recording import RecordingWriter
from drivers.sim import SimWorld
from drivers.sim.layout import scene_layout
from drivers.sim.world import sim_serial, stereo_rig
from edge import __version__
from edge.arguments import COUNT, SEED, Number
from edge.config import Config, ConfigError, load_config
from edge.files import output_directory, written_whole
from edge.geometry import look_at_transform
from edge.model import Frame
from edge.stereo.depth import StereoDepth

#: the third seed word of the generator that draws a scene's dust level
DUST_STREAM = 0xD057


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--scenes", required=True, type=COUNT, help="number of scenes")
    parser.add_argument("--seed", type=SEED, default=None, help="seed (default: [sim] seed)")
    parser.add_argument("--dust", type=Number(at_least=0.0, at_most=1.0), default=None,
                        help="dust level 0..1 (default: [sim] dust)")
    parser.add_argument("--config", default=None, help="site config merged over service.toml")
    parser.add_argument("--dataset", choices=["bev"], default=None,
                        help="write a training data set instead: bev = BEV images with "
                             "instance masks as COCO JSON and YOLO polygons")


def sim_poses(config: Config) -> dict[str, np.ndarray]:
    """Sensor -> world transform of every simulated sensor (its configured mounting pose)."""
    poses = {}
    for name, sensor in config.sensors.items():
        if sensor.driver != "sim":
            continue
        try:
            poses[name] = look_at_transform(np.array(sensor.position_m),
                                            np.array(sensor.look_at_m), sensor.roll_deg)
        except ValueError as exc:
            raise ConfigError(f"config key sensors.{name}.look_at_m: {exc}") from None
    if not poses:
        raise ConfigError("config key sensors: no sensor with driver 'sim' to simulate")
    return poses


def fuse_truth(frames: dict[str, Frame], poses: dict[str, np.ndarray]
               ) -> tuple[np.ndarray, np.ndarray]:
    """All valid pixels of all frames in the world frame, with their truth ids."""
    points, labels = [], []
    for name, frame in frames.items():
        xyz = frame.xyz_m.reshape(-1, 3).astype(np.float64)
        valid = np.all(np.isfinite(xyz), axis=1)
        pose = poses[name]
        points.append(xyz[valid] @ pose[:3, :3].T + pose[:3, 3])
        labels.append(frame.truth_ids.reshape(-1)[valid].astype(np.int32))
    return np.vstack(points), np.concatenate(labels)


def ground_truth(world: SimWorld, points: np.ndarray, labels: np.ndarray) -> list[dict[str, Any]]:
    """Every rock with at least one visible point: visible centroid, extent and count."""
    rocks = []
    for rock in world.truth_rocks():
        visible = points[labels == rock.id]
        if len(visible) == 0:
            continue
        rocks.append({
            "id": rock.id,
            "centroid": visible.mean(axis=0).round(6).tolist(),
            "extent": np.ptp(visible, axis=0).round(6).tolist(),
            "n_points": len(visible),
            "oversize": rock.oversize,
            "gravel": rock.gravel,
            "dims": rock.dims_m.round(6).tolist(),
            "full_centroid": rock.centroid_m.round(6).tolist(),
            "full_extent": rock.extent_m.round(6).tolist(),
            "shape": rock.shape,
        })
    return rocks


def scene_config(config: Config, seed: int, index: int) -> Config:
    """The config scene `index` is generated with: `config` itself, or with
    `[sim.layouts] vary` a station drawn for that scene alone."""
    if not config.sim.layouts.vary:
        return config
    return scene_layout(config, seed, index)


def scene_dust(config: Config, seed: int, index: int) -> float:
    """Scene `index`'s dust level: drawn from `[sim] scene_dust` (its own generator of
    (seed, index), so the scene's rocks are the same at any level), else `[sim] dust`."""
    if not config.sim.scene_dust:
        return config.sim.dust
    low, high = config.sim.scene_dust
    return float(np.random.default_rng([seed, index, DUST_STREAM]).uniform(low, high))


def write_scene(out: Path, index: int, config: Config, seed: int, dust: float,
                poses: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Generate and write scene `index`; returns its ground-truth document. `poses`
    default to the sim sensors' configured (or, varied, drawn) mounting poses."""
    config = scene_config(config, seed, index)
    poses = sim_poses(config) if poses is None or config.sim.layouts.vary else poses
    world = SimWorld(config, seed=[seed, index])
    raw = {name: world.render(name, pose, seq=0, timestamp_s=0.0, dust=dust)
           for name, pose in poses.items()}
    stem = f"scene_{index:04d}"
    stereo = {name: stereo_rig(config, name).calibration(name) for name in poses
              if config.sensors[name].camera == "stereo"}
    recording = RecordingWriter(out / stem, {name: sim_serial(config, name) for name in poses},
                                stereo, existing="overwrite")  # the scene, generated again
    for frame in raw.values():
        recording.write(frame)
    # a stereo pair's points are its measured depth, as a blaze's are its measured ranges
    frames = {name: StereoDepth(stereo[name], config.stereo).with_depth(frame)[0]
              if name in stereo else frame for name, frame in raw.items()}
    points, labels = fuse_truth(frames, poses)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    with written_whole(out / f"{stem}.ply") as temp:
        if not o3d.io.write_point_cloud(str(temp), cloud):
            raise OSError(errno.EIO, "Open3D could not write the point cloud", str(temp))
    with written_whole(out / f"{stem}.labels.npy") as temp:
        np.save(temp, labels)
    grate = config.site.grate
    document = {
        "scene": index,
        "seed": [seed, index],
        "dust": dust,
        "software_version": __version__,
        "n_points": len(points),
        "grate": grate.model_dump(mode="json"),
        "site": config.sim.site.model_dump(mode="json"),
        "sensors": {
            name: {
                "serial": frames[name].serial,
                "transform": poses[name].round(9).tolist(),
                "valid_pixels": int(np.isfinite(frames[name].xyz_m[..., 2]).sum()),
            }
            for name in poses
        },
        "rocks": ground_truth(world, points, labels),
    }
    with written_whole(out / f"{stem}.json") as temp:
        temp.write_text(json.dumps(document, indent=1) + "\n")
    return document


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    seed = config.sim.seed if args.seed is None else args.seed
    poses = sim_poses(config)
    out = output_directory(args.out)
    if args.dataset == "bev":
        return _bev_dataset(out, config, seed, args.dust, args.scenes)
    for index in tqdm(range(args.scenes), desc="simulate", unit="scene", delay=1.0,
                      file=sys.stderr):
        dust = scene_dust(config, seed, index) if args.dust is None else args.dust
        write_scene(out, index, config, seed, dust, poses)
    return 0


def _bev_dataset(out: Path, config: Config, seed: int, dust: float | None, scenes: int
                 ) -> int:
    """`--dataset bev`: scene i (seed pair (SEED, i)) fused as the service fuses it and
    projected at `[pipeline.bev] resolution_m` (default 0.02 m), its truth as instances;
    `dust` None: each scene's own level ([sim] scene_dust)."""
    from edge.learning.bev_data import instance_map
    from edge.learning.datasets import BevDatasetWriter
    from edge.learning.scenes import configured_spec, make_scene
    from edge.perception.bev import CHANNELS, DEFAULT_RESOLUTION_M, grid_from_config, project

    grid = grid_from_config(config, config.pipeline.bev.resolution_m or DEFAULT_RESOLUTION_M)
    spec = configured_spec(config)
    with BevDatasetWriter(out, channels=CHANNELS, metres_per_pixel=grid.resolution_m,
                          source=f"edge simulate, seed {seed}") as writer:
        for index in tqdm(range(scenes), desc="simulate", unit="scene", delay=1.0,
                          file=sys.stderr):
            level = scene_dust(config, seed, index) if dust is None else dust
            cloud = make_scene(config, spec, seed, index, dust=level).cloud
            bev = project(cloud.points_m, grid, intensity=cloud.intensity)
            writer.add(f"scene_{index:04d}", bev.image,
                       instance_map(bev.pixel_of_point, cloud.truth_ids, bev.counts.shape))
    return 0
