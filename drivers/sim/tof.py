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


def _prepared(view: CleanView, dust: DustEffect, confidence_min: int) -> _Prepared:
    cache: dict[tuple[float, int], _Prepared] = view.prepared
    key = (dust.level, confidence_min)
    if key not in cache:
        survive, extinction = dust.survival(view.range_m)
        confidence = view.confidence * extinction
        drop = 1.0 - (1.0 - view.drop_probability) * survive
        if confidence_min:
            drop = np.where(confidence < confidence_min, 1.0, drop)
        cache[key] = _Prepared(
            drop_probability=drop.astype(np.float32),
            confidence=confidence.astype(np.float32),
            sigma_m=(view.sigma_m * dust.noise_factor()).astype(np.float32),
        )
        while len(cache) > 8:  # a dust ramp visits many levels: keep the recent ones
            cache.pop(next(iter(cache)))
    return cache[key]


def measure(view: CleanView, optics: Optics, model: ToFModel, pool: NoisePool,
            rng: np.random.Generator, dust_level: float, confidence_min: int = 0) -> Measurement:
    """Turn a clean view into one noisy frame."""
    dust = DustEffect(dust_level)
    prepared = _prepared(view, dust, confidence_min)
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
    shape = (optics.height, optics.width)
    xyz = optics.directions * range_m[:, None]
    return Measurement(
        xyz_m=xyz.reshape(*shape, 3),
        intensity=view.intensity.reshape(shape),
        confidence=confidence.astype(np.uint16).reshape(shape),
        truth_ids=truth.reshape(shape),
    )
