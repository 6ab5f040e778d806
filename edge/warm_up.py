"""Loading the pipeline's compiled loops before the first frame set.

numba compiles a kernel on its first call: seconds, once per installation,
since the machine code is cached on disk (next to the sources, or in
NUMBA_CACHE_DIR: the systemd unit's cache directory). Every new process still
loads it from that cache on the first call, a few tenths of a second. Running a
stereo pair's depth, fusion, the dust score, the configured segmenter and the
planner once on a small synthetic frame at start-up moves that cost before the
sensors start, so the first real frame set meets its deadline; install.sh runs it
once so that not even the first start after an install compiles.

The contract: after `warm_up(config)` a frame set on the service's path (a stereo
pair's depth, crop on arrival, fusion, the dust score, the configured segmenter on
the config's threads, the planner) compiles no numba loop. The dome alone does not
get there: its smooth normals never give the planner a rim voxel, so `_rimmed_face`
is planned as well (tests/test_warm_up.py pins the contract on a simulated frame
set).

Then the worst case: one frame set of every configured sensor's largest frame
(`WORST_CASE_PIXELS`) in which every pixel lands inside the crop, on a bumpy pile
that spans the grate and the crop's whole height (`_worst_case_frame_set`), fused and
segmented once. What the segmenter keeps between calls (`geometric._Workspace`: the
dense grid arrays, the neighbour-pair buffers) is then at its largest before the
first real frame set, so the heaviest pile of the day grows nothing there; with
only the dome, the resident set rose with each pile larger than any before (+40 MiB
over a simulator-driven run's first 15 minutes).

And the worst plan: as many oversize rocks as one plan can carry to the boom (the
protocol's target index range, `worst_case_targets`), each with more points than
`planning.max_rock_points`, planned, gated to release every target and encoded for
the wire once in the planning thread (`plan_worst_case`), so that thread's heap is at
its high-water mark before the first real plan. The planner's temporaries grow with
the number of targets and their points; its thread's heap stays at the largest plan
seen, so without this the resident set rose with each plan of more oversize rocks
than any before (+11.9 MiB in three steps over a simulator-driven run's 5-30 minutes,
each with 8-12 oversize rocks on the grate).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from edge.config import Config
from edge.model import Frame, FrameSet, FusedCloud, Plan, Segmentation
from edge.stereo.sensor import has_stereo, is_stereo, stereo_calibration

#: the synthetic frame: pixels per side and spacing on the grate, dome size
WARM_UP_PIXELS = (120, 100)
WARM_UP_SPACING_M = 0.01  # a real sensor's spacing: normals see no depth edge
WARM_UP_DOME_RADIUS_M = 0.45
WARM_UP_DOME_HEIGHT_M = 0.4
#: the synthetic sensor's height above the grate top (fusion turns normals towards it)
WARM_UP_SENSOR_HEIGHT_M = 3.0
#: the warm-up stereo pair: the right picture is the left one shifted this far
WARM_UP_STEREO_SHIFT_PX = 8
#: the rimmed face: side, point spacing, width of the band that mixes normals
RIMMED_FACE_SIDE_M = 0.2
RIMMED_FACE_SPACING_M = 0.005
RIMMED_FACE_BAND_M = 0.04
#: the worst-case frame: the largest a sensor gives (the blaze-101's, the stereo rig's)
WORST_CASE_PIXELS = (640, 480)
#: the worst-case pile: its top this far below the crop's, bumps of this height and period
WORST_CASE_TOP_MARGIN_M = 0.05
WORST_CASE_BUMP_M = 0.15
WORST_CASE_BUMP_PERIOD_M = 0.6
#: the worst plan's rocks: domes in a square grid over the grate, this share of a grid
#: cell wide, seen at this point spacing (a dome of the default grate: 11k points)
WORST_PLAN_DOME_SHARE = 0.8
WORST_PLAN_SPACING_M = 0.005


log = logging.getLogger(__name__)

#: a stage running longer than this is compiling (loading from the cache takes tenths)
COMPILING_AFTER_S = 2.0
#: how often a compiling stage says it is still at it
PROGRESS_EVERY_S = 10.0
#: the stages `warm_up` announces: fusion, segmentation, planning, the worst case (the
#: service's warm-up leaves the last to its perception thread: one fewer)
WARM_UP_STAGES = 4


def warm_up(config: Config, on_stage: Callable[[str], None] | None = None,
            segmenter: Any = None, worst_case: bool = True) -> float:
    """Run the whole pipeline once on a dome in the middle of the grate (planned from the
    geometric segmenter's rocks where the configured one sees none: the image pipeline
    without a picture), the planner on a face with a rim, and at a station with a
    stereo pair its depth; seconds taken. Afterwards a frame set compiles nothing (the
    module's contract), and then, with `worst_case`, the segmenter once on the worst
    case (`segment_worst_case`; the service runs that in its perception thread
    instead). `on_stage(name)` is called as each stage (fusion, segmentation, planning,
    the worst case) begins; `segmenter`: the one the service will use (default: made
    from the config), so a model's session is made once and its buffers grow here."""
    from edge.health.dust import DustMonitor
    from edge.perception import create_segmenter
    from edge.perception.fusion import fuse
    from edge.perception.geometric import GeometricSegmenter
    from edge.planning import make_plan
    from edge.planning.break_point import find_break_point

    announce = on_stage or (lambda _name: None)
    start_s = time.monotonic()
    frame_set = FrameSet(0, {"warm-up": _dome_frame(config)})
    pose = _sensor_pose(config)
    announce("fusion")
    _stereo_depth(config)  # the stereo frames' way to fusion
    cloud = fuse(frame_set, {"warm-up": pose}, config)
    DustMonitor(config, pose).update(frame_set.frames["warm-up"])  # each frame's too
    announce(f"segmentation ({config.pipeline.name})")
    segmenter = create_segmenter(config) if segmenter is None else segmenter
    segmentation = segmenter.segment(cloud)
    if not segmentation.rocks:  # the image pipeline's: the dome has no picture to see
        segmentation = GeometricSegmenter(config).segment(cloud)
    announce("planning")
    make_plan(cloud, segmentation, config)
    find_break_point(*_rimmed_face(config), config.planning)
    if worst_case:
        announce(f"segmentation ({config.pipeline.name}) of the worst case")
        segment_worst_case(config, segmenter)
    return time.monotonic() - start_s


def segment_worst_case(config: Config, segmenter: Any) -> None:
    """Fuse and segment `_worst_case_frame_set` once, in the calling thread: the
    segmenter's buffers and that thread's share of the C heap (its malloc arena) grow to
    what the largest cloud needs, before any real frame set."""
    from edge.perception.fusion import fuse

    worst = _worst_case_frame_set(config)
    segmenter.segment(fuse(worst, dict.fromkeys(worst.frames, _sensor_pose(config)), config))


def worst_case_targets() -> int:
    """The most targets one plan can carry: the boom protocol's target index range."""
    from edge.boomlink.codec import TARGET, message

    return int(message(TARGET).get_signal_by_name("Index").maximum) + 1


def worst_plan_input(config: Config, segmenter: Any) -> tuple[FusedCloud, Segmentation]:
    """The cloud and segmentation of `worst_case_targets` oversize domes in a square grid
    over the grate (`_worst_plan_frame`), segmented by `segmenter` in the calling thread
    (the geometric segmenter where it finds fewer: the image pipeline without a
    picture), for `plan_worst_case` to plan in the planning thread."""
    from edge.perception.fusion import fuse
    from edge.perception.geometric import GeometricSegmenter

    frame_set = FrameSet(0, {"warm-up": _worst_plan_frame(config)})
    cloud = fuse(frame_set, {"warm-up": _sensor_pose(config)}, config)
    segmentation = segmenter.segment(cloud)
    if len(segmentation.rocks) < worst_case_targets():
        segmentation = GeometricSegmenter(config).segment(cloud)
    return cloud, segmentation


def plan_worst_case(config: Config, cloud: FusedCloud, segmentation: Segmentation) -> int:
    """Plan `worst_plan_input`'s pile once per `planning.confirm_frames`, through a gate of
    its own until it releases every target, and encode the released plan as EDGE_TARGET
    records (nothing is sent), all in the calling thread: the planner's temporaries,
    the gate's tracks and the encoder's records at their most before any real plan.
    The targets released: `worst_case_targets` on a grate with room for them."""
    from edge.boomlink.records import PlanEncoder
    from edge.planning import TargetGate, make_plan

    gate = TargetGate(config.planning)
    released: Plan | None = None
    for frame in range(config.planning.confirm_frames):
        plan = make_plan(dataclasses.replace(cloud, timestamp_s=float(frame)), segmentation,
                         config)
        released = gate.update(plan, plan.timestamp_s, allowed=True)
    assert released is not None  # confirm_frames >= 1
    PlanEncoder(config.can).records(released, 1)
    return len(released.targets)


class WarmUpProgress:
    """Says what the warm-up is doing when it is compiling, and nothing when it is not.

    A stage past `COMPILING_AFTER_S` is compiling (the first run after an install):
    one line then, and one every `PROGRESS_EVERY_S` while it lasts. A warm start
    loads every stage in well under that and logs nothing here.
    """

    def __init__(self, say: Callable[[str], None] = log.info,
                 clock: Callable[[], float] = time.monotonic,
                 stages: int = WARM_UP_STAGES) -> None:
        self._say, self._clock, self._stages = say, clock, stages
        self._lock = threading.Lock()
        self._stage: str | None = None
        self._stage_s = 0.0
        self._start_s = clock()
        self._said_s: float | None = None
        self._stages_done = 0

    def stage(self, name: str) -> None:
        with self._lock:
            self._stage, self._stage_s, self._said_s = name, self._clock(), None
            self._stages_done += 1

    def poll(self) -> None:
        """Called about once a second while the warm-up runs."""
        with self._lock:
            if self._stage is None:
                return
            now_s = self._clock()
            running_s = now_s - self._stage_s
            if running_s < COMPILING_AFTER_S:
                return
            if self._said_s is not None and now_s - self._said_s < PROGRESS_EVERY_S:
                return
            first = self._said_s is None
            self._said_s = now_s
            stage, done, total_s = self._stage, self._stages_done, now_s - self._start_s
        if first:
            self._say(f"compiling the pipeline's loops (first run after an install only, "
                      f"cached afterwards): stage {done}/{self._stages}, {stage}")
        else:
            self._say(f"still compiling: stage {done}/{self._stages}, {stage}, "
                      f"{total_s:.0f} s so far")

    def run_with(self, work: Callable[[Callable[[str], None]], float]) -> float:
        """Run `work(on_stage)`, polling from a helper thread until it returns."""
        done = threading.Event()

        def ticker() -> None:
            while not done.wait(1.0):
                self.poll()

        thread = threading.Thread(target=ticker, name="warm-up progress", daemon=True)
        thread.start()
        try:
            return work(self.stage)
        finally:
            done.set()
            thread.join(2.0)


def _sensor_pose(config: Config) -> np.ndarray:
    """Sensor -> world transform of the synthetic sensor: `WARM_UP_SENSOR_HEIGHT_M` above
    the middle of the grate, its axes along the world's."""
    grate = config.site.grate
    pose = np.eye(4)
    pose[:3, 3] = ((grate.x_range[0] + grate.x_range[1]) / 2,
                   (grate.y_range[0] + grate.y_range[1]) / 2,
                   grate.top_z + WARM_UP_SENSOR_HEIGHT_M)
    return pose


def _dome_frame(config: Config) -> Frame:
    """An organized image of an oversize dome on the grate top, with the grate around
    it, as a ToF sensor straight above would see it, in that sensor's frame
    (`_sensor_pose`); at a station with a stereo pair, as a stereo frame (its normal
    window), which fusion crops as the service's frames there."""
    grate = config.site.grate
    centre_x = (grate.x_range[0] + grate.x_range[1]) / 2
    centre_y = (grate.y_range[0] + grate.y_range[1]) / 2
    width, height = WARM_UP_PIXELS
    x = centre_x + (np.arange(width) - width / 2) * WARM_UP_SPACING_M
    y = centre_y + (np.arange(height) - height / 2) * WARM_UP_SPACING_M
    xx, yy = np.meshgrid(x, y)
    inside = 1.0 - ((xx - centre_x) ** 2 + (yy - centre_y) ** 2) / WARM_UP_DOME_RADIUS_M ** 2
    zz = grate.top_z + WARM_UP_DOME_HEIGHT_M * np.sqrt(np.clip(inside, 0.0, None))
    return _seen_from_above(config, "warm-up", np.stack([xx, yy, zz], axis=2))


def _worst_case_frame_set(config: Config) -> FrameSet:
    """One frame per configured sensor, as the synthetic sensor (`_sensor_pose`) would see
    the largest cloud the pipeline can get: `WORST_CASE_PIXELS`, every pixel a point
    inside the crop (the grate's area, from `fusion.above_top_m` to `max_height_m`
    above its top), on a pile of bumps that rises from the grate's edges to the crop's
    top, so the voxel grid spans the whole crop and the voxels cover a surface steeper
    and larger than a real load's. The frames of different sensors see the pile from
    pixel grids offset by half a pixel, as two cameras' pixels never coincide."""
    grate, fusion = config.site.grate, config.fusion
    width, height = WORST_CASE_PIXELS
    low_z = grate.top_z + fusion.above_top_m + WORST_CASE_TOP_MARGIN_M
    top_z = grate.top_z + fusion.max_height_m - WORST_CASE_TOP_MARGIN_M
    (x0, x1), (y0, y1) = grate.x_range, grate.y_range
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    reach = np.hypot(x1 - x0, y1 - y0) / 2
    frames = {}
    names = sorted(config.sensors) or ["warm-up"]
    for index, name in enumerate(names):
        offset = 0.5 * (index % 2)
        x = x0 + (np.arange(width) + 0.25 + offset / 2) * (x1 - x0) / width
        y = y0 + (np.arange(height) + 0.25 + offset / 2) * (y1 - y0) / height
        xx, yy = np.meshgrid(x, y)
        rise = 1.0 - np.hypot(xx - centre[0], yy - centre[1]) / reach
        bumps = (np.sin(2 * np.pi * xx / WORST_CASE_BUMP_PERIOD_M)
                 * np.cos(2 * np.pi * yy / WORST_CASE_BUMP_PERIOD_M))
        zz = low_z + (top_z - low_z - WORST_CASE_BUMP_M) * rise + WORST_CASE_BUMP_M * (
            0.5 + 0.5 * bumps)
        frames[name] = _seen_from_above(
            config, name, np.stack([xx, yy, np.clip(zz, low_z, top_z)], axis=2))
    return FrameSet(0, frames)


def _worst_plan_frame(config: Config) -> Frame:
    """An organized image of `worst_case_targets` domes on the grate top, in the smallest
    square grid that holds them, each `WORST_PLAN_DOME_SHARE` of a cell wide and as high
    as wide (within the crop): oversize on any grate wider than about three meshes per
    grid row. As the synthetic sensor (`_sensor_pose`) sees it at `WORST_PLAN_SPACING_M`."""
    grate = config.site.grate
    (x0, x1), (y0, y1) = grate.x_range, grate.y_range
    per_row = math.ceil(math.sqrt(worst_case_targets()))
    cell_x, cell_y = (x1 - x0) / per_row, (y1 - y0) / per_row
    radius = WORST_PLAN_DOME_SHARE * min(cell_x, cell_y) / 2
    height = min(2 * radius, config.fusion.max_height_m - WORST_CASE_TOP_MARGIN_M)
    x = x0 + (np.arange(int(round((x1 - x0) / WORST_PLAN_SPACING_M))) + 0.5) * WORST_PLAN_SPACING_M
    y = y0 + (np.arange(int(round((y1 - y0) / WORST_PLAN_SPACING_M))) + 0.5) * WORST_PLAN_SPACING_M
    xx, yy = np.meshgrid(x, y)
    zz = np.full_like(xx, grate.top_z)
    for index in range(worst_case_targets()):
        centre_x = x0 + (index % per_row + 0.5) * cell_x
        centre_y = y0 + (index // per_row + 0.5) * cell_y
        inside = 1.0 - ((xx - centre_x) ** 2 + (yy - centre_y) ** 2) / radius ** 2
        zz = np.maximum(zz, grate.top_z + height * np.sqrt(np.clip(inside, 0.0, None)))
    return _seen_from_above(config, "warm-up", np.stack([xx, yy, zz], axis=2))


def _seen_from_above(config: Config, sensor: str, world_xyz_m: np.ndarray) -> Frame:
    """`world_xyz_m` (H x W x 3, the world frame) as the synthetic sensor (`_sensor_pose`)
    sees it: in that sensor's frame; at a station with a stereo pair with its normal
    window, since such a station fuses every frame as a stereo frame's (image normals)."""
    window_px = config.stereo.normal_window_px if has_stereo(config) else None
    xyz = world_xyz_m - _sensor_pose(config)[:3, 3]
    return Frame(sensor=sensor, serial="warm-up", seq=0, timestamp_s=time.monotonic(),
                 xyz_m=xyz.astype(np.float32), normal_window_px=window_px)


def _stereo_depth(config: Config) -> None:
    """Depth of a textured pair at the first stereo sensor's calibration, as its
    acquisition thread computes it for every pair (`edge.stereo.depth`); nothing at a
    station without one."""
    from edge.stereo.depth import StereoDepth

    name = next((name for name in config.sensors if is_stereo(config, name)), None)
    if name is None:
        return
    depth = StereoDepth(stereo_calibration(config, name), config.stereo)
    shape = (depth.geometry.height, depth.geometry.width)
    left = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    depth.compute(left, np.roll(left, -WARM_UP_STEREO_SHIFT_PX, axis=1))


def _rimmed_face(config: Config) -> tuple[np.ndarray, np.ndarray]:
    """(points, normals) of a flat square face on the grate top whose outer band mixes
    upward and sideways normals point by point, so that every planning voxel there holds
    upward points but no upward sum: rim voxels, as a real rock's edge gives them. Only
    such a face runs the planner's rim step (`patch_kernels.touching`), which a dome's
    smooth normals never reach."""
    grate = config.site.grate
    steps = int(round(RIMMED_FACE_SIDE_M / RIMMED_FACE_SPACING_M))
    offsets = np.arange(steps) * RIMMED_FACE_SPACING_M
    ii, jj = np.meshgrid(np.arange(steps), np.arange(steps), indexing="ij")
    xx, yy = np.meshgrid(grate.x_range[0] + offsets, grate.y_range[0] + offsets, indexing="ij")
    points = np.stack([xx, yy, np.full_like(xx, grate.top_z)], axis=2).reshape(-1, 3)
    band = int(round(RIMMED_FACE_BAND_M / RIMMED_FACE_SPACING_M))
    in_band = np.minimum(np.minimum(ii, jj), np.minimum(steps - 1 - ii, steps - 1 - jj)) < band
    sideways = (in_band & ((ii + jj) % 2 == 1)).reshape(-1)
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    normals[sideways] = (1.0, 0.0, 0.0)
    return points, normals


if __name__ == "__main__":  # install.sh: fill the service's cache once, as its user
    import sys

    from edge.config import ConfigError, load_config

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        seconds = WarmUpProgress().run_with(lambda on_stage: warm_up(load_config(), on_stage))
    except ConfigError as exc:
        sys.exit(f"edge.warm_up: {exc}")
    print(f"compiled pipeline loops ready in {seconds:.1f} s")
