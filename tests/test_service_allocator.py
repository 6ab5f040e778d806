"""The allocator settings that keep a frame set's freed memory for the next one."""

from __future__ import annotations

import logging

from edge.service.allocator import M_MMAP_THRESHOLD, M_TRIM_THRESHOLD, MIB, keep_freed_memory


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
