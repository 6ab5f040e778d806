"""Rocks that stay: a rock that lies on the bars does not pass, whatever it measures.

The sieve rule (`oversize.py`) judges a rock by what the cameras see of it. A boulder
lying tilted, or partly hidden by a neighbour, can measure under the mesh and still
not fit through (seen from above 0.51 x 0.44 m, a rock of 0.63 x 0.60 x 0.34 m). The
grate itself gives the answer the measurement cannot: a rock that can pass falls
through, or the next load's impact pushes it through, within seconds; one that still
lies where it was after the flow had `[planning] stay_s` seconds to move it is a
hang-up, and an operator would break or push it. `StayWatch` makes such a rock a
target, so that it is struck instead of staying under every load that follows.

Contract:

- The caller (`make_plan`) passes, once per frame set and in time order, the centroids
  of the rocks that are *near the mesh*: measured passing, but with their intermediate
  dimension at least `mesh_m - stay_margin_m`. Rocks far below the mesh (gravel, small
  pieces) are never watched: they pass, and striking them would waste the boom.
- Each such rock is followed by its centroid: matched greedily, nearest first, to a
  watch whose *anchor* (where the rock lay when its stay began) is within
  `stay_radius_m`. A rock further than that from every anchor (it moved, or it is new)
  starts a watch of its own at `now_s`. A watch not matched for more than
  `stay_forget_s` (the rock fell through, was struck or pushed, or stays hidden) is
  dropped; briefer misses (the boom in view, a frame set where the rock measured just
  outside the band) keep its clock.
- `update` answers, per centroid, whether the rock has stayed at least `stay_s`:
  from then on it is oversize by staying (`Plan.stayed`), and gets a break point like
  any oversize rock. `newly_stayed` counts the rocks that crossed that line in the last
  update (the service's `rockbreaker_rocks_stayed_total`).
- Time is passed in (the frame set's trigger time, monotonic seconds): a call that is
  not newer than the last one, or not finite, answers False for every rock and changes
  nothing. `stay_s` 0 turns the rule off (`enabled`). One watch serves one perception
  loop; it is not thread-safe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.config import PlanningConfig
from edge.planning.matching import match_nearest


@dataclass(slots=True)
class _Stay:
    anchor_m: np.ndarray
    since_s: float
    seen_s: float
    stayed: bool = False


class StayWatch:
    """Follows near-mesh rocks over time; says which have stayed `stay_s` in place."""

    def __init__(self, config: PlanningConfig) -> None:
        self._config = config
        self._stays: list[_Stay] = []
        self._last_s = -math.inf
        self.newly_stayed = 0

    @property
    def enabled(self) -> bool:
        return self._config.stay_s > 0

    def update(self, centroids_m: np.ndarray, now_s: float) -> list[bool]:
        """Whether each rock (K x 3 centroids, world frame) has stayed `stay_s` in place."""
        centroids = np.asarray(centroids_m, dtype=float).reshape(-1, 3)
        self.newly_stayed = 0
        if not self.enabled or not math.isfinite(now_s) or now_s <= self._last_s:
            return [False] * len(centroids)
        self._last_s = now_s
        config = self._config
        found = match_nearest(centroids, [stay.anchor_m for stay in self._stays],
                              config.stay_radius_m)
        matched = {rock: self._stays[index] for rock, index in found.items()}
        used = set(found.values())
        kept = [stay for index, stay in enumerate(self._stays)
                if index not in used and now_s - stay.seen_s <= config.stay_forget_s]
        answer = []
        for rock, centroid in enumerate(centroids):
            stay = matched.get(rock)
            if stay is None:
                stay = _Stay(anchor_m=centroid.copy(), since_s=now_s, seen_s=now_s)
            stay.seen_s = now_s
            stayed = now_s - stay.since_s >= config.stay_s
            if stayed and not stay.stayed:
                self.newly_stayed += 1
            stay.stayed = stayed
            answer.append(stayed)
            kept.append(stay)
        self._stays = kept
        return answer

    def reset(self) -> None:
        """Forget every watch (e.g. after the sensors were recalibrated)."""
        self._stays.clear()
        self._last_s = -math.inf
        self.newly_stayed = 0
