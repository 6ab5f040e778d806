"""Helpers for the boom link tests: configs on private virtual channels, a scripted controller."""

from __future__ import annotations

import itertools
import time
import uuid
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from edge.boomlink import codec
from edge.config import Config, load_config, merge_tables
from edge.model import Plan, Target


def make_config(can_table: dict[str, Any] | None = None,
                boom_sim: dict[str, Any] | None = None) -> Config:
    """The default config on a virtual channel of its own (tests never hear each other)."""
    data = load_config().model_dump()
    data = merge_tables(data, {"can": {"channel": f"test-{uuid.uuid4().hex}", **(can_table or {})},
                               "boom_sim": boom_sim or {}})
    return Config.model_validate(data)


def listener(config: Config) -> can.BusABC:
    return can.Bus(interface="virtual", channel=config.can.channel)


def boom_frame(config: Config, state: codec.BoomState = codec.BoomState.PARKED, *,
               in_view: bool = False, accepted_plan_id: int = 0,
               accepted_index: int | None = None, counter: int = 0) -> can.Message:
    status = codec.BoomStatus(state, in_view, accepted_plan_id, accepted_index)
    payload = codec.encode_boom_status(status, counter)
    return can.Message(arbitration_id=codec.frame_id(codec.BOOM, config.can.controller_address),
                       data=payload, is_extended_id=True)


class FakeClock:
    """A Clock that moves only when the test says (monotonic and wall time together)."""

    def __init__(self, monotonic_s: float = 1000.0, wall_s: float = 1.7e9) -> None:
        self.monotonic_s = monotonic_s
        self.wall_s = wall_s

    def monotonic(self) -> float:
        return self.monotonic_s

    def time(self) -> float:
        return self.wall_s

    def advance(self, seconds: float) -> None:
        self.monotonic_s += seconds
        self.wall_s += seconds


class ScriptedController:
    """A controller whose BOOM_STATUS the test sets; sends it with a correct counter."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.bus = listener(config)
        self.counter = itertools.count()
        self.state = codec.BoomState.PARKED
        self.in_view = False
        self.accepted_plan_id = 0

    def send(self) -> None:
        self.bus.send(boom_frame(self.config, self.state, in_view=self.in_view,
                                 accepted_plan_id=self.accepted_plan_id,
                                 counter=next(self.counter)))

    def close(self) -> None:
        self.bus.shutdown()


def wait_for(predicate: Callable[[], bool], timeout_s: float = 3.0,
             tick: Callable[[], None] | None = None) -> bool:
    """Poll `predicate` (calling `tick` between polls) until it holds or time runs out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        if tick is not None:
            tick()
        time.sleep(0.02)
    return predicate()


def make_plan(points: list[tuple[float, float, float]], *, timestamp_s: float | None = None,
              frame_set_id: int = 1) -> Plan:
    """A plan with one upward-facing target per point, in the given breaking order."""
    targets = [Target(rock_id=i, break_point_m=np.array(p, dtype=float),
                      normal=np.array([0.0, 0.0, 1.0]), difficulty=1.5 + i, order=i)
               for i, p in enumerate(points)]
    stamp = time.monotonic() if timestamp_s is None else timestamp_s
    return Plan(frame_set_id=frame_set_id, timestamp_s=stamp, rocks=[], oversize=[],
                targets=targets)


class Tap:
    """A listener on the link's channel that sorts what it hears by message."""

    def __init__(self, config: Config) -> None:
        self.bus = listener(config)
        self._ids = {codec.frame_id(name, config.can.source_address): name
                     for name in (codec.STATUS, codec.TARGET)}
        self._ids[codec.frame_id(codec.BOOM, config.can.controller_address)] = codec.BOOM
        self._frames: dict[str, list[tuple[int, dict[str, float]]]] = {
            name: [] for name in self._ids.values()}

    def take(self, name: str) -> list[tuple[int, dict[str, float]]]:
        """Every frame of message `name` heard since the last take: (alive counter, signals)."""
        while (msg := self.bus.recv(timeout=0)) is not None:
            if msg.arbitration_id in self._ids:
                kind = self._ids[msg.arbitration_id]
                self._frames[kind].append(codec.check_frame(kind, msg.arbitration_id,
                                                            bytes(msg.data)))
        frames, self._frames[name] = self._frames[name], []
        return frames

    def close(self) -> None:
        self.bus.shutdown()
