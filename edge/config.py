"""Typed service configuration: the built-in `service.toml` merged with a site file.

Every table is a pydantic model that forbids unknown keys, so a typo in the
field is an error that names the key path (and the line in the file) instead
of a silently ignored setting. Each subsystem owns one section model here; a
sensor table is the model of its driver (drivers/<driver>_config.py), chosen by
its `driver` key from the driver registry.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import (
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from drivers import BACKENDS, sensor_config_models
from edge.config_types import (
    AtLeastOneOrInf,
    Fraction,
    Matrix4,
    NonNegativeFloat,
    NonNegativeOrInf,
    PositiveFloat,
    Section,
    StereoBaseline,
)
from edge.errors import CommandError

DEFAULT_CONFIG_PATH = Path(__file__).with_name("service.toml")


class ConfigError(CommandError):
    """A configuration that cannot be used; the message is one line naming the key."""

    exit_code = 2


def check_rigid(matrix: Matrix4 | None) -> Matrix4 | None:
    """A 4 x 4 rigid transform: finite, orthonormal rotation with det +1, last row 0 0 0 1.
    Anything else (a scale, a shear, a mirror) would put the boom somewhere else than the
    transform claims."""
    if matrix is None:
        return None
    import numpy as np

    values = np.asarray(matrix, dtype=float)
    if not np.all(np.isfinite(values)):
        raise ValueError("must be finite")
    rotation = values[:3, :3]
    if not np.allclose(values[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError("the last row must be [0, 0, 0, 1]")
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or \
            np.linalg.det(rotation) <= 0:
        raise ValueError("not rigid: the rotation must be orthonormal with determinant +1 "
                         "(no scale, shear or mirror)")
    return matrix


def _ordered_range(value: tuple[float, float], what: str) -> tuple[float, float]:
    if value[0] >= value[1]:
        raise ValueError(f"{what} must be [low, high] with low < high")
    return value


# --- site -----------------------------------------------------------------------------


class GrateConfig(Section):
    x_range: tuple[float, float] = (-1.5, 1.5)
    y_range: tuple[float, float] = (-1.5, 1.5)
    top_z: float = 0.0
    mesh_m: PositiveFloat = 0.5
    bar_width_m: PositiveFloat = 0.12
    floor_z: float = -1.2
    #: grizzly: parallel bars along world y; grid: cross bars along x too (square openings)
    kind: Literal["grizzly", "grid"] = "grizzly"

    @model_validator(mode="after")
    def _check(self) -> GrateConfig:
        _ordered_range(self.x_range, "x_range")
        _ordered_range(self.y_range, "y_range")
        if self.floor_z >= self.top_z:
            raise ValueError("floor_z must be below top_z")
        return self


class SiteConfig(Section):
    grate: GrateConfig = GrateConfig()


# --- sensors --------------------------------------------------------------------------


def _driver_of(value: Any) -> str | None:
    if isinstance(value, dict):
        return value.get("driver")
    return getattr(value, "driver", None)


#: One sensor table: the model of the driver its `driver` key names, each driver's own
#: (drivers.BACKENDS), so a key only another driver reads is an unknown key.
SensorConfig = Annotated[
    Union[tuple(Annotated[model, Tag(name)]  # noqa: UP007 (a Union built at run time)
                for name, model in sensor_config_models().items())],
    Discriminator(_driver_of),
]


class SimSiteConfig(Section):
    """What surrounds the simulated grate ([sim.site]); see docs/simulator.md.

    station: a floor flush with the bar tops around the grate, a walled pit below;
    floor: the grate stands free over an open floor at [site.grate] floor_z that
    reaches `floor_margin_m` past it (a bin, ore, a crusher floor); deck: that floor
    and a deck beside the grate on `deck_side`, its top `deck_offset_m` from the bars'.
    """

    surround: Literal["station", "floor", "deck"] = "station"
    floor_margin_m: PositiveFloat = 3.0
    deck_offset_m: float = 0.4
    deck_side: Literal["+x", "-x", "+y", "-y"] = "+x"
    deck_width_m: PositiveFloat = 3.0
    deck_gap_m: NonNegativeFloat = 0.2

    @model_validator(mode="after")
    def _check(self) -> SimSiteConfig:
        if self.surround == "deck" and abs(self.deck_offset_m) < 0.05:
            raise ValueError("deck_offset_m must be at least 0.05 m from the bar tops")
        return self


class SimLayoutsConfig(Section):
    """Ranges `edge simulate` samples a site and a sensor layout from per scene when
    `vary` is true ([sim.layouts]); see docs/simulator.md."""

    vary: bool = False
    kinds: tuple[Literal["grizzly", "grid"], ...] = ("grizzly", "grid")
    surrounds: tuple[Literal["station", "floor", "deck"], ...] = ("station", "floor", "deck")
    bar_width_m: tuple[PositiveFloat, PositiveFloat] = (0.08, 0.16)
    mesh_m: tuple[PositiveFloat, PositiveFloat] = (0.35, 0.6)
    floor_drop_m: tuple[PositiveFloat, PositiveFloat] = (0.8, 2.0)
    deck_offset_m: tuple[PositiveFloat, PositiveFloat] = (0.2, 0.8)  # either sign
    sensor_height_m: tuple[PositiveFloat, PositiveFloat] = (2.5, 5.0)
    baseline_m: tuple[PositiveFloat, PositiveFloat] = (0.5, 3.0)
    # each sim stereo pair's own left-to-right baseline (None: its configured one)
    stereo_baseline_m: tuple[StereoBaseline, StereoBaseline] | None = None
    yaw_deg: tuple[float, float] = (0.0, 360.0)
    roll_deg: tuple[float, float] = (-180.0, 180.0)
    centre_offset_m: tuple[NonNegativeFloat, NonNegativeFloat] = (0.0, 1.2)
    aim_scatter_m: NonNegativeFloat = 0.3

    @model_validator(mode="after")
    def _check(self) -> SimLayoutsConfig:
        if not self.kinds or not self.surrounds:
            raise ValueError("kinds and surrounds must not be empty")
        for key in ("bar_width_m", "mesh_m", "floor_drop_m", "deck_offset_m",
                    "sensor_height_m", "baseline_m", "stereo_baseline_m", "yaw_deg", "roll_deg",
                    "centre_offset_m"):
            low, high = getattr(self, key) or (0, 0)
            if low > high:
                raise ValueError(f"{key} must be [min, max] with min <= max")
        return self


#: rock shape families of the simulator (drivers/sim/shapes.py)
RockShape = Literal["faceted", "slab", "elongated", "cobble", "tipped", "irregular"]


class SimConfig(Section):
    """The simulated station (driver "sim", `edge simulate`); see docs/simulator.md."""

    seed: Annotated[int, Field(ge=0)] = 7
    rocks: tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=0)]] = (1, 12)
    rock_size_m: tuple[PositiveFloat, PositiveFloat] = (0.3, 1.0)
    #: relative weight of each shape family among the boulders (absent: 0)
    rock_shapes: dict[RockShape, NonNegativeFloat] = {"faceted": 1.0}
    #: reflectivity at 940 nm per rock (the intensity image's brightness), [min, max]
    rock_reflectivity: tuple[Fraction, Fraction] = (0.25, 0.5)
    #: a load's spread (standard deviation of the boulders' positions) as a fraction
    #: of the grate's smaller side, [min, max] per load: small = tight piles
    pile_spread: tuple[Fraction, Fraction] = (0.25, 0.25)
    #: a dumped boulder resting higher than this above the bars after its rolls walks on
    #: downhill (0: off), so tight loads of many rocks heap up instead of towering
    slump_above_m: NonNegativeFloat = 0.0
    gravel: Annotated[int, Field(ge=0)] = 20
    dust: Fraction = 0.0
    #: `edge simulate`: each scene's dust level drawn from [min, max] (empty: `dust`)
    scene_dust: tuple[()] | tuple[Fraction, Fraction] = ()
    load_interval_s: PositiveFloat = 30.0
    clear_delay_s: NonNegativeFloat = 3.0
    process: bool = True
    #: with service.realtime_priority > 0, the render process's cameras at SCHED_FIFO one
    #: above the frame path (drivers/sim/station.py, camera_priority)
    realtime_cameras: bool = True
    site: SimSiteConfig = SimSiteConfig()
    layouts: SimLayoutsConfig = SimLayoutsConfig()

    @model_validator(mode="after")
    def _check(self) -> SimConfig:
        if self.rocks[0] > self.rocks[1]:
            raise ValueError("rocks must be [min, max] with min <= max")
        for key in ("rock_size_m", "rock_reflectivity", "pile_spread", "scene_dust"):
            value = getattr(self, key)
            if value and value[0] > value[1]:
                raise ValueError(f"{key} must be [min, max] with min <= max")
        if not any(weight > 0 for weight in self.rock_shapes.values()):
            raise ValueError("rock_shapes needs at least one family with a weight above 0")
        return self


class StereoConfig(Section):
    """Depth from a stereo pair (edge/stereo): rectified images -> depth -> organized cloud."""

    method: Literal["plane_sweep", "sgbm"] = "plane_sweep"
    z_min_m: PositiveFloat = 2.0         # nearest plane / largest disparity searched
    z_max_m: PositiveFloat = 6.0         # farthest plane / smallest disparity searched
    window_px: Annotated[int, Field(ge=3, le=31)] = 5  # cost aggregation window (odd)
    window_shift_px: Annotated[int, Field(ge=0, le=8)] = 1  # plane sweep: shiftable windows
    downsample: Literal[1, 2, 4] = 2     # plane sweep on the pair this many times smaller
    # ... but no smaller than leaves the farthest plane this much disparity (pixels at
    # the swept scale; short baselines sweep finer, the window widened alike; 0: off)
    min_swept_disparity_px: NonNegativeFloat = 9.0
    lr_max_diff_px: NonNegativeFloat = 1.0  # left-right consistency: larger disagreement is NaN
    min_texture: NonNegativeFloat = 2.0  # window intensity std (0-255) below this is NaN
    uniqueness: Fraction = 0.03          # best cost must beat the second best by this fraction
    # the depth cloud's normal window (pixels; [fusion] normal_window_px is a ToF frame's)
    normal_window_px: Annotated[int, Field(ge=3, le=31)] = 13
    # the cloud leaves out the pixels within this many of a depth edge (0: off) ...
    edge_band_px: Annotated[int, Field(ge=0, le=15)] = 3
    edge_step_m: PositiveFloat = 0.05  # ... where depths 1 pixel apart differ by more
    # ... or across a row's invalid run of up to this many pixels (its farther side's depth;
    # the unmatched strip beside a nearer rock; 0: only valid neighbours)
    edge_gap_px: Annotated[int, Field(ge=0, le=64)] = 8

    @model_validator(mode="after")
    def _check(self) -> StereoConfig:
        if self.z_min_m >= self.z_max_m:
            raise ValueError("z_min_m must be below z_max_m")
        if self.window_px % 2 == 0:
            raise ValueError("window_px must be odd")
        return self


class CalibrationConfig(Section):
    """`edge calibrate`: registration, zero adjustment and the quality it insists on."""

    file: str = ""
    reference: str = ""
    frames: Annotated[int, Field(ge=1)] = 5
    feature_voxel_m: PositiveFloat = 0.05
    icp_voxels_m: tuple[PositiveFloat, ...] = (0.08, 0.04, 0.02, 0.015)
    min_fitness: Fraction = 0.3
    max_rmse_m: PositiveFloat = 0.025
    stereo_max_rmse_m: PositiveFloat = 0.03  # ... where a stereo sensor's depth takes part
    max_see_through: Fraction = 0.004
    rough_tolerance_m: PositiveFloat = 0.10  # how far a rough pose may be off, per sensor
    rough_tolerance_deg: Annotated[float, Field(gt=0, le=45)] = 5.0
    plane_distance_m: PositiveFloat = 0.02
    max_tilt_deg: Annotated[float, Field(gt=0, le=90)] = 15.0
    min_grate_size_m: PositiveFloat = 1.0
    check_max_rmse_m: PositiveFloat = 0.015
    stereo_max_rms_px: PositiveFloat = 0.5
    boom_max_residual_m: PositiveFloat = 0.010
    boom_touch_timeout_s: PositiveFloat = 300.0

    @model_validator(mode="after")
    def _check(self) -> CalibrationConfig:
        if not self.icp_voxels_m or list(self.icp_voxels_m) != sorted(self.icp_voxels_m)[::-1]:
            raise ValueError("icp_voxels_m must list voxel sizes from coarse to fine")
        return self


# --- perception -----------------------------------------------------------------------


class FusionConfig(Section):
    """Sensor frames -> one world-frame cloud of what lies on the grate."""

    floor_removal: Literal["grate", "ransac"] = "grate"
    above_top_m: NonNegativeFloat = 0.02
    max_height_m: PositiveFloat = 2.0
    ransac_distance_m: PositiveFloat = 0.02
    ransac_iterations: Annotated[int, Field(ge=10)] = 200
    pixel_stride: Annotated[int, Field(ge=1, le=8)] = 2
    normal_window_px: Annotated[int, Field(ge=3, le=31)] = 5
    normal_max_step_m: NonNegativeFloat = 0.06
    normal_speckle_m: NonNegativeFloat = 0.06
    normal_radius_m: PositiveFloat = 0.05
    normal_max_variation: Fraction = 0.045
    normal_noise_m: NonNegativeFloat = 0.012
    frame_normal_noise_m: NonNegativeFloat = 0.010


class GeometricConfig(Section):
    """Lampinen & Mattila 2021 boulder clustering; the defaults are the paper's values."""

    outlier_radius_m: PositiveFloat = 0.05
    outlier_min_neighbors: Annotated[int, Field(ge=0)] = 4
    voxel_m: PositiveFloat = 0.02
    seed_radius_m: PositiveFloat = 0.13
    seed_normal_z_min: Fraction = 0.75
    search_radius_m: PositiveFloat = 0.045
    angle_threshold_deg: Annotated[float, Field(gt=0, le=180)] = 40.0
    normal_z_threshold: Fraction = 0.80
    depth_threshold_m: NonNegativeFloat = 0.02
    height_tolerance_m: NonNegativeFloat = 0.005
    merge_overlap: Fraction = 0.5
    merge_distance_m: NonNegativeFloat = 0.31
    merge_distance_min_contacts: Annotated[int, Field(ge=0)] = 4
    min_cluster_points: Annotated[int, Field(ge=1)] = 10
    merge_max_concave: Fraction = 0.15
    convexity_tolerance_deg: Annotated[float, Field(ge=0, lt=180)] = 10.0
    fragment_rounds: Annotated[int, Field(ge=0)] = 4
    fill_concavity_deg: Annotated[float, Field(gt=0, le=180)] = 2.0
    merge_min_contacts: Annotated[int, Field(ge=0)] = 30
    merge_seam_max_concave: Fraction = 0.02
    merge_min_convex_lead: Annotated[int, Field(ge=0)] = 5
    seed_plane_margin_m: NonNegativeOrInf = 0.01
    seed_plane_mutual: bool = True
    fill_seed_concavity_deg: Annotated[float, Field(gt=0, le=180)] = 15.0
    voxel_normals: bool = True
    lobe_max_creased: Fraction = 0.1
    lobe_min_seam_ratio: NonNegativeOrInf = 0.5
    lobe_min_seam_depth_m: NonNegativeFloat = 0.01
    lobe_max_seam_depth_m: NonNegativeFloat = 0.3
    threads: Annotated[int, Field(ge=1, le=64)] = 2  # the per-voxel loops' threads


