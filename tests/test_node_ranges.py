"""The per-voxel loops spread over threads (edge.perception.node_ranges)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from edge.config import load_config
from edge.model import FusedCloud, Segmentation
from edge.perception.geometric import GeometricSegmenter
from edge.perception.node_ranges import MIN_PARALLEL_NODES, NodeRanges


def test_every_node_is_worked_on_once_across_the_threads() -> None:
    seen = np.zeros(10_000, dtype=np.int64)
    threads: set[str] = set()
    parts: list[int] = []
    lock = threading.Lock()

    def work(part: int, first: int, last: int) -> None:
        with lock:
            seen[first:last] += 1
            threads.add(threading.current_thread().name)
            parts.append(part)

    ranges = NodeRanges(3)
    for _ in range(20):
        ranges.run(work, len(seen))
    assert (seen == 20).all()
    assert threading.current_thread().name in threads
    # each range has its own index, for its slot in the caller's buffers
    assert sorted(parts) == sorted(list(range(ranges.parts(len(seen)))) * 20)


def test_a_small_loop_stays_in_the_callers_thread() -> None:
    calls: list[tuple[int, int, str]] = []
    NodeRanges(2).run(lambda part, first, last: calls.append(
        (first, last, threading.current_thread().name)), MIN_PARALLEL_NODES - 1)
    assert calls == [(0, MIN_PARALLEL_NODES - 1, threading.current_thread().name)]


def test_an_error_in_any_range_reaches_the_caller() -> None:
    def work(part: int, first: int, last: int) -> None:
        if first > 0:
            raise ValueError(f"range at {first}")

    with pytest.raises(ValueError, match="range at"):
        NodeRanges(2).run(work, 4 * MIN_PARALLEL_NODES)


def test_the_caller_does_not_wait_for_a_busy_helper() -> None:
    ranges = NodeRanges(2)
    helper_in, release = threading.Event(), threading.Event()

    def held(part: int, first: int, last: int) -> None:
        if threading.current_thread().name.startswith("node-ranges"):
            helper_in.set()
            release.wait(10)
        else:  # the caller: until the helper holds a range of its own
            helper_in.wait(10)

    blocked = threading.Thread(target=ranges.run, args=(held, 4 * MIN_PARALLEL_NODES))
    blocked.start()
    try:
        assert helper_in.wait(10)
        done = np.zeros(4 * MIN_PARALLEL_NODES, dtype=bool)
        finished = threading.Event()

        def mine() -> None:
            ranges.run(lambda part, first, last: done.__setitem__(slice(first, last), True),
                       len(done))
            finished.set()

        threading.Thread(target=mine, daemon=True).start()
        assert finished.wait(10)  # every range by its caller, the helper still held
        assert done.all() and not release.is_set()
    finally:
        release.set()
        blocked.join(10)


def _bumpy_cloud(seed: int, side_m: float, count: int) -> FusedCloud:
    """A bumpy square surface `side_m` across: several thousand occupied voxels."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-side_m / 2, side_m / 2, size=(count, 2))
    z = 0.25 + 0.1 * np.sin(6 * xy[:, 0]) * np.cos(5 * xy[:, 1])
    return FusedCloud(0, 0.0, np.column_stack([xy, z + rng.normal(0, 0.002, len(z))]))


def _segmenter(threads: int) -> GeometricSegmenter:
    config = load_config()
    geometric = config.pipeline.geometric.model_copy(update={"threads": threads})
    return GeometricSegmenter(config.model_copy(update={"pipeline": config.pipeline.model_copy(
        update={"geometric": geometric})}))


def _same(one: Segmentation, two: Segmentation) -> bool:
    return (np.array_equal(one.labels, two.labels)
            and np.array_equal(one.normals, two.normals, equal_nan=True))


def test_two_threads_segment_a_cloud_exactly_as_one() -> None:
    cloud = _bumpy_cloud(3, 1.2, 40_000)
    one, two = (_segmenter(threads).segment(cloud) for threads in (1, 2))
    assert len(one.rocks) > 0
    assert _same(one, two)


def test_a_smaller_cloud_reuses_the_buffers_and_sees_nothing_of_the_larger() -> None:
    large, small = _bumpy_cloud(3, 1.2, 40_000), _bumpy_cloud(4, 0.8, 20_000)
    segmenter = _segmenter(2)
    segmenter.segment(large)
    grown = segmenter.workspace.capacity()
    again = segmenter.segment(small)
    assert segmenter.workspace.capacity() == grown  # nothing allocated anew
    assert len(again.rocks) > 0
    assert _same(again, _segmenter(2).segment(small))  # as a fresh segmenter's
