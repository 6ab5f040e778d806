"""The black box: the last seconds of frame sets, kept in memory and written as a
recording when something goes wrong or someone asks.

Frame sets are kept at `[blackbox] rate_hz` (not every one: two 640 x 480 ToF
frames are 9.8 MB, 12.3 MB simulated with their truth) for `seconds`, so memory is
bounded by `seconds x rate_hz` frame sets, and by `memory_budget_mb`: of those, as many
of the newest as fit it (`edge.service.byte_budget`; the newest always). The budget
caps the memory whatever the sensors deliver (a stereo pair's pictures, a larger
resolution); where it, not `seconds`, sets how far back the box reaches, its health
check (`check`) says so as WARN, until sets age out of `seconds` again.

A snapshot (on a transition to FAULT or BLIND, `POST /api/snapshot`, SIGUSR1) copies
that list and writes it on a thread of its own into `directory/STAMP_REASON/` as a
recording `edge detect` reads (the sensors of
the newest frame set, from every held set that has them all; each set's frames
numbered by the frame set, as `edge detect` pairs them, not by their sensors'
sequence numbers, which part when one sensor drops a frame); it is written
under a dot-name and renamed when whole (the dot-names a kill or a stop cut short
are removed by the next snapshot). Then the oldest snapshots are removed
until the directory is within `disk_budget_mb`. One snapshot is written at a
time; a request meanwhile, or before any frame set is held, is refused
(and counted), not queued.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from drivers.recording import RecordingWriter
from edge.config import BlackBoxConfig
from edge.errors import OutputError
from edge.health.checks import CheckResult, Level
from edge.metrics import BLACKBOX_REASONS as REASONS
from edge.model import FrameSet
from edge.service.byte_budget import NewestWithin, array_bytes

log = logging.getLogger(__name__)

class SnapshotRefused(Exception):
    """No snapshot now: one is being written, or nothing is held yet; the message says."""


class BlackBox:
    def __init__(self, config: BlackBoxConfig, serials: dict[str, str],
                 on_written: Callable[[str, Path, int], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """`on_written(reason, path, bytes)` after each snapshot (metrics)."""
        self.directory = Path(config.directory)
        self._config = config
        self._serials = serials
        self._on_written = on_written
        self._clock = clock
        #: (kept at, frame set), oldest first
        self._sets: NewestWithin[tuple[float, FrameSet]] = NewestWithin(
            config.memory_budget_mb * 1e6, size_of=lambda kept: array_bytes(kept[1]))
        #: the budget forgot a set younger than `seconds`, and none has aged out since
        self._short_by_budget = False
        self._lock = threading.Lock()
        self._last_kept_s = -float("inf")
        self._writer: threading.Thread | None = None

    def offer(self, frame_set: FrameSet) -> None:
        """Keep `frame_set` if one is due (`rate_hz`); forget those older than `seconds`,
        then the oldest beyond `memory_budget_mb`."""
        now_s = self._clock()
        if now_s - self._last_kept_s < 1.0 / self._config.rate_hz:
            return
        with self._lock:
            self._last_kept_s = now_s
            aged_out = False
            while (oldest := self._sets.oldest()) is not None and (
                    now_s - oldest[0] > self._config.seconds):
                self._sets.drop_oldest()
                aged_out = True
            crowded_out = self._sets.add((now_s, frame_set)) > 0
            was_short = self._short_by_budget
            self._short_by_budget = crowded_out or (was_short and not aged_out)
            if self._short_by_budget != was_short:
                log.log(logging.WARNING if self._short_by_budget else logging.INFO,
                        "black box: %s", self._check_locked(now_s).message)

    def held(self) -> int:
        with self._lock:
            return len(self._sets)

    def check(self) -> CheckResult:
        """The named check "black box": WARN while `memory_budget_mb`, not `seconds`,
        sets how far back the held frame sets reach (a snapshot then holds less than
        asked), else OK."""
        with self._lock:
            return self._check_locked(self._clock())

    def _check_locked(self, now_s: float) -> CheckResult:
        held, held_mb = len(self._sets), self._sets.held_bytes / 1e6
        budget_mb = self._config.memory_budget_mb
        oldest = self._sets.oldest()
        reach_s = 0.0 if oldest is None else now_s - oldest[0]
        values = {"frame_sets": float(held), "held_mb": round(held_mb, 1),
                  "reach_s": round(reach_s, 1)}
        if self._short_by_budget:
            return CheckResult(
                "black box", Level.WARN,
                f"memory budget {budget_mb:g} MB holds {held} frame sets ({held_mb:.0f} MB),"
                f" {reach_s:.1f} s of the {self._config.seconds:g} s asked", values)
        return CheckResult("black box", Level.OK,
                           f"{held} frame sets held, {held_mb:.0f} of {budget_mb:g} MB", values)

    def snapshot(self, reason: str) -> Path:
        """Start writing what is held; the directory it will have once whole."""
        if reason not in REASONS:
            raise ValueError(f"unknown black-box reason {reason!r}")
        with self._lock:
            if self._writer is not None and self._writer.is_alive():
                raise SnapshotRefused(f"a snapshot is being written ({self._writer.name})")
            sets = [frame_set for _, frame_set in self._sets]
            if not sets:
                raise SnapshotRefused("no frame set held yet")
            stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%f")[:-3]
            target = self.directory / f"{stamp}Z_{reason}"
            suffix = 1
            while target.exists():  # two requests within one millisecond
                target = self.directory / f"{stamp}Z_{reason}-{suffix}"
                suffix += 1
            self._writer = threading.Thread(target=self._write, args=(sets, target, reason),
                                            name=f"blackbox {target.name}", daemon=True)
            self._writer.start()
        return target

    def wait(self, timeout_s: float) -> bool:
        """Wait for the snapshot being written (tests, clean stop); True when none is."""
        writer = self._writer
        if writer is not None:
            writer.join(timeout_s)
        return writer is None or not writer.is_alive()

    def _write(self, sets: list[FrameSet], target: Path, reason: str) -> None:
        partial = target.with_name(f".{target.name}.partial")
        for stale in self.directory.glob(".*.partial"):  # cut short by a kill or a stop
            shutil.rmtree(stale, ignore_errors=True)
        # A recording's frame sets all carry the same sensors: those of the newest frame
        # set (what the service saw last); older sets without one of them are left out.
        sensors = sorted(name for name, frame in sets[-1].frames.items()
                         if frame.xyz_m is not None)
        whole = [s for s in sets if all(name in s.frames and s.frames[name].xyz_m is not None
                                        for name in sensors)]
        try:
            writer = RecordingWriter(partial, {n: self._serials.get(n, "") for n in sensors},
                                     existing="overwrite")  # left by a crash
            for frame_set in whole:
                for name in sensors:  # the sensors' own numbers part after a drop
                    writer.write(dataclasses.replace(frame_set.frames[name],
                                                     seq=frame_set.id))
            partial.rename(target)
        except (OSError, OutputError) as exc:  # OutputError: a frame file, disk full
            log.error("black box %s not written: %s", target, exc)
            shutil.rmtree(partial, ignore_errors=True)
            return
        size = _size_bytes(target)
        log.warning("black box: %d frame sets of %s (%s) written to %s, %.1f MB", len(whole),
                    ", ".join(sensors), reason, target, size / 1e6)
        self._prune()
        if self._on_written is not None:
            self._on_written(reason, target, size)

    def _prune(self) -> None:
        """Remove the oldest snapshots until the directory is within the budget."""
        budget = self._config.disk_budget_mb * 1e6
        snapshots = sorted(p for p in self.directory.iterdir()
                           if p.is_dir() and not p.name.startswith("."))
        sizes = {p: _size_bytes(p) for p in snapshots}
        total = sum(sizes.values())
        for path in snapshots[:-1]:  # the newest stays, even alone over the budget
            if total <= budget:
                break
            shutil.rmtree(path, ignore_errors=True)
            total -= sizes[path]
            log.info("black box: removed %s (disk budget %.0f MB)", path.name,
                     self._config.disk_budget_mb)

    def disk_bytes(self) -> int:
        if not self.directory.is_dir():
            return 0
        return sum(_size_bytes(p) for p in self.directory.iterdir() if p.is_dir())


def _size_bytes(directory: Path) -> int:
    return sum(f.stat().st_size for f in directory.iterdir() if f.is_file())
