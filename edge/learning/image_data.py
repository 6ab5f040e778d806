"""Image detector samples: a simulated stereo pair's rectified left picture, its boulders.

A scene (seed, index) is a station drawn from `[sim.layouts]` ranges (grate kind, bars,
surround; the pair 2.5-5 m above the bars, off the grate centre, any roll), a load as
`edge.learning.scenes` draws it, of rocks of every shape family, dark to bright, in
tight heaps to scattered loads (the varied simulator's rocks, whatever the config's
`[sim]` says: the detector must see every kind of rock a site may have), a baseline of
0.1-0.5 m, an exposure set by the simulated camera's auto exposure (as the service's
pairs are by default) or, in a quarter of the scenes, fixed at 3-5 ms (as at a site
that sets ExposureTime), and dust up to `dust_max`. The pair's left camera is
rendered by the simulator (the right one is not cast: nothing here uses it) and its
picture rectified with the rig's exact calibration and cleared of dust motes, as
the service's depth path does (`edge.stereo.depth`), so the detector sees in
training what it sees at run time.

Truth is per rectified pixel: the rock id (-1 none) and which ids are boulders (gravel is
background: the detector looks for boulders). A boulder's box is the bounding box of its
visible pixels, edges exclusive (x0, y0, x1, y1), as the detector reports boxes; one
with fewer than `MIN_BOX_PIXELS` visible pixels is not counted either way in scoring.
The network sees the picture folded (`image_detector.FOLDED_CHANNELS`: each block of
`INPUT_DOWNSAMPLE` x `INPUT_DOWNSAMPLE` pixels one model pixel's channels, 0..1); a model
pixel is a boulder's where most of its block is (so a mask's edge is where the rock's
is, not a block's first pixel's: up to 3 picture pixels off).
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.config import Config
from edge.learning import sample_sets
from edge.perception.image_detector import FOLD, FOLDED_CHANNELS, folded, network_input

#: the stereo sensor of a training scene
SENSOR = "pair"
#: the network's pixels are this many of the rectified left picture's a side
INPUT_DOWNSAMPLE = FOLD
#: a boulder seen on fewer rectified pixels is neither found nor missed in scoring
MIN_BOX_PIXELS = 400
#: the detector's input channels
CHANNELS = FOLDED_CHANNELS


@dataclass(frozen=True)
class ImageSpec:
    """How training scenes vary (the defaults are the training distribution)."""

    rocks_max: tuple[int, int] = (4, 16)
    rock_size_m: tuple[float, float] = (0.25, 1.0)
    gravel: tuple[int, int] = (0, 40)
    dust_max: float = 0.1
    baseline_m: tuple[float, float] = (0.1, 0.5)
    exposure_s: tuple[float, float] = (0.003, 0.005)
    #: the share of scenes whose exposure is the camera's auto exposure (the simulated
    #: pair's default, `SimSensorConfig.exposure_time_s` unset); the rest are fixed at
    #: a draw from `exposure_s`. A detector trained on fixed exposures alone lost 8
    #: points of precision on auto-exposed pictures, 1.6 times brighter.
    auto_exposure_share: float = 0.75
    #: shape families' weights, reflectivity per rock, spread per load and the slump
    #: height: those of the varied simulator (benchmarks/varied-sim.toml)
    rock_shapes: tuple[tuple[str, float], ...] = (
        ("faceted", 2.0), ("slab", 1.0), ("elongated", 1.0), ("cobble", 1.0),
        ("tipped", 1.0), ("irregular", 2.0))
    rock_reflectivity: tuple[float, float] = (0.08, 0.7)
    pile_spread: tuple[float, float] = (0.08, 0.3)
    slump_above_m: float = 0.45


@dataclass(frozen=True)
class ImageSample:
    """One rectified left picture and its truth (full resolution)."""

    left: np.ndarray  # H x W uint8
    truth_ids: np.ndarray  # H x W int32, -1 none
    boulders: np.ndarray  # int32 truth ids of the boulders (not gravel)

    @property
    def image(self) -> np.ndarray:
        """C x h x w float32: the network's input (CHANNELS)."""
        rows, cols = (side // INPUT_DOWNSAMPLE for side in self.left.shape[:2])
        return network_input(self.left, CHANNELS, (rows, cols))

    @property
    def instances(self) -> np.ndarray:
        """h x w int32 at the network's resolution: boulder index 0.., -1 elsewhere."""
        return self._block_truth[0]

    @property
    def instance_boxes(self) -> np.ndarray:
        """K x 4 float64: the full-resolution box (x0, y0, x1, y1, edges exclusive) of
        each of `instances`' boulders, in network pixels (over INPUT_DOWNSAMPLE): the
        box the detector's box planes learn, not the coarser box of its network
        pixels."""
        present = self._block_truth[1]
        boxes = np.empty((len(present), 4))
        for k, rock in enumerate(present.tolist()):
            rows, cols = np.nonzero(self.truth_ids == rock)
            boxes[k] = (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
        return boxes / INPUT_DOWNSAMPLE

    @property
    def fine_foreground(self) -> np.ndarray:
        """FOLD^2 x h x w float32: 1 where the picture's pixel is a boulder's, folded as
        the network's input is (`image_detector.FINE_PLANES`)."""
        rows, cols = (side // INPUT_DOWNSAMPLE for side in self.left.shape[:2])
        boulder = np.isin(self.truth_ids[:rows * FOLD, :cols * FOLD], self.boulders)
        return folded(boulder).astype(np.float32)

    @functools.cached_property
    def _block_truth(self) -> tuple[np.ndarray, np.ndarray]:
        """(`instances`, the truth id of each instance), made once (not a field: not
        stored)."""
        return block_instances(self.truth_ids, self.boulders, INPUT_DOWNSAMPLE)

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(counted boulders' boxes K x 4, the others' boxes M x 4), x0 y0 x1 y1."""
        return truth_boxes(self.truth_ids, self.boulders)


#: a box plane's target distance is at least this (network pixels): the planes are
#: learnt as logarithms
BOX_MIN_PX = 0.25


def turned_boxes(boxes: np.ndarray, shape: tuple[int, int], turns: int, flipped: bool
                 ) -> np.ndarray:
    """`boxes` (K x 4, x0 y0 x1 y1 in pixel units of an image of `shape` rows x cols)
    on that image turned `turns` quarter turns (np.rot90) and then, if `flipped`,
    mirrored left to right."""
    out = np.asarray(boxes, dtype=np.float64).reshape(-1, 4).copy()
    rows, cols = shape
    for _ in range(turns % 4):
        # np.rot90: the new row is cols - x, the new column the old row
        out = np.column_stack([out[:, 1], cols - out[:, 2], out[:, 3], cols - out[:, 0]])
        rows, cols = cols, rows
    if flipped:
        out = np.column_stack([cols - out[:, 2], out[:, 1], cols - out[:, 0], out[:, 3]])
    return out


def box_targets(instances: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """4 x H x W float32: per pixel of instance k, the distances (left, top, right,
    bottom; network pixels, at least BOX_MIN_PX) from the pixel's centre to the edges of
    `boxes[k]`; 0 on background."""
    out = np.zeros((4, *instances.shape), dtype=np.float32)
    rr, cc = np.nonzero(instances >= 0)
    if len(rr) == 0:
        return out
    box = np.asarray(boxes, dtype=np.float64)[instances[rr, cc]]
    y, x = rr + 0.5, cc + 0.5
    distances = np.stack([x - box[:, 0], y - box[:, 1], box[:, 2] - x, box[:, 3] - y])
    out[:, rr, cc] = np.maximum(distances, BOX_MIN_PX)
    return out


def block_instances(truth_ids: np.ndarray, boulders: np.ndarray, block: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(h x w int32 instance map, K truth ids): each `block` x `block` square of
    `truth_ids` is the boulder holding most of its pixels if that is at least half of
    them (the first of equals), else -1; instances numbered 0.. in truth-id order."""
    rows, cols = (side // block for side in truth_ids.shape[:2])
    squares = truth_ids[:rows * block, :cols * block].reshape(rows, block, cols, block)
    best = np.zeros((rows, cols), dtype=np.int32)
    owner = np.full((rows, cols), -1, dtype=np.int64)
    for rock in np.intersect1d(np.unique(truth_ids), boulders).tolist():
        count = (squares == rock).sum(axis=(1, 3), dtype=np.int32)
        better = count > best
        best[better], owner[better] = count[better], rock
    owner[2 * best < block * block] = -1
    present = np.unique(owner[owner >= 0])
    out = np.full((rows, cols), -1, dtype=np.int32)
    held = owner >= 0
    out[held] = np.searchsorted(present, owner[held]).astype(np.int32)
    return out, present.astype(np.int32)


def truth_boxes(truth_ids: np.ndarray, boulders: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (x0, y0, x1 exclusive, y1 exclusive) of the boulders seen on at least
    MIN_BOX_PIXELS pixels, and of the other boulders seen at all (ignored in scoring)."""
    counted, ignored = [], []
    for rock in np.asarray(boulders).tolist():
        rows, cols = np.nonzero(truth_ids == rock)
        if len(rows) == 0:
            continue
        box = [cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]
        (counted if len(rows) >= MIN_BOX_PIXELS else ignored).append(box)
    return (np.array(counted, dtype=np.float64).reshape(-1, 4),
            np.array(ignored, dtype=np.float64).reshape(-1, 4))


def scene_station(config: Config, spec: ImageSpec, seed: int, index: int
                  ) -> tuple[Config, float]:
    """The config of scene (seed, index) with its one stereo sensor, and its dust."""
    from drivers.sim.layout import sample_layout
    from drivers.sim_config import SimSensorConfig
    from edge.learning.scenes import SceneSpec, scene_config

    rng = np.random.default_rng([seed, index, 11])
    baseline_m = float(rng.uniform(*spec.baseline_m))
    fixed_s = float(rng.uniform(*spec.exposure_s))
    auto = bool(rng.uniform() < spec.auto_exposure_share)
    pair = SimSensorConfig(camera="stereo", position_m=(0.0, 0.0, 3.4),
                           look_at_m=(0.0, 0.0, 0.0), rate_hz=15.0, baseline_m=baseline_m,
                           exposure_time_s=None if auto else fixed_s)
    local = config.model_copy(update={"sensors": {SENSOR: pair}})
    load = SceneSpec(rocks_max=spec.rocks_max, rock_size_m=spec.rock_size_m,
                     gravel=spec.gravel, strides=(1,))
    local = scene_config(local, load, rng)
    local = local.model_copy(update={"sim": local.sim.model_copy(update={
        "rock_shapes": dict(spec.rock_shapes), "rock_reflectivity": spec.rock_reflectivity,
        "pile_spread": spec.pile_spread, "slump_above_m": spec.slump_above_m})})
    local = sample_layout(local, np.random.default_rng([seed, index, 12]))
    return local, float(rng.uniform(0.0, spec.dust_max))


def configured_station(config: Config, sensor: str) -> Config:
    """`config` with only stereo sensor `sensor`, renamed SENSOR (a fixed-pose scene)."""
    return config.model_copy(update={"sensors": {SENSOR: config.sensors[sensor]}})


def render_sample(local: Config, seed: int, index: int, dust: float) -> ImageSample:
    """The rectified left picture of `local`'s stereo sensor over load (seed, index).

    The right camera is not cast (`SimWorld`'s `stereo_left_only`): the left picture is
    the pair's own without it, at half the simulating."""
    from drivers.sim import SimWorld
    from drivers.sim.world import sim_pose, stereo_rig
    from edge.stereo.depth import despeckle
    from edge.stereo.rectify import Rectifier

    world = SimWorld(local, seed=[seed, index], stereo_left_only=True)
    try:
        frame = world.render(SENSOR, sim_pose(local, SENSOR), seq=index, timestamp_s=0.0,
                             dust=dust)
        boulders = np.array(sorted(rock.id for rock in world.truth_rocks()
                                   if not rock.gravel), dtype=np.int32)
    finally:
        world.close()
    rectifier = Rectifier(stereo_rig(local, SENSOR).calibration(SENSOR))
    left = despeckle(rectifier.rectify("left", frame.images["left"]))
    ids = rectifier.rectify("left", np.asarray(frame.truth_ids, np.float32) + 1.0,
                            nearest=True)
    truth = np.nan_to_num(ids, nan=0.0).astype(np.int32) - 1
    return ImageSample(left, truth, boulders)


def simulated_sample(config: Config, spec: ImageSpec, seed: int, index: int) -> ImageSample:
    """Training scene `index` of `seed`."""
    local, dust = scene_station(config, spec, seed, index)
    return render_sample(local, seed, index, dust)


def cached_sample(cache: Path | None, config: Config, spec: ImageSpec, seed: int,
                  index: int) -> ImageSample:
    """`simulated_sample`, kept in `cache` (a directory; `sample_sets.stored_sample`)
    under a name made of what it depends on: the config, the scene, and the source of
    the simulator and of the picture's making (`sample_sets.source_digest`)."""
    make = functools.partial(simulated_sample, config, spec, seed, index)
    if cache is None:
        return make()
    code = sample_sets.source_digest(sample_sets.SIMULATOR_PACKAGE, __name__,
                                     "edge.perception.image_detector", "edge.stereo")
    key = hashlib.sha256(repr((config.model_dump(mode="json"), spec, seed, index, code)
                              ).encode()).hexdigest()[:20]
    return sample_sets.stored_sample(cache / f"image_{seed}_{index}_{key}.npz", ImageSample, make)


def simulated_samples(config: Config, spec: ImageSpec, seed: int, indices: range,
                      progress: bool = False, workers: int = 1,
                      cache: Path | None = None) -> list[ImageSample]:
    """One sample per scene index, in index order, simulated in `workers` processes."""
    make = functools.partial(cached_sample, cache, config, spec, seed)
    return sample_sets.simulated_samples(make, indices, progress=progress, workers=workers,
                                         chunksize=2)
