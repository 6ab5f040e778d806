"""Real-time scheduling of the frame path's threads (service.realtime_priority)."""

from __future__ import annotations

import logging
import os

from edge.service import realtime


def test_a_priority_puts_the_calling_thread_at_sched_fifo() -> None:
    calls = []
    assert realtime.enter_realtime(10, lambda *args: calls.append(args))
    (pid, policy, param), = calls
    assert (pid, policy, param.sched_priority) == (0, os.SCHED_FIFO, 10)


def test_priority_zero_leaves_the_scheduler_alone() -> None:
    calls = []
    assert not realtime.enter_realtime(0, lambda *args: calls.append(args))
    assert calls == []


def test_a_refusal_is_one_warning_and_normal_scheduling(caplog, monkeypatch) -> None:
    monkeypatch.setattr(realtime, "_refusal_told", type(realtime._refusal_told)())

    def refuse(*_args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    with caplog.at_level(logging.WARNING, logger="edge.service.realtime"):
        assert not realtime.enter_realtime(10, refuse)
        assert not realtime.enter_realtime(10, refuse)
    assert caplog.text.count("realtime_priority 10 refused") == 1
