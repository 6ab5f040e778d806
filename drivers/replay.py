"""Replay of a recording (driver "replay") through the same Sensor interface.

The sensor named NAME plays that sensor's frames of the recording at `path`:
at the recorded pace (the gaps between recorded timestamps) or, with
`replay_pace = "rate_hz"`, at `rate_hz` (as fast as asked). Arrays come back
bit-exact; only the timestamp is the host time of delivery, because every
consumer compares frame times with time.monotonic(). Frames are loaded one at
a time, so a long recording costs no memory.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.base import FrameIncomplete, FrameTimeout, Sensor, SensorDisconnected
from drivers.recording import RecordingError, frame_files, read_frame, read_meta
from edge.config import ConfigError
from edge.model import Frame

if TYPE_CHECKING:
    from edge.config import Config, SensorConfig


class ReplaySensor(Sensor):
    """Plays one sensor of a recording; loops or ends with SensorDisconnected."""

    def __init__(self, name: str, settings: SensorConfig) -> None:
        super().__init__(name)
        self._settings = settings
        self._directory = Path(settings.path).expanduser()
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
        self._recorded_s = [self._recorded_time_s(path) for path in self._files]
        self._seq_span = entries[-1][0] + 1  # a looped replay keeps seq increasing
        self._index = 0
        self._loops = 0
        self._start_s: float | None = None
        self._delivered = 0

    @classmethod
    def from_config(cls, name: str, config: Config, context: dict[str, Any]) -> ReplaySensor:
        return cls(name, config.sensors[name])

    @staticmethod
    def _recorded_time_s(path: Path) -> float:
        try:
            with np.load(path, allow_pickle=False) as data:
                return int(data["timestamp_ns"]) * 1e-9
        except (OSError, ValueError, KeyError) as exc:
            raise ConfigError(f"{path}: not a recording frame ({exc})") from None

    @property
    def serial(self) -> str:
        return self._serial

    def open(self) -> None:
        self._index = 0
        self._loops = 0
        self._delivered = 0
        self._start_s = time.monotonic()

    def close(self) -> None:
        self._start_s = None

    def _due_s(self) -> float:
        """When the next frame is due, in host time."""
        assert self._start_s is not None
        if self._settings.replay_pace == "rate_hz":
            return self._start_s + self._delivered / self._settings.rate_hz
        first, last = self._recorded_s[0], self._recorded_s[-1]
        period = (last - first) / max(len(self._recorded_s) - 1, 1)
        loop_span = last - first + period
        return self._start_s + self._loops * loop_span + self._recorded_s[self._index] - first

    def read(self, timeout_s: float) -> Frame:
        if self._start_s is None:
            raise SensorDisconnected(f"{self.name}: replay is not open")
        if self._index >= len(self._files):
            if not self._settings.loop:
                raise SensorDisconnected(f"{self.name}: recording {self._directory} ended")
            self._index = 0
            self._loops += 1
        wait_s = self._due_s() - time.monotonic()
        if wait_s > timeout_s:
            time.sleep(max(timeout_s, 0.0))
            raise FrameTimeout(f"{self.name}: next recorded frame is {wait_s:.3f} s away")
        if wait_s > 0:
            time.sleep(wait_s)
        path = self._files[self._index]
        self._index += 1
        self._delivered += 1
        try:
            recorded = read_frame(path, self.name, self._serial)
        except RecordingError as exc:
            raise FrameIncomplete(str(exc)) from None
        return Frame(
            sensor=self.name,
            serial=self._serial,
            seq=recorded.seq + self._loops * self._seq_span,
            timestamp_s=time.monotonic(),
            xyz_m=recorded.xyz_m,
            intensity=recorded.intensity,
            confidence=recorded.confidence,
            truth_ids=recorded.truth_ids,
        )

    def stats(self) -> dict[str, Any]:
        return {"frames": self._delivered, "loops": self._loops, "position": self._index}
