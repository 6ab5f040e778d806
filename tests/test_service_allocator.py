"""The allocator settings that keep a frame set's freed memory for the next one, and the
heap reserve faulted in for the heaviest piles."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from service_support import PATIENT_S, running, service_config

import edge.service.app as app_module
from edge.service.allocator import (
    M_MMAP_THRESHOLD,
    M_TRIM_THRESHOLD,
    MIB,
    RESERVE_BLOCK,
    keep_freed_memory,
    reserve_heap,
)

ROOT = Path(__file__).resolve().parent.parent


def test_both_thresholds_set_when_the_environment_sets_neither() -> None:
    calls: list[tuple[int, int]] = []
    done = keep_freed_memory(lambda parameter, value: calls.append((parameter, value)) or 1,
                             environ={})
    assert calls == [(M_MMAP_THRESHOLD, 32 * MIB), (M_TRIM_THRESHOLD, 256 * MIB)]
    assert done == ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"]


def test_a_threshold_the_environment_sets_is_left_alone() -> None:
    calls: list[tuple[int, int]] = []
    done = keep_freed_memory(lambda parameter, value: calls.append((parameter, value)) or 1,
                             environ={"MALLOC_TRIM_THRESHOLD_": "0"})
    assert calls == [(M_MMAP_THRESHOLD, 32 * MIB)]
    assert done == ["MALLOC_MMAP_THRESHOLD_"]


def test_a_refused_setting_is_a_warning_not_a_failure(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="edge.service.allocator"):
        done = keep_freed_memory(lambda parameter, value: 0, environ={})
    assert done == []
    assert "MALLOC_MMAP_THRESHOLD_" in caplog.text and "MALLOC_TRIM_THRESHOLD_" in caplog.text


def test_glibc_takes_both_settings_in_this_process() -> None:
    # the real mallopt: values glibc accepts (a ceiling it refused would log a warning)
    assert keep_freed_memory(environ={}) == ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"]


class RecordedCalls:
    """`HeapCalls` that hand out addresses and record what was done with them."""

    def __init__(self, fail_after: int | None = None) -> None:
        self.log: list[tuple[str, int]] = []
        self._next = 0x1000
        self._fail_after = fail_after

    def malloc(self, size: int) -> int | None:
        taken = sum(call == "malloc" for call, _ in self.log)
        if self._fail_after is not None and taken >= self._fail_after:
            return None
        self._next += size
        self.log.append(("malloc", self._next))
        return self._next

    def touch(self, address: int, size: int) -> None:
        assert size == RESERVE_BLOCK
        self.log.append(("touch", address))

    def free(self, address: int) -> None:
        self.log.append(("free", address))


def test_the_reserve_writes_every_block_it_takes_then_frees_them_newest_first() -> None:
    calls = RecordedCalls()
    assert reserve_heap(3 * RESERVE_BLOCK / MIB, calls, environ={}) == 3 * RESERVE_BLOCK
    taken = [address for call, address in calls.log if call == "malloc"]
    assert len(taken) == 3
    # each block faulted in as soon as it is taken; freed newest first, so that blocks
    # cut from the heap's top join its free chunk again one after another
    assert calls.log[:6] == [entry for address in taken
                             for entry in (("malloc", address), ("touch", address))]
    assert calls.log[6:] == [("free", address) for address in reversed(taken)]


def test_a_malloc_that_fails_ends_the_reserve_with_what_it_took_freed() -> None:
    calls = RecordedCalls(fail_after=2)
    assert reserve_heap(5 * RESERVE_BLOCK / MIB, calls, environ={}) == 2 * RESERVE_BLOCK
    assert [call for call, _ in calls.log].count("free") == 2


def test_no_reserve_where_the_environment_maps_its_blocks_outside_the_heap(caplog) -> None:
    calls = RecordedCalls()
    with caplog.at_level(logging.WARNING, logger="edge.service.allocator"):
        reserved = reserve_heap(64, calls, environ={"MALLOC_MMAP_THRESHOLD_": "131072"})
    assert reserved == 0 and calls.log == []
    assert "MALLOC_MMAP_THRESHOLD_=131072" in caplog.text
    assert reserve_heap(0, calls, environ={}) == 0 and calls.log == []


def test_glibc_serves_a_later_block_from_the_reserve_without_growing_the_heap() -> None:
    # a fresh interpreter with one arena, the service's thresholds: the heap grows by the
    # reserve, then a 24 MiB array (under the mmap threshold) is cut from it
    script = """
import sys
import numpy as np
from edge.service.allocator import MIB, glibc_mallinfo2, keep_freed_memory, reserve_heap
mallinfo2 = glibc_mallinfo2()
if mallinfo2 is None:
    sys.exit(3)
keep_freed_memory(environ={})
before = mallinfo2().arena
reserved = reserve_heap(64, environ={})
reserved_at = mallinfo2().arena
block = np.ones(24 * MIB // 8)
print(reserved // MIB, (reserved_at - before) // MIB, (mallinfo2().arena - reserved_at) // MIB)
"""
    env = {key: value for key, value in os.environ.items() if not key.startswith("MALLOC_")}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env={**env, "MALLOC_ARENA_MAX": "1"}, cwd=ROOT)
    if done.returncode == 3:
        pytest.skip("glibc without mallinfo2")
    assert done.returncode == 0, done.stderr
    reserved, grown_by_reserve, grown_after = (int(v) for v in done.stdout.split())
    assert reserved == 64
    assert grown_by_reserve >= 56  # some of it may come from free chunks already there
    assert grown_after == 0


def test_the_service_makes_its_reserve_once_after_the_configured_delay(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[tuple[float, float]] = []
    done = threading.Event()

    def record(mib: float) -> int:
        made.append((time.monotonic(), mib))
        done.set()
        return int(mib * MIB)

    monkeypatch.setattr(app_module, "reserve_heap", record)
    config = service_config(tmp_path, "[service]\nheap_reserve_mb = 8.0\n"
                                      "heap_reserve_after_s = 0.5\n")
    with running(config) as (app, _):
        assert done.wait(PATIENT_S), "no heap reserve made"
        time.sleep(0.5)
        assert [mib for _, mib in made] == [8.0]
        # counted from the sensors' start: never before the delay
        assert made[0][0] - app.context.start_monotonic_s >= 0.5
