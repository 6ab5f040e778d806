"""BOOM_TOOL: the controller's tool tip on the wire, E2E-protected like every message."""

from __future__ import annotations

import pytest
from cantools.database import EncodeError

from edge.boomlink import codec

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
