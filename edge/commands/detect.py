"""Run one perception pipeline offline and write the plan and per-point labels.

INPUT is a PLY or PCD point cloud in the world frame (metres), a recording
frame (SEQ_NAME.npz, sensor frame, placed with the config's pose of sensor
NAME), or a recording directory (one frame set per sequence number). For each
input (each frame set of a directory) it writes DIR/STEM.json (the plan) and
DIR/STEM.labels.npy (int32, one label per input point in file order: the index
of its rock in the JSON `rocks` list, or -1). For a recording the input points
are the pixels, row by row, of each sensor's image, sensors in name order; a
directory's frame sets are named STEM = DIRNAME_SEQ. A bad input (a torn or
empty frame file, arrays of disagreeing shapes, a frame set short of one of the
recording's sensors) is reported on one line naming the file and skipped; the
exit code is then 1. Every output is written whole or not at all (temporary
name, fsync, rename; the JSON last); an --out that is not a directory is exit
2, one that cannot be written or fills up exit 1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.recording import (
    RecordingError,
    frame_file_name,
    frame_files,
    read_frame,
    read_meta,
)
from edge.cloud_file import SUFFIXES, CloudFileError, read_cloud
from edge.config import Config, load_config
from edge.errors import DataError
from edge.files import output_directory, written_whole
from edge.model import Frame, FrameSet, FusedCloud, Plan
from edge.perception import SEGMENTERS, create_segmenter
from edge.perception.fusion import fuse, label_pixels, prepare_points
from edge.planning import make_plan
from edge.poses import sensor_transforms


class InputError(DataError):
    """An input that cannot be processed; the message names the file."""


@dataclass(frozen=True)
class Job:
    """One unit of work: a cloud to segment and how to map labels back to the input."""

    stem: str
    source: str
    cloud: FusedCloud
    input_points: int  # labels.npy length
    label_offsets: dict[int, int]  # cloud sensor index -> first label of that sensor
    fusion_ms: float
    depth_m: np.ndarray | None = None  # a stereo sensor's depth (STEM.depth.npy)
    #: organized input: per cloud sensor index, its frame and sensor -> world transform
    frames: tuple[tuple[Frame, np.ndarray], ...] = ()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="PLY/PCD cloud (world frame), recording frame .npz or directory")
    parser.add_argument("--config", help="site config merged over service.toml")
    parser.add_argument("--pipeline", choices=sorted(SEGMENTERS),
                        help="segmenter (default: [pipeline] name)")
    parser.add_argument("--out", required=True, help="directory for STEM.json and labels")
    parser.add_argument("--render", action="store_true",
                        help="also write STEM.png: the grate from above with rocks and targets")
    parser.add_argument("--dataset", choices=["bev"], default=None,
                        help="also write the inputs as a training data set in --out, "
                             "labelled by the pipeline (auto-labels to review): bev = BEV "
                             "images with COCO JSON and YOLO polygons")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    pipeline = args.pipeline or config.pipeline.name
    segmenter = create_segmenter(config, pipeline)
    out = output_directory(Path(args.out))
    dataset = _BevAutoLabels(out, config, pipeline) if args.dataset == "bev" else None
    failed = 0
    # the data set is finished after the last input, or removed when the command fails
    with dataset.writer if dataset is not None else contextlib.nullcontext():
        for raw in args.inputs:
            path = Path(raw)
            try:
                for job in _jobs(path, config):
                    labels = _detect(job, segmenter, pipeline, config, out,
                                     render=args.render)
                    if dataset is not None:
                        dataset.add(job, labels)
            except InputError as exc:
                print(f"edge detect: {exc}", file=sys.stderr)
                failed += 1
            except ValueError as exc:  # data the pipeline cannot take (a cloud far too big)
                print(f"edge detect: {path}: {exc}", file=sys.stderr)
                failed += 1
    return 1 if failed else 0


class _BevAutoLabels:
    """`--dataset bev`: each job's cloud as a BEV image, its instances the pipeline's
    rocks (the label most of a pixel's points carry)."""

    def __init__(self, out: Path, config: Config, pipeline: str) -> None:
        from edge.learning.datasets import BevDatasetWriter
        from edge.perception.bev import CHANNELS, DEFAULT_RESOLUTION_M, grid_from_config

        self._grid = grid_from_config(
            config, config.pipeline.bev.resolution_m or DEFAULT_RESOLUTION_M)
        self.writer = BevDatasetWriter(out, channels=CHANNELS,
                                       metres_per_pixel=self._grid.resolution_m,
                                       source=f"edge detect, auto-labels of {pipeline}")

    def add(self, job: Job, labels: np.ndarray) -> None:
        from edge.learning.bev_data import instance_map
        from edge.perception.bev import project

        bev = project(job.cloud.points_m, self._grid, intensity=job.cloud.intensity)
        self.writer.add(job.stem, bev.image,
                        instance_map(bev.pixel_of_point, labels, bev.counts.shape))


def _detect(job: Job, segmenter: Any, pipeline: str, config: Config, out: Path, *,
            render: bool = False) -> np.ndarray:
    """Segment and plan one job, write its JSON and labels; the cloud's labels."""
    if getattr(segmenter, "needs_views", False) and not job.cloud.views:
        raise InputError(f"{job.source}: the {pipeline} pipeline needs a stereo sensor's "
                         f"pictures (a recording of one), this input has none")
    started = time.perf_counter()
    segmentation = segmenter.segment(job.cloud)
    plan = make_plan(job.cloud, segmentation, config)
    timing = {"fusion": job.fusion_ms}
    timing.update({k: v for k, v in segmentation.timing_ms.items() if k != "total"})
    timing.update({k: v for k, v in plan.timing_ms.items() if k != "total"})
    timing["total"] = job.fusion_ms + (time.perf_counter() - started) * 1e3
    labels = np.full(job.input_points, -1, dtype=np.int32)
    if job.frames:  # every pixel labelled, the unsampled ones too (`label_pixels`)
        source = job.cloud.source if job.cloud.source is not None else np.empty((0, 2), int)
        for index, (frame, transform) in enumerate(job.frames):
            mine = source[:, 0] == index
            image = label_pixels(frame, transform, config, source[mine, 1],
                                 segmentation.labels[mine])
            labels[job.label_offsets[index]:job.label_offsets[index] + len(image)] = image
    elif job.cloud.source is not None and len(job.cloud.source):
        offsets = np.array([job.label_offsets[i] for i in range(len(job.cloud.sensors))])
        where = offsets[job.cloud.source[:, 0]] + job.cloud.source[:, 1]
        labels[where] = segmentation.labels
    document = {
        "source": job.source,
        "pipeline": pipeline,
        "frame_id": job.cloud.frame_set_id,
        "timing_ms": {k: round(float(v), 3) for k, v in timing.items()},
        "rocks": _rocks_json(plan, np.bincount(labels[labels >= 0],
                                               minlength=len(plan.rocks))),
    }
    model = getattr(segmenter, "model_info", None)
    if model is not None:
        document["model"] = {"name": model["name"], "sha256": model["sha256"],
                             "format": model["format"]}
    # each output whole or not at all: a reader never takes a torn file for a result
    with written_whole(out / f"{job.stem}.labels.npy") as temp:
        np.save(temp, labels)
    if job.depth_m is not None:
        with written_whole(out / f"{job.stem}.depth.npy") as temp:
            np.save(temp, job.depth_m.astype(np.float32))
    if render:
        from edge.ui.render import png_bytes, render_view
        from edge.ui.scene import build_scene

        scene = build_scene(job.cloud.points_m, plan, config.site.grate, config.ui.resolution_m)
        image = render_view(scene, config.site.grate.top_z)
        with written_whole(out / f"{job.stem}.png") as temp:
            temp.write_bytes(png_bytes(image))
    with written_whole(out / f"{job.stem}.json") as temp:  # the plan last: it names the rest
        temp.write_text(json.dumps(document, indent=2) + "\n")
    return segmentation.labels


def _rocks_json(plan: Plan, labelled: np.ndarray) -> list[dict[str, Any]]:
    """The plan's rocks as the JSON lists them; `n_points` is the number of input points
    labelled with the rock (`labelled`, by rock index): on a recording with
    `pixel_stride` > 1 that counts the unsampled pixels too."""
    targets = {target.rock_id: target for target in plan.targets}
    rocks = []
    for rock, oversize in zip(plan.rocks, plan.oversize, strict=True):
        target = targets.get(rock.id)
        rocks.append({
            "id": rock.id,
            "centroid": _vector(rock.centroid_m),
            "extent": _vector(rock.extent_m),
            "n_points": int(labelled[rock.id]),
            "oversize": bool(oversize),
            "break_point": _vector(target.break_point_m) if target else None,
            "normal": _vector(target.normal) if target else None,
            "difficulty": round(float(target.difficulty), 3) if target else None,
            "order": int(target.order) if target else None,
        })
    return rocks


def _vector(values: np.ndarray) -> list[float]:
    return [round(float(v), 5) for v in np.asarray(values).reshape(-1)]


def _jobs(path: Path, config: Config) -> Iterator[Job]:
    if path.is_dir():
        yield from _recording_jobs(path, config)
    elif not path.exists():
        raise InputError(f"{path}: no such file or directory")
    elif path.suffix.lower() in SUFFIXES:
        yield _cloud_job(path, config)
    elif path.suffix.lower() == ".npz":
        frame = _read_frame(path)
        yield _frame_set_job(path.stem, str(path), FrameSet(frame.seq, {frame.sensor: frame}),
                             config, path, _recorded_stereo(path.parent))
    else:
        raise InputError(f"{path}: not a point cloud (.ply, .pcd), recording frame (.npz) "
                         f"or recording directory")


def _cloud_job(path: Path, config: Config) -> Job:
    points = _read_cloud(path)
    started = time.perf_counter()
    cloud = prepare_points(points, config)
    return Job(path.stem, str(path), cloud, len(points), {0: 0},
               (time.perf_counter() - started) * 1e3)


def _read_cloud(path: Path) -> np.ndarray:
    """The file's points in file order, checked by the shared reader (edge.cloud_file)."""
    try:
        return read_cloud(path)
    except CloudFileError as exc:
        raise InputError(str(exc)) from None


def _read_frame(path: Path) -> Frame:
    try:
        return read_frame(path)
    except RecordingError as exc:
        raise InputError(str(exc)) from None


def _recorded_stereo(directory: Path) -> dict[str, Any]:
    """The stereo calibrations a recording's meta.json holds (none without one)."""
    try:
        return dict(read_meta(directory).stereo)
    except RecordingError:
        return {}


def _recording_jobs(directory: Path, config: Config) -> Iterator[Job]:
    try:
        meta = read_meta(directory)
    except RecordingError as exc:
        raise InputError(str(exc)) from None
    stereo = meta.stereo
    files: dict[int, dict[str, Path]] = {}
    for seq, sensor, path in frame_files(directory):
        files.setdefault(seq, {})[sensor] = path
    if not files:
        raise InputError(f"{directory}: recording has no frames")
    for seq, found in files.items():  # a frame set short of a sensor is no frame set
        missing = sorted(set(meta.sensors) - set(found))
        if missing:
            raise InputError(f"{directory}: frame set {seq} has no file for sensor "
                             f"{', '.join(missing)} ({frame_file_name(seq, missing[0])})")
    by_seq = {seq: {sensor: _read_frame(path) for sensor, path in found.items()}
              for seq, found in files.items()}
    for seq, frames in by_seq.items():
        yield _frame_set_job(f"{directory.name}_{seq:06d}", str(directory),
                             FrameSet(seq, frames), config, directory, dict(stereo))


def _with_depth(frame_set: FrameSet, config: Config, path: Path,
                recorded: dict[str, Any]) -> tuple[FrameSet, np.ndarray | None]:
    """The frame set with every stereo pair's depth cloud, and the first pair's depth
    (sensors in name order). A pair's calibration: the calibration file's [stereo], the
    recording's meta.json, a simulated sensor's rig."""
    from edge.config import ConfigError
    from edge.stereo.depth import StereoDepth
    from edge.stereo.sensor import stereo_calibration

    frames, depth = dict(frame_set.frames), None
    for name in sorted(frames):
        if "left" not in frames[name].images:
            continue
        try:
            calibration = stereo_calibration(config, name, recorded)
            frames[name], result = StereoDepth(calibration, config.stereo).with_depth(
                frames[name])
        except (ConfigError, ValueError) as exc:
            raise InputError(f"{path}: stereo sensor {name!r}: {exc}") from None
        depth = result.depth_m if depth is None else depth
    return FrameSet(frame_set.id, frames), depth


def _frame_set_job(stem: str, source: str, frame_set: FrameSet, config: Config,
                   path: Path, recorded_stereo: dict[str, Any]) -> Job:
    frame_set, depth = _with_depth(frame_set, config, path, recorded_stereo)
    transforms = sensor_transforms(config)
    for name in frame_set.frames:
        if name not in transforms:
            raise InputError(f"{path}: sensor {name!r} has no pose in the config "
                             f"(known: {', '.join(sorted(transforms)) or 'none'})")
    started = time.perf_counter()
    cloud = fuse(frame_set, transforms, config)
    fusion_ms = (time.perf_counter() - started) * 1e3
    offsets, total = {}, 0
    for index, name in enumerate(cloud.sensors):
        offsets[index] = total
        total += int(np.prod(frame_set.frames[name].xyz_m.shape[:2]))
    frames = tuple((frame_set.frames[name], transforms[name]) for name in cloud.sensors)
    return Job(stem, source, cloud, total, offsets, fusion_ms, depth, frames)