class BevConfig(Section):
    """Kern et al. 2024: the fused cloud as a bird's-eye-view image, instance masks from an
    ONNX model (onnxruntime), masks back to the points; see docs/learned.md."""

    side_range_m: tuple[float, float] | None = None  # world y covered; None: [site.grate]
    fwd_range_m: tuple[float, float] | None = None  # world x covered; None: [site.grate]
    resolution_m: PositiveFloat | None = None  # metres per pixel; None: the model card's
    height_range_m: tuple[float, float] = (0.0, 1.5)  # world z clip of the height channel
    model: str = ""  # ONNX file (its NAME.card.json beside it); "": the shipped model
    threads: Annotated[int, Field(ge=1, le=64)] = 2  # onnxruntime intra-op threads
    # mean: per mask, its points' mean; v2: per mask after SOR; v1: K-means, K = masks
    centroids: Literal["mean", "v1", "v2"] = "mean"
    sor_neighbors: Annotated[int, Field(ge=1)] = 16
    sor_std_ratio: PositiveFloat = 1.0
    sor_max_points: Annotated[int, Field(ge=16)] = 500
    foreground_min: Annotated[float, Field(gt=0, lt=1)] = 0.4
    centre_min: Annotated[float, Field(gt=0, lt=1)] = 0.2
    # edge format: how pixels group; auto: "distance" for a model with that plane, else centres
    grouping: Literal["auto", "centres", "boundary", "distance"] = "auto"
    boundary_max: Annotated[float, Field(gt=0, lt=1)] = 0.5  # interior: boundary prob. below
    distance_min: Annotated[float, Field(gt=0, lt=1)] = 0.5  # core: interior distance above
    score_min: Annotated[float, Field(gt=0, lt=1)] = 0.25  # ultralytics-seg box score
    min_mask_pixels: Annotated[int, Field(ge=1)] = 6
    # centres: a mask parts along its boundary plane's cores where one quadric fits the
    # parts' heights this many times worse (RMS) than one each (inf: never)
    split_min_fit_ratio: AtLeastOneOrInf = 1.3
    refine_depth_m: NonNegativeFloat = 0.05  # deeper below the pixel's top: 3-D relabel
    refine_cell_m: PositiveFloat = 0.03  # ... grown from placed points this near
    refine_edges: bool = True  # the points of the masks' edge pixels relabelled so too
    # a point with fewer other points within refine_cell_m keeps no instance (flying pixels)
    min_neighbours: Annotated[int, Field(ge=0)] = 2

    @model_validator(mode="after")
    def _check(self) -> BevConfig:
        for key in ("side_range_m", "fwd_range_m", "height_range_m"):
            value = getattr(self, key)
            if value is not None:
                _ordered_range(value, key)
        return self


