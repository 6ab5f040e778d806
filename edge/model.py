"""The data that flows through the service, from sensor frames to break plans.

Units are metres and seconds everywhere past the drivers; invalid pixels are
NaN in every coordinate. Arrays are numpy; the dataclasses only name them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class ServiceState(enum.IntEnum):
    """What the service tells the boom controller in EDGE_STATUS (values are on the wire)."""

    BOOT = 0
    OK = 1
    DEGRADED = 2
    BLIND = 3
    FAULT = 4
    STOPPING = 5


#: `Frame.images` key of a stereo frame's rectified left picture, once its depth is made
RECTIFIED_LEFT = "rectified_left"


@dataclass(frozen=True, slots=True)
class Frame:
    """One acquisition of one sensor.

    `xyz_m` is organized (H x W x 3, float32, sensor frame, NaN invalid) for
    ToF sensors and None for 2D cameras, whose pictures are in `images`
    (e.g. {"left": ..., "right": ...} for a stereo pair, plus RECTIFIED_LEFT once its
    depth is made). `truth_ids` is the
    simulator's per-pixel rock id (-1 none), None for real sensors; for a
    simulated stereo pair it is the left camera's, with `truth_depth_m` (H x W
    float32, metres along the left camera's optical axis, NaN: nothing in range).
    """

    sensor: str
    serial: str
    seq: int
    timestamp_s: float
    xyz_m: np.ndarray | None
    intensity: np.ndarray | None = None
    confidence: np.ndarray | None = None
    images: dict[str, np.ndarray] = field(default_factory=dict)
    truth_ids: np.ndarray | None = None
    temperature_state: str | None = None
    truth_depth_m: np.ndarray | None = None
    #: the window fusion takes this frame's normals over (a stereo frame's noisier depth
    #: needs a wider one: `[stereo] normal_window_px`); None: `[fusion] normal_window_px`
    normal_window_px: int | None = None


@dataclass(frozen=True, slots=True)
class FrameSet:
    """Frames of all live sensors taken within the sync tolerance."""

    id: int
    frames: dict[str, Frame]

    @property
    def timestamp_s(self) -> float:
        """The oldest frame's time: no output may claim to be newer than its data."""
        return min(frame.timestamp_s for frame in self.frames.values())


@dataclass(frozen=True, slots=True)
class View:
    """A stereo sensor's rectified left picture and its depth, kept in a fused cloud for
    the pipelines that look at pictures (the image pipeline): pixel (row, col) of both
    is the flat pixel index the cloud's `source` names for that sensor."""

    picture: np.ndarray  # H x W uint8, rectified left camera, dust motes removed
    depth_m: np.ndarray  # H x W float32, along the rectified left camera's axis, NaN invalid


#: `FusedCloud.sensors` of a cloud read from a file (one "sensor": the file)
FILE_SENSORS = ("file",)


@dataclass(frozen=True, slots=True)
class FusedCloud:
    """World-frame points of one frame set after cropping and grate removal.

    `points_m` is N x 3 float64. `source` (N x 2 int64) names each point's
    origin as (sensor index into `sensors`, flat pixel index in that sensor's
    H x W image); for a cloud read from a file it is (0, index of the point in
    the file), so labels can always be carried back to every input point.
    `normals` may be filled by fusion where the input was organized.
    `truth_ids` carries the simulator's rock id per point when known; `intensity`
    (N float32) the sensor's intensity per point where the input had one. `views`: the
    rectified left picture and depth of each stereo sensor in `sensors`, by name.
    """

    frame_set_id: int
    timestamp_s: float
    points_m: np.ndarray
    sensors: tuple[str, ...] = ()
    source: np.ndarray | None = None
    normals: np.ndarray | None = None
    truth_ids: np.ndarray | None = None
    intensity: np.ndarray | None = None
    views: dict[str, View] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Rock:
    """One segmented boulder (or gravel piece) in the world frame."""

    id: int
    centroid_m: np.ndarray
    extent_m: np.ndarray
    n_points: int
    point_indices: np.ndarray


@dataclass(frozen=True, slots=True)
class Segmentation:
    """A segmenter's answer for one fused cloud.

    `labels` has one int32 per `FusedCloud.points_m` row: the index of its rock
    in `rocks`, or -1. `normals` (N x 3, NaN where unknown) are kept because
    planning needs them for the flat-patch search. A segmenter may aim itself (the
    image pipeline, Niu et al. 2019): `aims` maps a rock id to its break point and unit
    normal (world frame), which planning then uses instead of its flat-patch search, and
    `order_keys` maps every rock id to a key planning strikes in ascending order (the
    depth from the camera) instead of its own order.
    """

    labels: np.ndarray
    rocks: list[Rock]
    normals: np.ndarray | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)
    aims: dict[int, tuple[np.ndarray, np.ndarray]] | None = None
    order_keys: dict[int, float] | None = None


@dataclass(frozen=True, slots=True)
class Target:
    """Where and how to strike one oversize rock."""

    rock_id: int
    break_point_m: np.ndarray
    normal: np.ndarray
    difficulty: float
    order: int
    track_id: int = -1
    hard: bool = False  # no flat patch: aimed at the highest region instead
    stayed: bool = False  # oversize because it stayed on the bars (Plan.stayed), not by size


@dataclass(frozen=True, slots=True)
class Plan:
    """The answer for one frame set: every rock, and the targets in striking order.

    `aimed` False: planned without break points, because no target could leave from
    this frame set (the boom was not ready for one): no targets, only which rocks are
    oversize, which is what the target gate tracks.

    `stayed`: one flag per rock, True where the rock is oversize because it stayed on
    the bars (`edge/planning/staying.py`), not by its measured size; empty: none did."""

    frame_set_id: int
    timestamp_s: float
    rocks: list[Rock]
    oversize: list[bool]
    targets: list[Target]
    timing_ms: dict[str, float] = field(default_factory=dict)
    plan_id: int = 0
    aimed: bool = True
    stayed: list[bool] = field(default_factory=list)

    def oversize_reason(self, index: int) -> str | None:
        """Why rock `index` is oversize: "size" (the sieve rule), "stayed", or None."""
        if self.stayed and self.stayed[index]:
            return "stayed"
        return "size" if self.oversize[index] else None
