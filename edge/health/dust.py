"""Dust index of one sensor, frame by frame, and the hysteresis that turns it into a level.

Suspended dust degrades ToF data in four visible ways:
fewer valid returns, lower confidence, spurious returns in the air between the
sensor and the pile, and more temporal range noise on structure that does not
move. Each gives a score 0..1 relative to clear air; the index is the worst
score, smoothed over frames so one odd frame does not flip the state. The work
is done on a pixel grid subsampled by `STRIDE` because the index must cost far
less than the frame period.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from edge.config import Config
from edge.model import Frame

#: pixel subsampling of the dust statistics (every STRIDE-th row and column)
STRIDE = 8
#: a pixel is on a bar top when its world z is this close to top_z
BAR_TOP_TOLERANCE_M = 0.03
#: weight of the newest frame in the per-pixel running range mean and variance
NOISE_ALPHA = 0.2
#: frames of per-pixel history before a pixel's variance is trusted
NOISE_WARMUP_FRAMES = 5
#: a range change larger than this is a new surface (or dust), not noise
NOISE_JUMP_M = 0.1


class DustLevel(enum.IntEnum):
    CLEAR = 0
    DEGRADED = 1
    BLIND = 2


@dataclass(frozen=True, slots=True)
class DustReading:
    """One frame's dust scores (0..1) and the smoothed index the levels use."""

    index: float
    raw: float
    missing: float
    low_confidence: float
    air: float
    bar_noise: float
    image: float = 0.0  # stereo sensors: contrast and texture lost in the left picture


class DustMonitor:
    """Per-sensor dust estimator; one instance per sensor, fed every frame it delivers."""

    def __init__(self, config: Config, sensor_to_world: np.ndarray) -> None:
        self._health = config.health
        self._top_z = config.site.grate.top_z
        self._rotation = np.asarray(sensor_to_world, dtype=np.float64)[:3, :3]
        self._translation = np.asarray(sensor_to_world, dtype=np.float64)[:3, 3]
        self._index: float | None = None
        self._mean_range: np.ndarray | None = None
        self._var_range: np.ndarray | None = None
        self._age: np.ndarray | None = None

    @property
    def index(self) -> float | None:
        return self._index

    def update(self, frame: Frame) -> DustReading | None:
        """Score `frame`; None for a frame without a range image (a stereo pair whose
        depth was not computed)."""
        if frame.xyz_m is None:
            return None
        # one compiled signature whatever the driver's dtypes (warm_up loads it at start)
        xyz = np.ascontiguousarray(frame.xyz_m[::STRIDE, ::STRIDE], dtype=np.float64)
        height, width = xyz.shape[:2]
        # a new resolution: every pixel's range history starts over
        fresh = self._mean_range is None or self._mean_range.shape != (height * width,)
        if fresh:
            self._mean_range = np.full(height * width, np.nan)
            self._var_range = np.zeros(height * width)
            self._age = np.zeros(height * width, dtype=np.int32)
        confidence = (np.full((height, width), np.inf, dtype=np.float32)
                      if frame.confidence is None else np.ascontiguousarray(
                          frame.confidence[::STRIDE, ::STRIDE], dtype=np.float32))
        n_valid, n_low, n_air, noise_m = _tof_scores(
            xyz, confidence, float(self._health.low_confidence),
            self._rotation[2].copy(), float(self._translation[2]), self._top_z,
            self._top_z + self._health.air_margin_m, self._mean_range, self._var_range,
            self._age, fresh)
        valid_ratio = n_valid / max(1, height * width)
        # a stereo pair's depth is valid on fewer pixels than a blaze's in clear air
        clear = (self._health.stereo_valid_ratio_clear if "left" in frame.images
                 else self._health.valid_ratio_clear)
        missing = _clip01((clear - valid_ratio) / clear)
        low_confidence = n_low / n_valid if frame.confidence is not None and n_valid else 0.0
        air = _clip01(n_air / n_valid / self._health.air_ratio_full) if n_valid else 0.0
        bar_noise = 0.0
        if noise_m == noise_m:  # NaN: no bar-top pixel with a settled history
            clear_m, full_m = self._health.bar_noise_clear_m, self._health.bar_noise_full_m
            bar_noise = _clip01((noise_m - clear_m) / (full_m - clear_m))
        image = (image_dust_score(frame.images["left"], self._health.image_contrast_clear,
                                  self._health.image_texture_clear)
                 if "left" in frame.images else 0.0)
        raw = max(missing, low_confidence, air, bar_noise, image)
        weight = self._health.dust_smoothing
        self._index = raw if self._index is None else (1 - weight) * self._index + weight * raw
        return DustReading(self._index, raw, missing, low_confidence, air, bar_noise, image)