class ImageConfig(Section):
    """Niu et al. 2019: rocks found by a 2D detector on a stereo sensor's rectified left
    picture, lifted to 3D with its depth; see docs/stereo.md."""

    model: str = ""  # ONNX file (its NAME.card.json beside it); "": the shipped model
    threads: Annotated[int, Field(ge=1, le=64)] = 1  # onnxruntime intra-op threads
    foreground_min: Annotated[float, Field(gt=0, lt=1)] = 0.5
    centre_min: Annotated[float, Field(gt=0, lt=1)] = 0.2
    #: a centre is the heatmap's maximum over this many model pixels a side (odd)
    peak_window: Annotated[int, Field(ge=1, le=31)] = 9
    min_mask_pixels: Annotated[int, Field(ge=1)] = 20  # at the model's resolution
    boxes: Literal["masks", "votes"] = "masks"  # masks' bounding boxes | the box planes' votes
    lift: Literal["box", "mask"] = "box"  # a detection's points: its box (paper) | mask
    depth_gap_m: PositiveFloat = 0.08  # a box's depths split where sorted depths jump more
    centroid: Literal["box_centre", "robust"] = "box_centre"  # paper | median of the rock
    break_point: Literal["centroid", "planner"] = "centroid"  # paper | flat-patch search
    normal_points: Annotated[int, Field(ge=3)] = 1000  # nearest points of the normal's RANSAC
    order: Literal["depth", "planner"] = "depth"  # nearest the camera first | planner's

    @model_validator(mode="after")
    def _check(self) -> ImageConfig:
        if self.peak_window % 2 == 0:
            raise ValueError("peak_window must be odd")
        return self


