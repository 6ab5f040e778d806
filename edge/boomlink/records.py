"""PlanEncoder: a plan's targets as EDGE_TARGET records, in the configured wire frame.

Targets go out in breaking order, at most max_targets of them, transformed to
the boom frame when `[can] target_frame = "boom"`, normals unit length, values
rounded as cantools puts them on the wire, and every record encoded once so a
value off the DBC's range refuses the plan instead of wrapping.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from edge.boomlink.codec import TARGET, TargetRecord, encode_target_pages, message
from edge.config import CanConfig, ConfigError
from edge.model import Plan


class PlanEncoder:
    """Plan -> wire records; raises ValueError or cantools EncodeError for what cannot go out."""

    def __init__(self, cfg: CanConfig) -> None:
        self._max_targets = cfg.max_targets
        self._boom_frame = cfg.target_frame == "boom"
        if self._boom_frame and cfg.boom_transform is None:  # edge.poses.with_boom_frame sets it
            raise ConfigError('config key can.target_frame: "boom" without a boom transform: '
                              'run `edge calibrate boom`')
        self._world_to_boom = np.eye(4) if cfg.boom_transform is None else np.asarray(
            cfg.boom_transform, dtype=float)
        self._max_difficulty = float(message(TARGET).get_signal_by_name("Difficulty").maximum)

    def records(self, plan: Plan, plan_id: int) -> tuple[TargetRecord, ...]:
        """The plan's targets in the wire frame (one count-zero record for an empty plan)."""
        targets = sorted(plan.targets, key=lambda target: target.order)[: self._max_targets]
        if not targets:
            empty = TargetRecord(plan_id, 0, 0, self._boom_frame, 0.0, (0.0, 0.0, 0.0),
                                 (0.0, 0.0, 0.0))
            records: tuple[TargetRecord, ...] = (empty,)
        else:
            records = tuple(
                self._record(target.break_point_m, target.normal, target.difficulty,
                             plan_id, index, len(targets), stayed=target.stayed)
                for index, target in enumerate(targets)
            )
        for record in records:
            encode_target_pages(record, 0)  # raises EncodeError for values off the wire's range
        return records

    def _record(self, point_m: np.ndarray, normal: np.ndarray, difficulty: float,
                plan_id: int, index: int, count: int, *, stayed: bool = False
                ) -> TargetRecord:
        point = np.asarray(point_m, dtype=float).reshape(3)
        direction = np.asarray(normal, dtype=float).reshape(3)
        if self._boom_frame:
            point = self._world_to_boom[:3, :3] @ point + self._world_to_boom[:3, 3]
            direction = self._world_to_boom[:3, :3] @ direction
        length = float(np.linalg.norm(direction))
        if not (np.all(np.isfinite(point)) and math.isfinite(length) and length > 0):
            raise ValueError(f"target {index}: break point or normal is not finite")
        if not math.isfinite(difficulty):
            raise ValueError(f"target {index}: difficulty is not finite")
        direction = direction / length
        return TargetRecord(
            plan_id=plan_id,
            index=index,
            count=count,
            boom_frame=self._boom_frame,
            difficulty=round(min(max(float(difficulty), 0.0), self._max_difficulty), 2),
            point_m=tuple(round(float(v), 3) for v in point),  # type: ignore[arg-type]
            normal=tuple(round(float(v), 4) for v in direction),  # type: ignore[arg-type]
            stayed=stayed,
        )


def same_content(old: tuple[TargetRecord, ...], new: tuple[TargetRecord, ...]) -> bool:
    """The two record sets are equal on the wire but for their plan id."""
    return len(old) == len(new) and all(
        dataclasses.replace(a, plan_id=0) == dataclasses.replace(b, plan_id=0)
        for a, b in zip(old, new, strict=True)
    )
