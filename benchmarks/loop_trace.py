"""Where each frame set's time went on its way through the service, for bench_service.

The service's latency histograms say how long each stage takes on average; they do not
say what the slowest plans spent. This trace times every frame set at each hand-over,
in the benchmark's process only: `install()` wraps four of the loop's methods (the
crop on arrival, the mailbox put, the planning stage's step, and reads the perception
stage's own clock readings from what it hands on) before the service starts, and
`add()` (from the App's `on_plan` hook) turns one frame set's readings into one row;
`gc.callbacks` times the collector's pauses. Each wrap costs two clock readings and a
store into arrays allocated before the run, so the trace neither slows the loop
measurably nor shows as growth of its memory.

A plan's latency (oldest frame's trigger to the plan decision) is cut into SEGMENTS
that add up to it:

- `arrival`: from the oldest trigger to the last frame of the set reaching its crop
  (the sensor's delivery, the partner's later trigger, the thread's wake-up),
- `crop`: from then to the set's last crop done,
- `handover`: to the set formed by the synchroniser and put in perception's mailbox,
- `queued`: to the perception stage taking it (busy with the previous set, or waking),
- `fusion`, `segmentation`: the perception stage's own readings,
- `to_planning`: to the planning stage taking it,
- `planning`: plan, gate and offer, to the plan decision.
"""

from __future__ import annotations

import gc
import threading
import time

import numpy as np

from edge.model import FrameSet
from edge.service.mailbox import Mailbox
from edge.service.perception import FrameCrops, PerceptionWorker

SEGMENTS = ("arrival", "crop", "handover", "queued", "fusion", "segmentation",
            "to_planning", "planning")
#: frames and frame sets remembered until their plan: a few periods are ever in flight
RING = 512
#: a collector pause longer than this is listed with its time
LONG_PAUSE_S = 0.005


