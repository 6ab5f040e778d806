"""BusKeeper on fake time: exponential back-off, reopening, link fault after fault_after_s,
receive errors; over python-can's virtual bus with scripted failures."""

from __future__ import annotations

import errno

import can
import pytest
from boomlink_support import FakeClock, make_config

from edge.boomlink.bus import RX_POLL_S, BusKeeper, classify_can_error


class ScriptedBus(can.BusABC):
    """A virtual bus whose sends or receives raise `failure` while it is set."""

    def __init__(self, channel: str) -> None:
        self._inner = can.Bus(interface="virtual", channel=channel)
        self.send_failure: Exception | None = None
        self.recv_failure: Exception | None = None
        self.sent = 0
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.send_failure is not None:
            raise self.send_failure
        self._inner.send(msg, timeout)
        self.sent += 1

    def _recv_internal(self, timeout: float | None):
        if self.recv_failure is not None:
            raise self.recv_failure
        return self._inner.recv(0), False

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


QUEUE_FULL = can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
LOST = can.CanOperationError("No such device", errno.ENODEV)


@pytest.fixture
def rig():
    config = make_config({"retry_initial_s": 0.01, "retry_max_s": 0.04, "reopen_after": 4,
                          "fault_after_s": 0.5})
    clock = FakeClock()
    opened: list[ScriptedBus] = []

    def factory() -> ScriptedBus:
        opened.append(ScriptedBus(config.can.channel))
        return opened[-1]

    keeper = BusKeeper(config.can, factory, clock)
    keeper.open()
    yield keeper, clock, opened
    keeper.close()
    for bus in opened:
        bus.shutdown()


def _msg() -> can.Message:
    return can.Message(arbitration_id=0x18FF1080, data=bytes(8), is_extended_id=True)


def test_failed_sends_back_off_doubling_up_to_retry_max_s(rig):
    keeper, clock, opened = rig
    opened[0].send_failure = QUEUE_FULL
    tried_at = []
    for _ in range(200):  # 1 s in 5-ms steps
        before = keeper.errors()["queue_full"]
        keeper.send(_msg())
        if keeper.errors()["queue_full"] > before:
            tried_at.append(round(clock.monotonic() - 1000.0, 3))
        clock.advance(0.005)
    gaps = [round(b - a, 3) for a, b in zip(tried_at, tried_at[1:], strict=False)]
    assert gaps[:4] == [0.01, 0.02, 0.04, 0.04]
    assert set(gaps[3:]) == {0.04}
    assert keeper.frames_skipped() == 200 - len(tried_at)


def test_link_fault_rises_exactly_fault_after_s_into_the_errors_and_clears_on_a_send(rig):
    keeper, clock, opened = rig
    opened[0].send_failure = QUEUE_FULL
    assert not keeper.send(_msg())
    clock.advance(0.499)
    keeper.send(_msg())
    assert not keeper.link_fault()
    clock.advance(0.001)
    assert keeper.link_fault()
    opened[0].send_failure = None
    clock.advance(0.04)
    assert keeper.send(_msg())
    assert not keeper.link_fault()


def test_a_bus_failing_reopen_after_sends_in_a_row_is_reopened_after_its_backoff(rig):
    keeper, clock, opened = rig
    opened[0].send_failure = QUEUE_FULL
    for _ in range(3):
        keeper.send(_msg())
        clock.advance(0.04)
        keeper.maintain()
    assert len(opened) == 1
    keeper.send(_msg())  # the fourth in a row
    keeper.maintain()
    assert len(opened) == 1  # still backing off
    clock.advance(0.04)
    keeper.maintain()
    assert len(opened) == 2
    assert keeper.send(_msg()) and opened[1].sent == 1


def test_a_lost_interface_is_reopened_after_one_failure(rig):
    keeper, clock, opened = rig
    opened[0].send_failure = LOST
    keeper.send(_msg())
    assert keeper.errors()["interface_lost"] == 1
    clock.advance(0.01)
    keeper.maintain()
    assert len(opened) == 2


def test_a_bus_that_cannot_be_opened_counts_open_errors_and_is_retried_by_maintain():
    config = make_config({"retry_initial_s": 0.01, "retry_max_s": 0.04, "fault_after_s": 0.1})
    clock = FakeClock()
    attempts = []

    def factory() -> can.BusABC:
        attempts.append(clock.monotonic())
        if len(attempts) < 3:
            raise can.CanInterfaceNotImplementedError("interface not found")
        return can.Bus(interface="virtual", channel=config.can.channel)

    keeper = BusKeeper(config.can, factory, clock)
    keeper.open()
    try:
        assert not keeper.send(_msg())
        keeper.maintain()
        assert len(attempts) == 1  # backing off
        clock.advance(0.01)
        keeper.maintain()
        clock.advance(0.02)
        keeper.maintain()
        assert [round(t - 1000.0, 3) for t in attempts] == [0.0, 0.01, 0.03]
        assert keeper.errors()["open"] == 2
        assert keeper.send(_msg())
    finally:
        keeper.close()


def test_receive_errors_pause_doubling_mark_the_bus_for_reopening_and_reset_on_a_poll(rig):
    keeper, clock, opened = rig
    opened[0].recv_failure = can.CanOperationError("receive failed")
    pauses = [keeper.poll() for _ in range(4)]
    assert [p.pause_s for p in pauses] == [0.01, 0.02, 0.04, 0.04]
    assert not any(p.listened for p in pauses)
    assert keeper.errors()["receive"] == 4
    clock.advance(0.5)
    assert keeper.link_fault()
    keeper.maintain()
    assert len(opened) == 2
    poll = keeper.poll()
    assert poll.listened and poll.pause_s == 0 and poll.msg is None
    assert not keeper.link_fault()


def test_a_closed_bus_is_polled_with_a_pause_and_sends_are_skipped(rig):
    keeper, _, _ = rig
    keeper.close()
    poll = keeper.poll()
    assert (poll.msg, poll.pause_s, poll.listened) == (None, RX_POLL_S, True)
    assert not keeper.send(_msg())
    assert keeper.frames_skipped() == 1


@pytest.mark.parametrize("exc,kind", [
    (QUEUE_FULL, "queue_full"),
    (can.CanOperationError("Network is down", errno.ENETDOWN), "interface_down"),
    (LOST, "interface_lost"),
    (can.CanOperationError("Cannot operate on a closed bus"), "interface_lost"),
    (OSError(errno.EIO, "I/O error"), "send"),
])
def test_send_errors_are_classified_by_errno(exc, kind):
    assert classify_can_error(exc) == kind