@numba.njit(cache=True, nogil=True)
def _tof_scores(xyz: np.ndarray, confidence: np.ndarray, low_confidence: float,
                rotation_z: np.ndarray, translation_z: float, top_z: float, air_z: float,
                mean_range: np.ndarray, var_range: np.ndarray, age: np.ndarray,
                fresh: bool) -> tuple[int, int, int, float]:
    """One pass over the subsampled range image (its pixels in row-major order are the
    entries of the per-pixel history arrays, updated in place): (valid pixels, valid
    ones below `low_confidence`, valid ones above `air_z` in the world, bar-top range
    noise in metres or NaN). A single compiled loop, where two dozen numpy steps on
    these few thousand pixels held the interpreter lock for most of a millisecond per
    frame, right when the perception stage starts on the frame set (measured).

    Bar noise: the temporal range jitter on the bar tops, from a per-pixel running
    variance (`fresh`: histories start with this frame, no score). A jump larger than
    NOISE_JUMP_M (a return in the air, a rock that moved) restarts that pixel's
    history instead of entering its variance: the air score counts such returns, and
    a moved rock is not noise."""
    height, width = xyz.shape[:2]
    settled = np.empty(height * width)
    n_valid = n_low = n_air = n_settled = 0
    for row in range(height):
        for col in range(width):
            at = row * width + col
            x, y, z = xyz[row, col, 0], xyz[row, col, 1], xyz[row, col, 2]
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                continue
            n_valid += 1
            if confidence[row, col] < low_confidence:
                n_low += 1
            world_z = x * rotation_z[0] + y * rotation_z[1] + z * rotation_z[2] + translation_z
            if world_z > air_z:
                n_air += 1
            range_m = np.sqrt(x * x + y * y + z * z)
            if fresh:
                mean_range[at] = range_m
                continue
            delta = range_m - mean_range[at]
            if not abs(delta) <= NOISE_JUMP_M:
                mean_range[at], var_range[at], age[at] = range_m, 0.0, 0
                continue
            mean_range[at] += NOISE_ALPHA * delta
            var_range[at] = (1 - NOISE_ALPHA) * (var_range[at] + NOISE_ALPHA * delta * delta)
            age[at] += 1
            if age[at] >= NOISE_WARMUP_FRAMES and abs(world_z - top_z) < BAR_TOP_TOLERANCE_M:
                settled[n_settled] = var_range[at]
                n_settled += 1
    noise_m = np.sqrt(np.median(settled[:n_settled])) if n_settled else np.nan
    return n_valid, n_low, n_air, noise_m


def image_contrast_texture(image: np.ndarray) -> tuple[float, float]:
    """(contrast, texture) of a picture, both relative to full scale: the spread of its
    grey levels (5th to 95th percentile) and the median gradient magnitude after a
    Gaussian blur (sigma 1.5 px: sensor noise and dust motes do not count as texture),
    on a grid subsampled by STRIDE / 2."""
    grey = np.asarray(image)
    if grey.ndim == 3:
        grey = cv2.cvtColor(grey, cv2.COLOR_BGR2GRAY)
    scale = 255.0 if grey.dtype == np.uint8 else max(float(grey.max()), 1.0)
    grey = cv2.GaussianBlur(grey.astype(np.float32), (7, 7), 1.5)
    step = STRIDE // 2
    low, high = np.percentile(grey[::step, ::step], (5, 95))
    gradient = cv2.magnitude(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3),
                             cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3))
    return float((high - low) / scale), float(np.median(gradient[::step, ::step]) / 8 / scale)


def image_dust_score(image: np.ndarray, contrast_clear: float, texture_clear: float) -> float:
    """Dust in a 2D picture, 0..1: haze between camera and pile blends the scene with
    bright scattered light, so contrast and texture fall together; the score is the
    larger relative loss of the two against a clear view's (`[health]`
    image_contrast_clear, image_texture_clear). Speckle adds steps but takes contrast."""
    contrast, texture = image_contrast_texture(image)
    return max(_clip01(1.0 - contrast / contrast_clear), _clip01(1.0 - texture / texture_clear))


class DustHysteresis:
    """CLEAR / DEGRADED / BLIND from the index: a level is entered at its threshold and
    left only `dust_hysteresis` below it, so an index hovering at a threshold cannot
    make the state (and the boom's permission) flicker."""

    def __init__(self, config: Config) -> None:
        self._degraded = config.health.dust_degraded
        self._blind = config.health.dust_blind
        self._margin = config.health.dust_hysteresis
        self.level = DustLevel.CLEAR

    def update(self, index: float | None) -> DustLevel:
        if index is None:
            return self.level
        if index >= self._blind:
            self.level = DustLevel.BLIND
        elif self.level == DustLevel.BLIND and index >= self._blind - self._margin:
            pass
        elif index >= self._degraded or (self.level != DustLevel.CLEAR
                                         and index >= self._degraded - self._margin):
            self.level = DustLevel.DEGRADED
        else:
            self.level = DustLevel.CLEAR
        return self.level


def _clip01(value: float) -> float:
    return float(min(1.0, max(0.0, value)))
