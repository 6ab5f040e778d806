"""BOOM_TOOL: the controller's tool tip on the wire, E2E-protected like every message, trusted
only after consecutive valid frames, sent by the simulated controller in tool mode."""

from __future__ import annotations

import can
import numpy as np
import pytest
from boomlink_support import listener, make_config, wait_for
from cantools.database import EncodeError

from edge.boomlink import SimBoomController, codec
from edge.boomlink.controller_sim import true_boom_pose
from edge.boomlink.tool_receiver import ToolReceiver

TOOL_ID = codec.frame_id(codec.TOOL, 0x81)


def test_boom_tool_is_a_controller_message_with_ps_0x21_and_its_own_data_id():
    assert TOOL_ID == 0x18FF2181 and codec.data_id(TOOL_ID) == 0x21
    assert codec.message(codec.TOOL).senders == ["BOOM"]
    assert codec.cycle_time_s(codec.TOOL) == pytest.approx(0.1)


@pytest.mark.parametrize("position", [(32.767, -32.768, 0.0), (1.2344, -0.0004, 5.5)])
def test_tool_sample_round_trips_in_whole_millimetres(position):
    payload = codec.encode_boom_tool(codec.ToolSample(15, position), counter=9)
    counter, sample = codec.decode_boom_tool(TOOL_ID, payload)
    assert counter == 9 and sample.sample_id == 15
    assert sample.position_m == pytest.approx(position, abs=0.0005)


def test_a_tool_position_beyond_the_wire_is_refused_not_wrapped():
    with pytest.raises(EncodeError):
        codec.encode_boom_tool(codec.ToolSample(1, (32.768, 0.0, 0.0)), counter=0)


def test_a_tool_frame_with_a_bad_crc_or_another_messages_data_id_is_rejected():
    payload = bytearray(codec.encode_boom_tool(codec.ToolSample(2, (1.0, 2.0, 3.0)), 0))
    payload[3] ^= 0x01
    with pytest.raises(codec.RejectedFrame) as caught:
        codec.decode_boom_tool(TOOL_ID, bytes(payload))
    assert caught.value.reason == "crc"
    status = codec.encode_boom_status(codec.BoomStatus(codec.BoomState.PARKED, False, 0, None),
                                      0)
    with pytest.raises(codec.RejectedFrame) as caught:
        codec.decode_boom_tool(TOOL_ID, status)
    assert caught.value.reason == "data_id"


def _tool_frame(sample_id: int, position: tuple[float, float, float], counter: int,
                source: int = 0x81) -> can.Message:
    payload = codec.encode_boom_tool(codec.ToolSample(sample_id, position), counter)
    return can.Message(arbitration_id=codec.frame_id(codec.TOOL, source), data=payload,
                       is_extended_id=True)


def _receiver() -> ToolReceiver:
    return ToolReceiver(make_config().can, started_s=0.0)


def test_a_tool_sample_is_trusted_only_after_consecutive_in_sequence_frames():
    receiver = _receiver()
    TRUST_FRAMES = make_config().can.trust_after_frames  # noqa: N806
    results = [receiver.handle(_tool_frame(1, (1.0, 2.0, 3.0), counter), 0.1 * counter, 0.0)
               for counter in range(TRUST_FRAMES)]
    assert results[:-1] == [None] * (TRUST_FRAMES - 1)
    assert results[-1] == codec.ToolSample(1, (1.0, 2.0, 3.0))
    # a new sample is not taken from its first frame
    assert receiver.handle(_tool_frame(2, (4.0, 5.0, 6.0), 3), 0.3, 0.0).sample_id == 1