class PipelineConfig(Section):
    name: Literal["geometric", "bev", "image"] = "geometric"
    geometric: GeometricConfig = GeometricConfig()
    bev: BevConfig = BevConfig()
    image: ImageConfig = ImageConfig()


class PlanningConfig(Section):
    """Oversize rule, break point, difficulty and order (Lampinen & Mattila 2021,
    Niu et al. 2019), target gating."""

    max_rock_points: Annotated[int, Field(ge=100)] = 10000
    hidden_base_m: NonNegativeFloat = 0.1
    flat_normal_z_min: Fraction = 0.9
    patch_radius_m: PositiveFloat = 0.04
    min_patch_area_m2: NonNegativeFloat = 0.0025
    normal_neighbors: Annotated[int, Field(ge=3)] = 30
    ransac_distance_m: PositiveFloat = 0.01
    ransac_iterations: Annotated[int, Field(ge=1)] = 64
    difficulty_patch_weight: NonNegativeFloat = 2.0
    difficulty_patch_cap: Annotated[float, Field(ge=1)] = 5.0
    difficulty_slender_weight: NonNegativeFloat = 4.0
    difficulty_offset_weight: NonNegativeFloat = 8.0
    order_tie_m: NonNegativeFloat = 0.05
    confirm_frames: Annotated[int, Field(ge=1)] = 3
    track_radius_m: PositiveFloat = 0.15
    track_forget_frames: Annotated[int, Field(ge=0)] = 10
    # bounded as every safety limit: a value far above the default would let the very
    # thing it guards against through (here: targets from data seconds old)
    max_age_s: Annotated[float, Field(gt=0, le=2.0)] = 0.5
    # rocks that stay (edge/planning/staying.py): 0 s turns the rule off
    stay_s: NonNegativeFloat = 15.0
    stay_margin_m: NonNegativeFloat = 0.15
    stay_radius_m: PositiveFloat = 0.1
    stay_forget_s: NonNegativeFloat = 2.0


