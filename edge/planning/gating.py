"""Target gating: only targets seen in several consecutive, usable frame sets leave.

One frame set can hold a phantom (dust, a flying pixel cluster, the boom's
own hammer) or a rock that is still rolling. A target is therefore released
only after its rock has been tracked through `confirm_frames` consecutive
frame sets. Tracks follow the rock's centroid, which moves less from frame to
frame than the break point (two nearly equal patches can swap). Matching is
greedy by distance within `track_radius_m`; a track keeps its id while its
rock is unseen for up to `track_forget_frames` frame sets, but any miss
restarts its confirmation.

A frame set that may not be acted on (the caller says `allowed=False`:
BLIND, FAULT, boom in view or moving; or its plan was made without break
points for that reason, `Plan.aimed`) is no evidence either: it releases
nothing and restarts every confirmation, so targets after a strike are
confirmed on fresh data only. A plan older than `max_age_s` releases nothing;
a plan not newer than the last one (a repeat, or out of order), or without a
finite timestamp, changes nothing.
One gate serves one perception loop; it is not thread-safe.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from edge.config import PlanningConfig
from edge.model import Plan
from edge.planning.matching import match_nearest


@dataclass(slots=True)
class _Track:
    id: int
    position_m: np.ndarray
    confirmations: int = 1
    misses: int = 0


class TargetGate:
    """Confirms targets across frame sets and gives them stable track ids."""

    def __init__(self, config: PlanningConfig) -> None:
        self._config = config
        self._tracks: list[_Track] = []
        self._next_id = 0
        self._last_timestamp_s = -math.inf

    def update(self, plan: Plan, now_s: float, *, allowed: bool) -> Plan:
        """`plan` with only its confirmed targets (track ids set, order renumbered from 0)."""
        if not math.isfinite(plan.timestamp_s) or plan.timestamp_s <= self._last_timestamp_s:
            return dataclasses.replace(plan, targets=[])
        self._last_timestamp_s = plan.timestamp_s
        matched = self._track(plan)
        if not allowed or not plan.aimed:
            for track in self._tracks:
                track.confirmations = 0
            return dataclasses.replace(plan, targets=[])
        if now_s - plan.timestamp_s > self._config.max_age_s:
            return dataclasses.replace(plan, targets=[])
        released = [
            (target, track)
            for target, track in zip(plan.targets, matched, strict=True)
            if track.confirmations >= self._config.confirm_frames
        ]
        targets = [
            dataclasses.replace(target, order=order, track_id=track.id)
            for order, (target, track) in enumerate(released)
        ]
        return dataclasses.replace(plan, targets=targets)

    def reset(self) -> None:
        """Forget every track (e.g. after the sensors were recalibrated)."""
        self._tracks.clear()
        self._last_timestamp_s = -math.inf

    def _track(self, plan: Plan) -> list[_Track]:
        """Match the plan's targets to tracks; one track per target, in target order. A
        plan made without break points (`Plan.aimed`) has no targets: its oversize rocks
        keep their tracks instead, so ids stay stable while the boom is busy."""
        centroids = {rock.id: np.asarray(rock.centroid_m, dtype=float) for rock in plan.rocks}
        if plan.aimed:
            positions = [centroids.get(t.rock_id, np.asarray(t.break_point_m))
                         for t in plan.targets]
        else:
            positions = [centroids[rock.id]
                         for rock, big in zip(plan.rocks, plan.oversize, strict=True) if big]
        matched = match_nearest(positions, [track.position_m for track in self._tracks],
                                self._config.track_radius_m)
        assigned = {target_index: self._tracks[track_index]
                    for target_index, track_index in matched.items()}
        used = set(matched.values())
        survivors: list[_Track] = []
        for track_index, track in enumerate(self._tracks):
            if track_index in used:
                continue
            track.confirmations = 0
            track.misses += 1
            if track.misses <= self._config.track_forget_frames:
                survivors.append(track)
        result: list[_Track] = []
        for target_index, position in enumerate(positions):
            track = assigned.get(target_index)
            if track is None:
                track = _Track(id=self._next_id, position_m=position)
                self._next_id += 1
            else:
                track.position_m = position
                track.confirmations += 1
                track.misses = 0
            result.append(track)
        kept = {id(track) for track in result}
        self._tracks = result + [track for track in survivors if id(track) not in kept]
        return result
