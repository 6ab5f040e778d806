"""One compiled loop over the voxels, spread over the processors: the caller's thread and
helper threads each take the next range of nodes until none is left.

The geometric segmenter's per-voxel loops (`geometric_kernels.voxel_normals`,
`neighbour_pairs`) give each node a result that depends on the inputs only, and they
release the interpreter lock, so disjoint node ranges run at once on two cores with the
result of one loop, bit for bit. On the service's frame path this is what the image
normals had before the frame sets' normals moved onto the voxel grid: that work ran
in the two sensors' acquisition threads side by side, the voxel normals run in the one
perception stage (docs/operations.md has the figures).

The ranges are taken first come, first served, so a helper that is slow to wake (its
core busy with a thread of higher priority) costs at most the one range it took; the
caller never waits for a range nobody started. A helper works at its caller's
scheduling policy and priority (SCHED_FIFO on the service's frame path), adopted per
call, so that it neither lags the caller nor outranks it.

A range's work allocates nothing: it gets its index among the call's ranges (`parts`
says how many there will be) and writes into the caller's buffers, its scratch
included. When a helper thread's loops took their buffers from the C heap, sized by
each cloud, its allocations interleaved with the caller's and the resident set's
high-water mark rose in steps for thousands of calls (20 MiB over 22,000 segmentations
where one thread stayed flat; benchmarks/results/ has the traces).
"""

from __future__ import annotations

import functools
import itertools
import os
import threading
from collections.abc import Callable
from queue import SimpleQueue

#: ranges per thread taking part: a late helper costs at most one of them
RANGES_PER_THREAD = 2
#: below this many nodes a loop runs in the caller's thread alone (waking a helper costs
#: more than it saves)
MIN_PARALLEL_NODES = 2000

#: `work(part, first, last)`: range `part` of the call, nodes [first, last)
Work = Callable[[int, int, int], None]


class NodeRanges:
    """`run(work, count)`: `work(part, first, last)` over [0, count) in `parts(count)`
    ranges, on the calling thread and `threads - 1` helper threads (started on first
    use, daemons)."""

    def __init__(self, threads: int) -> None:
        self.threads = max(int(threads), 1)
        self._queue: SimpleQueue[_Job | None] = SimpleQueue()
        self._helpers: list[threading.Thread] = []
        self._start_lock = threading.Lock()

    def parts(self, count: int) -> int:
        """How many ranges `run` cuts [0, count) into (range indices 0 .. parts - 1)."""
        if self.threads == 1 or count < MIN_PARALLEL_NODES:
            return 1
        return self.threads * RANGES_PER_THREAD

    def run(self, work: Work, count: int) -> None:
        """Call `work` on ranges covering [0, count) once each; returns when all are done.
        An exception in any range is raised here (the first one)."""
        parts = self.parts(count)
        if parts == 1:
            work(0, 0, count)
            return
        self._start_helpers()
        bounds = [count * part // parts for part in range(parts + 1)]
        job = _Job(work, bounds, _scheduling())
        for _ in self._helpers:
            self._queue.put(job)
        job.take_ranges()
        job.wait()

    def _start_helpers(self) -> None:
        with self._start_lock:
            while len(self._helpers) < self.threads - 1:
                helper = threading.Thread(target=self._serve, daemon=True,
                                          name=f"node-ranges-{len(self._helpers) + 1}")
                helper.start()
                self._helpers.append(helper)

    def _serve(self) -> None:
        current = _scheduling()
        while True:
            job = self._queue.get()
            if job is None:
                return
            if job.scheduling != current:
                current = _adopt(job.scheduling, current)
            job.take_ranges()


@functools.cache
def shared(threads: int) -> NodeRanges:
    """The process's `NodeRanges` of `threads` threads: every segmenter of a process shares
    its helpers (a test or a benchmark makes many segmenters)."""
    return NodeRanges(threads)


class _Job:
    """One `run`: its ranges, taken by index (`itertools.count` is atomic under the
    interpreter lock), and how many are done."""

    def __init__(self, work: Work, bounds: list[int],
                 scheduling: tuple[int, int]) -> None:
        self.work = work
        self.bounds = bounds
        self.scheduling = scheduling
        self._next = itertools.count()
        self._done = 0
        self._error: BaseException | None = None
        self._finished = threading.Condition()

    def take_ranges(self) -> None:
        parts = len(self.bounds) - 1
        while (part := next(self._next)) < parts:
            try:
                self.work(part, self.bounds[part], self.bounds[part + 1])
            except BaseException as exc:  # noqa: BLE001 - handed to the caller in `wait`
                with self._finished:
                    self._error = self._error or exc
            with self._finished:
                self._done += 1
                if self._done == parts:
                    self._finished.notify_all()

    def wait(self) -> None:
        parts = len(self.bounds) - 1
        with self._finished:
            while self._done < parts:
                self._finished.wait()
        if self._error is not None:
            raise self._error


def _scheduling() -> tuple[int, int]:
    """(policy, priority) of the calling thread."""
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def _adopt(scheduling: tuple[int, int], current: tuple[int, int]) -> tuple[int, int]:
    """Put the calling thread at `scheduling`; what it is at afterwards."""
    policy, priority = scheduling
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except OSError:
        return current  # the caller's policy is its own grant; the helper runs on as it is
    return scheduling