# --- boom link ------------------------------------------------------------------------


class CanConfig(Section):
    """The boom link: python-can bus, J1939 addresses, timeouts, retry and plan policy."""

    interface: str = "virtual"
    channel: str = "rockbreaker"
    bitrate: Annotated[int, Field(gt=0)] = 250_000
    source_address: Annotated[int, Field(ge=0, le=253)] = 0x80
    controller_address: Annotated[int, Field(ge=0, le=253)] = 0x81
    target_frame: Literal["world", "boom"] = "world"
    # world -> boom base; normally measured into the calibration file's [boom] table by
    # `edge calibrate boom` (edge.poses.with_boom_frame), this key only for one measured
    # otherwise (a survey)
    boom_transform: Matrix4 | None = None
    log: str = ""
    controller_timeout_s: Annotated[float, Field(gt=0, le=2.0)] = 0.5  # 20 BOOM_STATUS cycles
    trust_after_frames: Annotated[int, Field(ge=2, le=16)] = 3
    future_tolerance_s: Annotated[float, Field(gt=0, le=1.0)] = 0.1
    max_targets: Annotated[int, Field(ge=1, le=16)] = 16
    plan_hold_s: Annotated[float, Field(gt=0, le=10.0)] = 2.0
    send_timeout_s: PositiveFloat = 0.01
    retry_initial_s: PositiveFloat = 0.01
    retry_max_s: PositiveFloat = 1.0
    reopen_after: Annotated[int, Field(ge=1)] = 5
    fault_after_s: PositiveFloat = 1.0

    @model_validator(mode="after")
    def _check(self) -> CanConfig:
        if self.controller_address == self.source_address:
            raise ValueError("controller_address must differ from source_address")
        if self.retry_initial_s > self.retry_max_s:
            raise ValueError("retry_initial_s must not exceed retry_max_s")
        return self

    @field_validator("boom_transform")
    @classmethod
    def _rigid(cls, value: Matrix4 | None) -> Matrix4 | None:
        return check_rigid(value)


