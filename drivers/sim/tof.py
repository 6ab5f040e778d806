"""One simulated ToF frame: the cached clean view plus this frame's noise, dropout,
flying pixels and dust, delivered as the blaze driver delivers (metres, NaN invalid)."""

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


def measure(
    view: CleanView,
    optics: Optics,
    model: ToFModel,
    pool: NoisePool,
    rng: np.random.Generator,
    dust_level: float,
    confidence_min: int = 0,
) -> Measurement:
    """Turn a clean view into one noisy frame."""
    dust = DustEffect(dust_level)
    range_m = view.range_m + pool.normals(rng) * view.sigma_m * np.float32(dust.noise_factor())
    lost = pool.uniforms(rng) < view.drop_probability
    confidence = view.confidence.copy()
    truth = view.truth_ids.copy()
    edges = view.edge_pixels
    if len(edges):
        flying = rng.random(len(edges)) < model.flying_fraction
        chosen = edges[flying]
        mix = rng.random(len(chosen)).astype(np.float32)
        near, far = view.edge_near_m[flying], view.edge_far_m[flying]
        range_m[chosen] = near + mix * (far - near)
        confidence[chosen] *= model.flying_confidence_factor
        truth[chosen] = -1
    dust.apply(range_m, confidence, lost, truth, pool.uniforms(rng), rng, optics.min_range_m)
    lost |= ~np.isfinite(range_m)
    if confidence_min:
        lost |= confidence < confidence_min
    range_m[lost] = np.nan
    confidence[lost] = 0
    truth[lost] = -1
    shape = (optics.height, optics.width)
    xyz = optics.directions * range_m[:, None]
    return Measurement(
        xyz_m=xyz.reshape(*shape, 3),
        intensity=view.intensity.reshape(shape),
        confidence=confidence.astype(np.uint16).reshape(shape),
        truth_ids=truth.reshape(shape),
    )