class LoopTrace:
    """Per-frame and per-frame-set clock readings in rings, one row of segment times
    per plan in arrays of `capacity` rows (rows past it are not kept, and counted)."""

    def __init__(self, sensors: list[str], capacity: int) -> None:
        self._sensor_index = {name: at for at, name in enumerate(sensors)}
        shape = (len(sensors), RING)
        self._frame_seq = np.full(shape, -1, dtype=np.int64)
        self._frame_in = np.full(shape, np.nan)
        self._frame_out = np.full(shape, np.nan)
        self._set_id = np.full((2, RING), -1, dtype=np.int64)  # formed, segmented
        self._set_s = np.full((5, RING), np.nan)  # formed, started, fused, segmented, planning
        self._set_points = np.zeros(RING, dtype=np.int64)  # the fused cloud's points
        self.rows = np.full((capacity, len(SEGMENTS)), np.nan)
        self.first_seq = np.full(capacity, -1, dtype=np.int64)
        self.done_s = np.full(capacity, np.nan)  # the plan decision, monotonic s
        self.points = np.zeros(capacity, dtype=np.int64)  # the fused cloud's points
        self.missed = 0
        self._count = 0
        self._lock = threading.Lock()
        #: per generation: collections, seconds in them, the longest; from `begin()` on
        self.gc_pauses = {generation: [0, 0.0, 0.0] for generation in range(3)}
        #: (monotonic s, generation, ms) of the pauses over LONG_PAUSE_S, the first few
        self.long_gc_pauses: list[tuple[float, int, float]] = []
        self._gc_started_s = 0.0
        self._counting = False

    def begin(self) -> None:
        """Count the collector's pauses from now on (the service has started)."""
        self._counting = True

    def on_gc(self, phase: str, info: dict) -> None:
        """gc.callbacks: the collector's pauses (it holds the interpreter lock)."""
        if phase == "start":
            self._gc_started_s = time.perf_counter()
            return
        if not self._counting:
            return
        pause_s = time.perf_counter() - self._gc_started_s
        pauses = self.gc_pauses[info["generation"]]
        pauses[0] += 1
        pauses[1] += pause_s
        pauses[2] = max(pauses[2], pause_s)
        if pause_s > LONG_PAUSE_S and len(self.long_gc_pauses) < 20:
            self.long_gc_pauses.append((time.monotonic(), info["generation"],
                                        round(pause_s * 1000, 1)))

    def gc_figures(self, start_s: float) -> dict:
        """Pauses per generation, and the long ones at seconds since `start_s`."""
        return {"by_generation": {
                    str(generation): {"collections": count, "total_ms": round(total * 1000, 1),
                                      "max_ms": round(longest * 1000, 2)}
                    for generation, (count, total, longest) in self.gc_pauses.items()},
                "long": [{"at_s": round(at_s - start_s, 1), "generation": generation,
                          "ms": ms} for at_s, generation, ms in self.long_gc_pauses]}

    # --- readings, from the service's threads -------------------------------------------

    def frame(self, sensor: str, seq: int, in_s: float, out_s: float) -> None:
        at = self._sensor_index.get(sensor)
        if at is None:
            return
        slot = seq % RING
        self._frame_seq[at, slot] = seq
        self._frame_in[at, slot] = in_s
        self._frame_out[at, slot] = out_s

    def formed(self, frame_set_id: int, at_s: float) -> None:
        slot = frame_set_id % RING
        self._set_id[0, slot] = frame_set_id
        self._set_s[0, slot] = at_s

    def segmented(self, frame_set_id: int, started_s: float, fused_s: float,
                  segmented_s: float, planning_s: float, points: int = 0) -> None:
        slot = frame_set_id % RING
        self._set_id[1, slot] = frame_set_id
        self._set_s[1:, slot] = (started_s, fused_s, segmented_s, planning_s)
        self._set_points[slot] = points

    # --- one row per plan ---------------------------------------------------------------

    def add(self, frame_set: FrameSet, done_s: float) -> None:
        """The segments of `frame_set`'s latency, its plan decided at `done_s`."""
        trigger_s = frame_set.timestamp_s
        ins, outs = [], []
        for frame in frame_set.frames.values():
            at = self._sensor_index.get(frame.sensor)
            slot = frame.seq % RING
            if at is None or self._frame_seq[at, slot] != frame.seq:
                continue
            ins.append(self._frame_in[at, slot])
            outs.append(self._frame_out[at, slot])
        slot = frame_set.id % RING
        known = (len(ins) == len(frame_set.frames)
                 and self._set_id[0, slot] == frame_set.id == self._set_id[1, slot])
        with self._lock:
            if not known or self._count >= len(self.rows):
                self.missed += 1
                return
            formed_s, started_s, fused_s, segmented_s, planning_s = self._set_s[:, slot]
            arrived_s, cropped_s = max(ins), max(outs)
            self.rows[self._count] = (arrived_s - trigger_s, cropped_s - arrived_s,
                                      formed_s - cropped_s, started_s - formed_s,
                                      fused_s - started_s, segmented_s - fused_s,
                                      planning_s - segmented_s, done_s - planning_s)
            self.first_seq[self._count] = min(frame.seq for frame in frame_set.frames.values())
            self.done_s[self._count] = done_s
            self.points[self._count] = self._set_points[slot]
            self._count += 1

    def filled(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return self.rows[:self._count].copy(), self.first_seq[:self._count].copy()

    def between(self, from_s: float, to_s: float) -> dict | None:
        """The plans decided in [from_s, to_s) (monotonic s): their median segment
        times (ms), whether a slow window's time went to waiting for frames or to work,
        and their fused clouds' median points, how heavy its frame sets were."""
        with self._lock:
            done = self.done_s[:self._count]
            inside = (done >= from_s) & (done < to_s)
            rows, points = self.rows[:self._count][inside], self.points[:self._count][inside]
        if not len(rows):
            return None
        return {"median_segments_ms": dict(zip(
                    SEGMENTS, np.round(np.median(rows, axis=0) * 1000, 1).tolist(),
                    strict=True)),
                "median_cloud_points": int(np.median(points))}


def install(trace: LoopTrace) -> None:
    """Wrap the loop's hand-overs so that `trace` gets their clock readings. Class-level,
    before the App starts (its threads bind the methods then); this benchmark process
    runs one service, so nothing else sees the wraps."""
    crop_add = FrameCrops.add
    mailbox_put = Mailbox.put
    plan = PerceptionWorker.plan

    def traced_add(self: FrameCrops, frame) -> None:
        in_s = time.monotonic()
        crop_add(self, frame)
        trace.frame(frame.sensor, frame.seq, in_s, time.monotonic())

    def traced_put(self: Mailbox, item) -> None:
        if isinstance(item, FrameSet):
            trace.formed(item.id, time.monotonic())
        mailbox_put(self, item)

    def traced_plan(self: PerceptionWorker, segmented):
        trace.segmented(segmented.frame_set.id, segmented.started_s, segmented.fused_s,
                        segmented.segmented_s, time.monotonic(),
                        len(segmented.cloud.points_m))
        return plan(self, segmented)

    FrameCrops.add = traced_add
    Mailbox.put = traced_put
    PerceptionWorker.plan = traced_plan
    gc.callbacks.append(trace.on_gc)


def summarize(rows: np.ndarray, first_seq: np.ndarray, frames_per_loop: int | None,
              missed: int) -> dict:
    """Median segment times (ms) over all plans, and the mean over the slowest 1 % and
    over those above 50 ms, with each segment's share of their excess over the median
    plan; for a replay, the recorded frames the slowest 1 % began with most often."""
    if not len(rows):
        return {"plans": 0, "missed": missed}
    ms = rows * 1000
    median = np.median(ms, axis=0)
    total = ms.sum(axis=1)

    def group(mask: np.ndarray) -> dict | None:
        if not mask.any():
            return None
        mean = ms[mask].mean(axis=0)
        excess = mean - median
        share = excess / excess.sum() if excess.sum() > 0 else np.zeros_like(excess)
        return {"plans": int(mask.sum()), "latency_ms": round(float(total[mask].mean()), 1),
                "mean_ms": dict(zip(SEGMENTS, np.round(mean, 1).tolist(), strict=True)),
                "share_of_excess": dict(zip(SEGMENTS, np.round(share, 2).tolist(),
                                            strict=True))}

    slowest = total >= np.percentile(total, 99)
    result = {
        "plans": len(rows), "missed": missed,
        "median_ms": dict(zip(SEGMENTS, np.round(median, 1).tolist(), strict=True)),
        "slowest_1_percent": group(slowest),
        "over_50_ms": group(total > 50),
    }
    if frames_per_loop:
        index, counts = np.unique(first_seq[slowest] % frames_per_loop, return_counts=True)
        order = np.argsort(-counts, kind="stable")[:8]
        result["slowest_recorded_frames"] = {int(index[i]): int(counts[i]) for i in order}
        per_frame = np.bincount(first_seq % frames_per_loop, weights=ms[:, 5],
                                minlength=frames_per_loop)
        seen = np.bincount(first_seq % frames_per_loop, minlength=frames_per_loop)
        segmentation = per_frame / np.maximum(seen, 1)
        result["segmentation_ms_by_recorded_frame"] = {
            "min": round(float(segmentation.min()), 1),
            "median": round(float(np.median(segmentation)), 1),
            "max": round(float(segmentation.max()), 1),
            "slowest_frames": [int(i) for i in np.argsort(-segmentation)[:5]]}
    return result
