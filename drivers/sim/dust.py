"""Suspended dust between the camera and the pile, at a level from 0 (clear) to 1 (thick).

Dust scatters the 940 nm light on its way out and back:
- extinction: the returned signal falls as exp(-2 k L r), so confidence drops
  (k = 0.35 per metre at level 1: a return from 3 m keeps 12 % of its signal);
- lost returns: with probability 1 - exp(-b L r) a return drowns
  (b = 0.25 per metre: at level 1 half the pile returns at 3 m are lost);
- backscatter: a fraction 0.25 L of the pixels reports the dust cloud itself,
  a return in the air at 0.3 m + an exponential distance (mean 0.8 m), always
  in front of the surface, with low confidence (300 to 2500);
- temporal noise grows by a factor 1 + 2 L.
At the benchmarks' 3 % (L = 0.03) that is 0.75 % air returns and about 2 %
of the returns from the pile lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EXTINCTION_PER_M = 0.35
LOSS_PER_M = 0.25
BACKSCATTER_FRACTION = 0.25
BACKSCATTER_MEAN_M = 0.8
BACKSCATTER_CONFIDENCE = (300, 2500)
NOISE_GROWTH = 2.0


@dataclass(frozen=True)
class DustEffect:
    level: float

    def noise_factor(self) -> float:
        return 1.0 + NOISE_GROWTH * self.level

    def survival(self, range_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel: the probability a return survives, and the signal factor it keeps."""
        path = np.nan_to_num(range_m, nan=0.0)
        return (np.exp(-LOSS_PER_M * self.level * path),
                np.exp(-2.0 * EXTINCTION_PER_M * self.level * path))

    def add_backscatter(self, range_m: np.ndarray, confidence: np.ndarray,
                        truth_ids: np.ndarray, rng: np.random.Generator, min_range_m: float,
                        confidence_min: int = 0) -> None:
        """Replace random pixels (in place) by returns from the dust in front of them."""
        count = int(rng.binomial(len(range_m), BACKSCATTER_FRACTION * self.level))
        if count == 0:
            return
        air = rng.integers(0, len(range_m), size=count)
        distance = min_range_m + rng.exponential(BACKSCATTER_MEAN_M, size=count)
        surface = range_m[air]
        in_front = np.where(np.isfinite(surface), np.minimum(distance, 0.9 * surface), distance)
        strength = rng.uniform(*BACKSCATTER_CONFIDENCE, size=count)
        seen = strength >= confidence_min
        air, strength = air[seen], strength[seen]
        range_m[air] = np.maximum(in_front[seen], min_range_m)
        confidence[air] = strength
        truth_ids[air] = -1
