"""Replay of a recording (driver "replay") through the same Sensor interface.

The sensor named NAME plays that sensor's frames of the recording at `path`:
at the recorded pace (the gaps between recorded timestamps) or, with
`replay_pace = "rate_hz"`, at `rate_hz`. Arrays come back bit-exact; only the
timestamp is host time, because every consumer compares frame times with
time.monotonic().

Two ways to hold the frames:

- from disk (the default): each frame's `.npz` is read and decompressed when it
  is due, so a long recording costs no memory, but decompressing 640 x 480
  frames costs the service's own cores (about 14 Hz per sensor on a 2-core
  machine that also runs perception).
- `preload = true`: every frame is decoded once, when the sensor is created,
  and held in this process's memory as read-only arrays; a delivery then costs
  nothing but a wait. The decoded size is checked against
  `preload_budget_mib` before it is all decoded: over it, the sensor is refused
  with a ConfigError naming the key, the size needed and the frame count.

Timing, as a camera's: a frame is triggered when it is due and stamped with
that trigger time; with `sync_offset_s` (rate_hz pace) the triggers fall on a
grid shared by every sensor of the service (its start standing in for the PTP
epoch), so two replayed sensors are taken together as synchronised blazes are.
It is delivered `replay_latency_s` later plus a random delay (`replay_jitter_s`,
the scale of a half-normal distribution: most frames a little late, a few
later, never early), drawn from a generator seeded by the sensor's name so a
replay repeats. A reader that falls behind is not handed an ever older
backlog: it gets the frame of the latest trigger (the one a camera's buffer
holds), and at rate_hz pace the next trigger is a period after it.
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.base import FrameIncomplete, FrameTimeout, Sensor, SensorDisconnected
from drivers.recording import NPZ_ERRORS, RecordingError, frame_files, read_frame, read_meta
from edge.config import ConfigError
from edge.model import Frame

if TYPE_CHECKING:
    from drivers.context import SensorContext
    from drivers.replay_config import ReplaySensorConfig
    from edge.config import Config

MIB = 1024 * 1024


def frame_nbytes(frame: Frame) -> int:
    """Bytes of a decoded frame's arrays (what preloading holds per frame)."""
    arrays = (frame.xyz_m, frame.intensity, frame.confidence, frame.truth_ids,
              frame.truth_depth_m, *frame.images.values())
    return sum(int(array.nbytes) for array in arrays if array is not None)


def _read_only(frame: Frame) -> Frame:
    """The frame with its arrays made read-only: one decoded copy is handed out every
    loop, so no consumer may write into it."""
    for array in (frame.xyz_m, frame.intensity, frame.confidence, frame.truth_ids,
                  frame.truth_depth_m, *frame.images.values()):
        if array is not None:
            array.setflags(write=False)
    return frame


def preloaded(config: Config) -> Config:
    """`config` with every replay sensor set to preload (the CLIs' `--preload`)."""
    sensors = {name: sensor.model_copy(update={"preload": True})
               if sensor.driver == "replay" else sensor
               for name, sensor in config.sensors.items()}
    return config.model_copy(update={"sensors": sensors})


