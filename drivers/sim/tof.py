"""One simulated ToF frame: the cached clean view plus this frame's noise, dropout,
flying pixels and dust, delivered as the blaze driver delivers (metres, NaN invalid).

A frame must cost a few milliseconds (two sensors at 30 fps share two cores with
perception), so everything that depends only on the view and the dust level
(the combined loss probability, the attenuated confidence, the noise sigma) is
prepared once per level (`_Prepared`) and a frame does only array lookups,
one compiled pass for the noise and the lost returns, sparse updates, and one
compiled pass for the points (numba, released GIL, cached on disk).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from drivers.sim.dust import DustEffect
from drivers.sim.optics import CleanView, NoisePool, Optics, ToFModel

_jit = numba.njit(cache=True, nogil=True)


@dataclass(frozen=True)
class Measurement:
    xyz_m: np.ndarray  # H x W x 3 float32, sensor frame
    intensity: np.ndarray  # H x W uint16
    confidence: np.ndarray  # H x W uint16
    truth_ids: np.ndarray  # H x W int32


@dataclass(frozen=True)
class _Prepared:
    drop_probability: np.ndarray  # float32: camera dropout and dust loss combined
    confidence: np.ndarray  # float32, after dust extinction and the confidence threshold
    sigma_m: np.ndarray  # float32, with dust's extra temporal noise


def _prepared(view: CleanView, dust: DustEffect, confidence_min: int,
              noise_factor: float) -> _Prepared:
    cache: dict[tuple[float, int, float], _Prepared] = view.prepared
    key = (dust.level, confidence_min, noise_factor)
    if key not in cache:
        survive, extinction = dust.survival(view.range_m)
        confidence = view.confidence * extinction
        drop = 1.0 - (1.0 - view.drop_probability) * survive
        if confidence_min:
            drop = np.where(confidence < confidence_min, 1.0, drop)
        cache[key] = _Prepared(
            drop_probability=drop.astype(np.float32),
            confidence=confidence.astype(np.float32),
            sigma_m=(view.sigma_m * dust.noise_factor() * noise_factor).astype(np.float32),
        )
        while len(cache) > 8:  # a dust ramp visits many levels: keep the recent ones
            cache.pop(next(iter(cache)))
    return cache[key]


def measure(view: CleanView, optics: Optics, model: ToFModel, pool: NoisePool,
            rng: np.random.Generator, dust_level: float, confidence_min: int = 0, *,
            interference: bool = False) -> Measurement:
    """Turn a clean view into one noisy frame; `interference`: another camera shares
    this one's multi-camera channel."""
    dust = DustEffect(dust_level)
    prepared = _prepared(view, dust, confidence_min,
                         model.interference_noise_factor if interference else 1.0)
    noise, draws = pool.normals(rng), pool.uniforms(rng)
    # pixels without a surface have drop probability 1, so the lost ones cover every NaN
    range_m, confidence, truth = _noisy_returns(view.range_m, noise, prepared.sigma_m, draws,
                                                prepared.drop_probability,
                                                prepared.confidence, view.truth_ids)
    edges = view.edge_pixels
    if len(edges):
        flying = rng.random(len(edges)) < model.flying_fraction
        chosen = edges[flying]
        mix = rng.random(len(chosen), dtype=np.float32)
        near, far = view.edge_near_m[flying], view.edge_far_m[flying]
        kept = draws[chosen] >= prepared.drop_probability[chosen]  # a lost return stays lost
        range_m[chosen[kept]] = (near + mix * (far - near))[kept]
        confidence[chosen[kept]] *= model.flying_confidence_factor
        truth[chosen] = -1
    dust.add_backscatter(range_m, confidence, truth, rng, optics.min_range_m, confidence_min)
    if interference:
        _add_crosstalk(range_m, confidence, truth, rng, optics, model, confidence_min)
    shape = (optics.height, optics.width)
    return Measurement(
        xyz_m=_points(optics.directions, range_m).reshape(*shape, 3),
        intensity=view.intensity.reshape(shape),
        confidence=confidence.astype(np.uint16).reshape(shape),
        truth_ids=truth.reshape(shape),
    )


@_jit
def _noisy_returns(clean_range_m: np.ndarray, noise: np.ndarray, sigma_m: np.ndarray,
                   draws: np.ndarray, drop_probability: np.ndarray, clean_confidence: np.ndarray,
                   clean_truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(range, confidence, truth) with this frame's noise and its lost returns (a draw
    under the drop probability: NaN, confidence 0, truth -1), in one pass."""
    count = clean_range_m.shape[0]
    range_m = np.empty(count, dtype=np.float32)
    confidence = np.empty(count, dtype=np.float32)
    truth = np.empty(count, dtype=np.int32)
    for pixel in range(count):
        if draws[pixel] < drop_probability[pixel]:
            range_m[pixel] = np.nan
            confidence[pixel] = 0.0
            truth[pixel] = -1
        else:
            range_m[pixel] = clean_range_m[pixel] + noise[pixel] * sigma_m[pixel]
            confidence[pixel] = clean_confidence[pixel]
            truth[pixel] = clean_truth[pixel]
    return range_m, confidence, truth


@_jit
def _points(directions: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """Sensor-frame points: each pixel's unit ray times its range (float32)."""
    xyz = np.empty((range_m.shape[0], 3), dtype=np.float32)
    for pixel in range(range_m.shape[0]):
        for axis in range(3):
            xyz[pixel, axis] = directions[pixel, axis] * range_m[pixel]
    return xyz


def _add_crosstalk(range_m: np.ndarray, confidence: np.ndarray, truth_ids: np.ndarray,
                   rng: np.random.Generator, optics: Optics, model: ToFModel,
                   confidence_min: int) -> None:
    """Pixels that demodulated the other camera's light: a wrong range anywhere in the
    working range, with a confidence that looks valid (in place)."""
    count = int(rng.binomial(len(range_m), model.interference_fraction))
    pixels = rng.integers(0, len(range_m), size=count)
    strength = rng.uniform(*model.interference_confidence, size=count)
    pixels, strength = pixels[strength >= confidence_min], strength[strength >= confidence_min]
    range_m[pixels] = rng.uniform(optics.min_range_m, optics.max_range_m, size=len(pixels))
    confidence[pixels] = strength
    truth_ids[pixels] = -1