def test_a_rejected_or_jumping_frame_restarts_the_trust_of_a_new_sample():
    receiver = _receiver()
    for counter in range(3):
        receiver.handle(_tool_frame(1, (1.0, 2.0, 3.0), counter), 0.1 * counter, 0.0)
    bad = _tool_frame(2, (4.0, 5.0, 6.0), 3)
    bad.data[0] ^= 0xFF
    frames = [_tool_frame(2, (4.0, 5.0, 6.0), 3), bad, _tool_frame(2, (4.0, 5.0, 6.0), 4),
              _tool_frame(2, (4.0, 5.0, 6.0), 9),  # jump: lost frames
              _tool_frame(2, (4.0, 5.0, 6.0), 10), _tool_frame(2, (4.0, 5.0, 6.0), 11)]
    ids = [receiver.handle(frame, 0.4 + 0.1 * i, 0.0).sample_id for i, frame in enumerate(frames)]
    assert ids == [1, 1, 1, 1, 1, 1]
    assert receiver.rejects["crc"] == 1 and receiver.rejects["jump"] == 1
    assert receiver.handle(_tool_frame(2, (4.0, 5.0, 6.0), 12), 1.0, 0.0).sample_id == 2


def test_silence_drops_the_trusted_sample_until_it_is_earned_again():
    receiver = _receiver()
    for counter in range(3):
        receiver.handle(_tool_frame(1, (1.0, 2.0, 3.0), counter), 0.1 * counter, 0.0)
    assert receiver.sample(0.3) is not None
    receiver.check_timeout(1.0)
    assert receiver.sample(1.0) is None and receiver.timeouts == 1
    assert receiver.handle(_tool_frame(1, (1.0, 2.0, 3.0), 3), 1.1, 0.0) is None


def test_other_traffic_and_other_sources_do_not_count_as_tool_samples():
    receiver = _receiver()
    status = codec.encode_boom_status(codec.BoomStatus(codec.BoomState.PARKED, False, 0, None),
                                      0)
    other = can.Message(arbitration_id=codec.frame_id(codec.BOOM, 0x81), data=status,
                        is_extended_id=True)
    for counter in range(3):
        assert receiver.handle(other, 0.1 * counter, 0.0) is None
        assert receiver.handle(_tool_frame(1, (1.0, 2.0, 3.0), counter, source=0x42),
                               0.1 * counter, 0.0) is None
    assert receiver.rejects["source"] == 3 and receiver.frames_received == 0


def test_the_simulated_controller_sends_boom_tool_only_in_tool_calibration_mode():
    config = make_config()
    bus = listener(config)
    quiet = SimBoomController(config, lambda point: None)
    touched = SimBoomController(config, lambda point: None, tool_calibration=True)
    try:
        quiet.start()
        touched.start()
        sample = touched.touch(np.array([0.5, -0.5, 0.0]))
        assert sample.sample_id == 1
        seen: list[codec.ToolSample] = []

        def heard() -> bool:
            msg = bus.recv(timeout=0.05)
            if msg is not None and (msg.arbitration_id >> 8) & 0xFF == 0x21:
                seen.append(codec.decode_boom_tool(msg.arbitration_id, bytes(msg.data))[1])
            return any(s.sample_id == 1 for s in seen)

        assert wait_for(heard)
        world_to_boom = true_boom_pose(config)  # identity: no pose configured
        assert np.allclose(world_to_boom, np.eye(4))
        assert seen[-1].position_m == pytest.approx((0.5, -0.5, 0.0), abs=0.01)
    finally:
        quiet.stop()
        touched.stop()
        bus.shutdown()


@pytest.mark.parametrize("fault", ["frozen", "stepping", "future"])
def test_a_frozen_stepping_or_future_stamped_tool_stream_never_yields_a_sample(fault):
    receiver = _receiver()
    for step in range(30):
        counter = {"frozen": 0, "stepping": 2 * step, "future": step}[fault]
        frame = _tool_frame(1, (1.0, 2.0, 3.0), counter)
        frame.timestamp = 1000.0 + (3600.0 if fault == "future" else 0.0)
        assert receiver.handle(frame, 0.1 * step, 1000.0) is None
    reason = {"frozen": "repeat", "stepping": "jump", "future": "future"}[fault]
    assert receiver.rejects[reason] >= 29