class ReplaySensor(Sensor):
    """Plays one sensor of a recording; loops or ends with SensorDisconnected."""

    def __init__(self, name: str, settings: ReplaySensorConfig, *, epoch_s: float | None = None
                 ) -> None:
        """`epoch_s`: the monotonic time the `sync_offset_s` grid counts from (the
        service's start, shared by its sensors); None: this sensor's creation."""
        super().__init__(name)
        self._settings = settings
        self._directory = Path(settings.path).expanduser()
        self._epoch_s = time.monotonic() if epoch_s is None else epoch_s
        try:
            meta = read_meta(self._directory)
        except RecordingError as exc:
            raise ConfigError(f"sensors.{name}.path: {exc}") from None
        if name not in meta.sensors:
            raise ConfigError(
                f"sensors.{name}.path: recording {self._directory} has no sensor {name!r} "
                f"(it has {sorted(meta.sensors)})"
            )
        self._serial = meta.sensors[name]
        entries = [
            (seq, path) for seq, sensor, path in frame_files(self._directory) if sensor == name
        ]
        if not entries:
            raise ConfigError(f"sensors.{name}.path: recording {self._directory} has no frames")
        self._files = [path for _, path in entries]
        self._frames: list[Frame] | None = self._preload() if settings.preload else None
        if self._frames is not None:
            self._recorded_s = [frame.timestamp_s for frame in self._frames]
        else:
            self._recorded_s = [self._recorded_time_s(path) for path in self._files]
        self._seq_span = entries[-1][0] + 1  # a looped replay keeps seq increasing
        self._period_s = 1.0 / settings.rate_hz
        self._rng = np.random.default_rng(zlib.crc32(name.encode()))
        self._index = 0
        self._loops = 0
        self._start_s: float | None = None
        self._next_trigger_s = 0.0
        self._delivered = 0

    @classmethod
    def from_config(cls, name: str, config: Config, context: SensorContext) -> ReplaySensor:
        return cls(name, config.sensors[name], epoch_s=context.start_monotonic_s)

    def _preload(self) -> list[Frame]:
        """Every frame decoded, within the budget: the first frame's size times the count
        is checked before the rest are read, the running total while they are."""
        budget = self._settings.preload_budget_mib * MIB
        frames: list[Frame] = []
        used = 0
        for path in self._files:
            try:
                frame = read_frame(path, self.name, self._serial)
            except RecordingError as exc:
                raise ConfigError(f"sensors.{self.name}.path: {exc}") from None
            used += frame_nbytes(frame)
            needed = used if frames else used * len(self._files)
            if needed > budget:
                raise ConfigError(
                    f"sensors.{self.name}.preload_budget_mib: recording {self._directory} "
                    f"needs about {needed / MIB:.1f} MiB decoded ({len(self._files)} frames), "
                    f"over the budget of {self._settings.preload_budget_mib:g} MiB; raise it "
                    f"or replay from disk (preload = false)")
            frames.append(_read_only(frame))
        return frames

    @staticmethod
    def _recorded_time_s(path: Path) -> float:
        try:
            with np.load(path, allow_pickle=False) as data:
                return int(data["timestamp_ns"]) * 1e-9
        except NPZ_ERRORS as exc:  # a 0-byte or truncated file too
            raise ConfigError(f"{path}: not a recording frame "
                              f"({exc or type(exc).__name__})") from None

    @property
    def serial(self) -> str:
        return self._serial

    @property
    def preloaded_mib(self) -> float:
        """Memory the decoded frames hold (0 when frames are read from disk)."""
        return sum(frame_nbytes(frame) for frame in self._frames or ()) / MIB

    def open(self) -> None:
        self._index = 0
        self._loops = 0
        self._delivered = 0
        self._start_s = time.monotonic()
        self._next_trigger_s = self._on_grid(self._start_s)

    def close(self) -> None:
        self._start_s = None

    def _on_grid(self, at_s: float, *, latest: bool = False) -> float:
        """The first trigger at or after `at_s` (`latest`: the last at or before it): with
        `sync_offset_s` at rate_hz pace, on the grid of periods from the epoch shared by
        the service's sensors; else `at_s` itself."""
        offset_s = self._settings.sync_offset_s
        if offset_s is None or self._settings.replay_pace != "rate_hz":
            return at_s
        grid_s = self._epoch_s + offset_s
        periods = (at_s - grid_s) / self._period_s
        periods = math.floor(periods + 1e-9) if latest else math.ceil(periods - 1e-9)
        return grid_s + periods * self._period_s

    def _due_s(self) -> float:
        """When the next frame is triggered, in host time."""
        assert self._start_s is not None
        if self._settings.replay_pace == "rate_hz":
            return self._next_trigger_s
        first, last = self._recorded_s[0], self._recorded_s[-1]
        period = (last - first) / max(len(self._recorded_s) - 1, 1)
        loop_span = last - first + period
        return self._start_s + self._loops * loop_span + self._recorded_s[self._index] - first

    def _delay_s(self) -> float:
        """From trigger to delivery: the fixed latency and a half-normal jitter."""
        jitter_s = self._settings.replay_jitter_s
        extra = abs(float(self._rng.normal(0.0, jitter_s))) if jitter_s > 0 else 0.0
        return self._settings.replay_latency_s + extra

    def read(self, timeout_s: float) -> Frame:
        if self._start_s is None:
            raise SensorDisconnected(f"{self.name}: replay is not open")
        if self._index >= len(self._files):
            if not self._settings.loop:
                raise SensorDisconnected(f"{self.name}: recording {self._directory} ended")
            self._index = 0
            self._loops += 1
        now_s = time.monotonic()
        trigger_s = self._due_s()
        if trigger_s < now_s:  # late: the frame triggered last, waiting to be fetched
            trigger_s = self._on_grid(now_s, latest=True)
        delivery_s = trigger_s + self._delay_s()
        wait_s = delivery_s - now_s
        if wait_s > timeout_s:
            time.sleep(max(timeout_s, 0.0))
            raise FrameTimeout(f"{self.name}: next recorded frame is {wait_s:.3f} s away")
        if wait_s > 0:
            time.sleep(wait_s)
        index = self._index
        self._index += 1
        self._delivered += 1
        self._next_trigger_s = self._on_grid(max(self._next_trigger_s, trigger_s)
                                             + self._period_s)
        if self._frames is not None:
            recorded = self._frames[index]
        else:
            try:
                recorded = read_frame(self._files[index], self.name, self._serial)
            except RecordingError as exc:
                raise FrameIncomplete(str(exc)) from None
        return replace(recorded, sensor=self.name, serial=self._serial,
                       seq=recorded.seq + self._loops * self._seq_span, timestamp_s=trigger_s)

    def stats(self) -> dict[str, Any]:
        return {"frames": self._delivered, "loops": self._loops, "position": self._index}