class BoomSimConfig(Section):
    """The simulated boom controller (mock hardware on the same bus)."""

    enabled: bool = True
    strike_delay_s: PositiveFloat = 2.0
    strike_s: PositiveFloat = 0.5
    fault: Literal["none", "frozen", "stepping", "future", "silent"] = "none"
    fault_at_s: NonNegativeFloat = 0.0
    # the simulated boom's true world -> boom base pose (BOOM_TOOL reports, strikes);
    # None: the service's transform, i.e. a perfectly calibrated boom
    boom_transform: Matrix4 | None = None
    tool_noise_m: NonNegativeFloat = 0.002  # std per axis of a touched point's BOOM_TOOL

    @model_validator(mode="after")
    def _check(self) -> BoomSimConfig:
        if self.strike_s > self.strike_delay_s:
            raise ValueError("strike_s (the STRIKING part) must not exceed strike_delay_s")
        return self

    @field_validator("boom_transform")
    @classmethod
    def _rigid(cls, value: Matrix4 | None) -> Matrix4 | None:
        return check_rigid(value)


# --- service --------------------------------------------------------------------------


class HealthConfig(Section):
    """Dust and liveness thresholds; the dust index runs 0 (clear) .. 1 (opaque)."""

    dust_degraded: Fraction = 0.25
    dust_blind: Fraction = 0.5
    dust_hysteresis: Fraction = 0.05
    # the newest frame weighs at least 5 %: at 0.05 a view gone opaque at once reads BLIND
    # after 14 frames; a weight near 0 would never let the index rise (nor targets stop)
    dust_smoothing: Annotated[float, Field(ge=0.05, le=1)] = 0.3
    low_confidence: Annotated[int, Field(ge=0, le=65535)] = 1000
    air_margin_m: PositiveFloat = 1.5
    air_ratio_full: Annotated[float, Field(gt=0, le=1)] = 0.2
    valid_ratio_clear: Fraction = 0.9
    stereo_valid_ratio_clear: Annotated[float, Field(gt=0, le=1)] = 0.75  # a stereo pair's
    bar_noise_clear_m: PositiveFloat = 0.01
    bar_noise_full_m: PositiveFloat = 0.08
    image_contrast_clear: Annotated[float, Field(gt=0, le=1)] = 0.57  # stereo: clear view's
    image_texture_clear: Annotated[float, Field(gt=0, le=1)] = 0.0104  # ... grey-level figures
    sensor_lost_s: Annotated[float, Field(gt=0, le=60.0)] = 1.0
    stage_hang_s: Annotated[float, Field(gt=0, le=60.0)] = 8.0

    @model_validator(mode="after")
    def _check(self) -> HealthConfig:
        if self.dust_degraded >= self.dust_blind:
            raise ValueError("dust_degraded must be below dust_blind")
        if self.bar_noise_clear_m >= self.bar_noise_full_m:
            raise ValueError("bar_noise_clear_m must be below bar_noise_full_m")
        return self


