"""One simulated ToF frame: the cached clean view plus this frame's noise, dropout,
flying pixels and dust, delivered as the blaze driver delivers (metres, NaN invalid).

A frame must cost a few milliseconds (two sensors at 30 fps share two cores with
perception), so everything that depends only on the view and the dust level
(the combined loss probability, the attenuated confidence, the noise sigma) is
prepared once per level (`_Prepared`) and a frame does only array lookups,
one multiply-add for the noise and sparse updates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.sim.dust import DustEffect
from drivers.sim.optics import CleanView, NoisePool, Optics, ToFModel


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
    range_m = view.range_m + pool.normals(rng) * prepared.sigma_m
    # pixels without a surface have drop probability 1, so `lost` covers every NaN
    lost = np.flatnonzero(pool.uniforms(rng) < prepared.drop_probability)
    confidence = prepared.confidence.copy()
    truth = view.truth_ids.copy()
    edges = view.edge_pixels
    if len(edges):
        flying = rng.random(len(edges)) < model.flying_fraction
        chosen = edges[flying]
        mix = rng.random(len(chosen), dtype=np.float32)
        near, far = view.edge_near_m[flying], view.edge_far_m[flying]
        range_m[chosen] = near + mix * (far - near)
        confidence[chosen] *= model.flying_confidence_factor
        truth[chosen] = -1
    range_m[lost] = np.nan
    confidence[lost] = 0
    truth[lost] = -1
    dust.add_backscatter(range_m, confidence, truth, rng, optics.min_range_m, confidence_min)
    if interference:
        _add_crosstalk(range_m, confidence, truth, rng, optics, model, confidence_min)
    shape = (optics.height, optics.width)
    xyz = optics.directions * range_m[:, None]
    return Measurement(
        xyz_m=xyz.reshape(*shape, 3),
        intensity=view.intensity.reshape(shape),
        confidence=confidence.astype(np.uint16).reshape(shape),
        truth_ids=truth.reshape(shape),
    )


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