class ServiceConfig(Section):
    sync_tolerance_s: PositiveFloat = 0.05
    deadline_s: PositiveFloat = 0.2
    queue_size: Annotated[int, Field(ge=1, le=2)] = 2
    read_timeout_s: PositiveFloat = 1.0
    reconnect_min_s: PositiveFloat = 0.2
    reconnect_max_s: PositiveFloat = 5.0
    stall_reconnect_s: PositiveFloat = 3.0
    status_interval_s: PositiveFloat = 0.1
    #: SCHED_FIFO priority of the threads on a frame's path (0: normal scheduling)
    realtime_priority: Annotated[int, Field(ge=0, le=99)] = 0
    #: bytes of the crops kept per sensor (edge.service.perception.FrameCrops), in MB
    crop_budget_mb: PositiveFloat = 4.0
    #: free heap room faulted in once the live set has built up (edge.service.allocator)
    heap_reserve_mb: Annotated[float, Field(ge=0, le=1024)] = 64.0
    heap_reserve_after_s: PositiveFloat = 60.0

    @model_validator(mode="after")
    def _check(self) -> ServiceConfig:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError("reconnect_min_s must not exceed reconnect_max_s")
        return self


class MetricsConfig(Section):
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 9108
    registration_interval_s: PositiveFloat = 60.0


class UiConfig(Section):
    """The operator's page and JSON API (edge/ui/)."""

    enabled: bool = True
    bind: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 9110
    token: str = ""
    resolution_m: Annotated[float, Field(gt=0.002, le=0.1)] = 0.01

    @model_validator(mode="after")
    def _check(self) -> UiConfig:
        from edge.ui.access import is_loopback

        if self.enabled and not is_loopback(self.bind) and not self.token:
            raise ValueError(f"bind {self.bind!r} is not a loopback address: set token")
        return self


class BlackBoxConfig(Section):
    """The last seconds of frame sets, written as a recording on FAULT, BLIND or request."""

    enabled: bool = True
    directory: str = "/tmp/rockbreaker-blackbox"
    seconds: Annotated[float, Field(gt=0, le=120)] = 10.0
    rate_hz: Annotated[float, Field(gt=0, le=30)] = 1.0
    disk_budget_mb: PositiveFloat = 1000.0
    #: bytes of the frame sets held in memory, in MB: caps `seconds x rate_hz`
    memory_budget_mb: PositiveFloat = 150.0


class Config(Section):
    site: SiteConfig = SiteConfig()
    sensors: dict[str, SensorConfig] = {}
    sim: SimConfig = SimConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    fusion: FusionConfig = FusionConfig()
    stereo: StereoConfig = StereoConfig()
    pipeline: PipelineConfig = PipelineConfig()
    planning: PlanningConfig = PlanningConfig()
    can: CanConfig = CanConfig()
    boom_sim: BoomSimConfig = BoomSimConfig()
    health: HealthConfig = HealthConfig()
    service: ServiceConfig = ServiceConfig()
    metrics: MetricsConfig = MetricsConfig()
    ui: UiConfig = UiConfig()
    blackbox: BlackBoxConfig = BlackBoxConfig()


# --- loading --------------------------------------------------------------------------


def merge_tables(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Merge `override` over `base`: tables key by key, everything else replaced."""
    merged = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_tables(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def _find_line(path: Path, loc: tuple[str | int, ...]) -> int | None:
    """Best-effort line of a key path in a TOML file, for error messages."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError:
        return None
    keys = [str(part) for part in loc if not isinstance(part, int)]
    if not keys:
        return None
    table, leaf = keys[:-1], keys[-1]
    current: list[str] = []
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if line.startswith("["):
            current = line.strip("[]").strip().split(".")
            if current == keys:
                return number
            continue
        name = line.split("=", 1)[0].strip().strip('"')
        if "=" in line and name == leaf and current == table:
            return number
    return None


def _describe(exc: ValidationError, sources: list[Path]) -> str:
    error = exc.errors()[0]
    loc = tuple(part for part in error["loc"] if part not in ("function-after",))
    driver = None
    if len(loc) >= 3 and loc[0] == "sensors" and loc[2] in BACKENDS:
        driver, loc = str(loc[2]), loc[:2] + loc[3:]  # the union's tag is no key
    message = error["msg"]
    if error["type"] in ("union_tag_invalid", "union_tag_not_found"):
        loc = (*loc, "driver")
        got = f"unknown driver {error['input'].get('driver')!r}" \
            if error["type"] == "union_tag_invalid" else "missing"
        message = f"{got}; known: {', '.join(sorted(BACKENDS))}"
    elif error["type"] == "missing" and driver is not None:
        message = f"driver {driver!r} needs it"
    key = ".".join(str(part) for part in loc) or "(top level)"
    if error["type"] == "extra_forbidden":
        message = "unknown key"
    elif error["type"] == "finite_number":
        message = f"must be a finite number, got {error['input']!r}"
    where = ""
    for source in reversed(sources):
        line = _find_line(source, loc)
        if line is not None:
            where = f"{source}:{line}: "
            break
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}config key {key}: {message}{more}"


def merge_site(base: dict[str, Any], site: dict[str, Any]) -> dict[str, Any]:
    """A site file over the defaults: `merge_tables`, except that a sensor table naming
    another driver than the default's replaces it (the keys of one driver are unknown
    keys to another)."""
    base = copy.deepcopy(base)
    sensors = site.get("sensors")
    if isinstance(sensors, dict) and isinstance(base.get("sensors"), dict):
        for name, table in sensors.items():
            default = base["sensors"].get(name)
            if isinstance(table, dict) and isinstance(default, dict) and \
                    table.get("driver", default.get("driver")) != default.get("driver"):
                del base["sensors"][name]
    return merge_tables(base, site)


def load_config(path: str | Path | None = None) -> Config:
    """The built-in defaults, merged with the file at `path` when one is given."""
    sources = [DEFAULT_CONFIG_PATH]
    data = _read_toml(DEFAULT_CONFIG_PATH)
    if path is not None:
        site_path = Path(path)
        sources.append(site_path)
        data = merge_site(data, _read_toml(site_path))
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_describe(exc, sources)) from None
