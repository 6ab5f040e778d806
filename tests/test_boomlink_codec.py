"""The wire format: every message round-trips at its range limits, out-of-range is refused,
E2E profile 2 failures are told apart, and the receiver survives any frame."""

from __future__ import annotations

import can
import pytest
from boomlink_support import boom_frame, make_config
from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc
from cantools.database import EncodeError
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.boomlink import BoomLink, codec
from edge.model import ServiceState

STATUS_ID = codec.frame_id(codec.STATUS, 0x80)
TARGET_ID = codec.frame_id(codec.TARGET, 0x80)
BOOM_ID = codec.frame_id(codec.BOOM, 0x81)


def test_frame_ids_are_j1939_proprietary_b_priority_6_with_the_source_address():
    for name, ps in ((codec.STATUS, 0x10), (codec.TARGET, 0x11), (codec.BOOM, 0x20)):
        ident = codec.frame_id(name, 0x42)
        assert ident >> 26 == 6
        assert (ident >> 16) & 0xFF == 0xFF
        assert (ident >> 8) & 0xFF == ps == codec.data_id(ident)
        assert ident & 0xFF == 0x42
        assert codec.message(name).is_extended_frame


def test_dbc_default_source_addresses_are_0x80_for_edge_and_0x81_for_the_boom():
    assert codec.message(codec.STATUS).frame_id & 0xFF == 0x80
    assert codec.message(codec.TARGET).frame_id & 0xFF == 0x80
    assert codec.message(codec.BOOM).frame_id & 0xFF == 0x81


@pytest.mark.parametrize("state", list(ServiceState))
@pytest.mark.parametrize("plan_id,count,flags", [(0, 0, ()), (4095, 16, (True, False, True, True))])
def test_status_round_trips_at_its_limits(state, plan_id, count, flags):
    status = codec.EdgeStatus(state, flags, True, plan_id, count, True)
    payload = codec.encode_status(status, counter=15)
    counter, decoded = codec.decode_status(STATUS_ID, payload)
    assert counter == 15
    assert decoded == status


@pytest.mark.parametrize("limit", [
    dict(point_m=(-32.768, -32.768, -32.768), normal=(-1.0, -1.0, -1.0), difficulty=0.0,
         plan_id=1, index=0, count=1, boom_frame=False, stayed=False),
    dict(point_m=(32.767, 32.767, 32.767), normal=(1.0, 1.0, 1.0), difficulty=655.35,
         plan_id=4095, index=15, count=16, boom_frame=True, stayed=True),
])
def test_target_pages_round_trip_at_their_limits(limit):
    record = codec.TargetRecord(**limit)
    merged: dict[str, float] = {}
    for counter, page in enumerate(codec.target_pages(record)):
        payload = codec.encode_target_page(record, page, counter)
        got_counter, got_page, values = codec.decode_target_page(TARGET_ID, payload)
        assert (got_counter, got_page) == (counter, page)
        assert values["PlanId"] == record.plan_id and values["Index"] == record.index
        merged.update(values)
    assert merged["Count"] == record.count
    assert merged["TargetFrame"] == int(record.boom_frame)
    assert merged["Stayed"] == int(record.stayed)
    assert merged["Difficulty"] == pytest.approx(record.difficulty)
    assert (merged["X"], merged["Y"], merged["Z"]) == pytest.approx(record.point_m)
    assert (merged["Nx"], merged["Ny"], merged["Nz"]) == pytest.approx(record.normal)


def test_an_empty_plan_is_one_header_page_with_count_zero():
    record = codec.TargetRecord(7, 0, 0, False, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert codec.target_pages(record) == (0,)
    _, page, values = codec.decode_target_page(TARGET_ID, codec.encode_target_page(record, 0, 0))
    assert page == 0 and values["Count"] == 0 and values["PlanId"] == 7


@pytest.mark.parametrize("state", list(codec.BoomState))
@pytest.mark.parametrize("plan_id,index", [(0, None), (4095, 15), (1, 0)])
def test_boom_status_round_trips_at_its_limits(state, plan_id, index):
    status = codec.BoomStatus(state, True, plan_id, index)
    counter, decoded = codec.decode_boom_status(BOOM_ID, codec.encode_boom_status(status, 9))
    assert counter == 9
    assert decoded == status


@pytest.mark.parametrize("field,value", [
    ("point_m", (32.768, 0.0, 0.0)), ("point_m", (0.0, -32.769, 0.0)),
    ("normal", (0.0, 0.0, 1.0001)), ("difficulty", -0.01), ("difficulty", 655.36),
    ("plan_id", 0), ("plan_id", 4096), ("index", 16), ("count", 17),
])
def test_out_of_range_target_values_are_refused_not_wrapped(field, value):
    good = dict(plan_id=1, index=0, count=1, boom_frame=False, difficulty=1.0,
                point_m=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))
    record = codec.TargetRecord(**{**good, field: value})
    with pytest.raises(EncodeError):
        for page in codec.TARGET_PAGES:
            codec.encode_target_page(record, page, 0)


@pytest.mark.parametrize("status", [
    codec.EdgeStatus(ServiceState.OK, (), False, 4096, 0, False),
    codec.EdgeStatus(ServiceState.OK, (), False, 1, 17, False),
])
def test_out_of_range_status_values_are_refused(status):
    with pytest.raises(EncodeError):
        codec.encode_status(status, 0)


def test_out_of_range_boom_status_index_is_refused():
    with pytest.raises(EncodeError):
        codec.encode_boom_status(codec.BoomStatus(codec.BoomState.PARKED, False, 1, 16), 0)


def _valid_boom_payload(counter: int = 3) -> bytes:
    return codec.encode_boom_status(codec.BoomStatus(codec.BoomState.PARKED, False, 0, None),
                                    counter)


def test_crc_is_autosar_profile_2_over_bytes_1_to_7_and_the_data_id():
    payload = _valid_boom_payload()
    assert payload[0] == compute_profile2_crc(payload, 0x20)
    assert payload[1] & 0x0F == 3


def test_bad_crc_is_rejected_as_crc():
    payload = bytearray(_valid_boom_payload())
    payload[5] ^= 0x01
    with pytest.raises(codec.RejectedFrame) as info:
        codec.decode_boom_status(BOOM_ID, bytes(payload))
    assert info.value.reason == "crc"


def test_a_frame_protected_with_another_messages_data_id_is_rejected_as_data_id():
    status = codec.encode_status(codec.EdgeStatus(ServiceState.OK, (), False, 0, 0, False), 1)
    with pytest.raises(codec.RejectedFrame) as info:
        codec.decode_boom_status(BOOM_ID, status)
    assert info.value.reason == "data_id"


def test_short_frame_is_rejected_as_length():
    with pytest.raises(codec.RejectedFrame) as info:
        codec.decode_boom_status(BOOM_ID, _valid_boom_payload()[:7])
    assert info.value.reason == "length"


def test_value_outside_the_dbc_range_with_a_valid_crc_is_rejected_as_range():
    payload = bytearray(_valid_boom_payload())
    payload[1] = (payload[1] & 0x0F) | (7 << 4)  # State 7 does not exist
    payload[0] = compute_profile2_crc(bytes(payload), 0x20)
    with pytest.raises(codec.RejectedFrame) as info:
        codec.decode_boom_status(BOOM_ID, bytes(payload))
    assert info.value.reason == "range"


def test_unknown_target_page_with_a_valid_crc_is_rejected_as_decode():
    payload = bytearray(8)
    payload[1] = 0x91  # page 9, counter 1
    payload[0] = compute_profile2_crc(bytes(payload), 0x11)
    with pytest.raises(codec.RejectedFrame) as info:
        codec.decode_target_page(TARGET_ID, bytes(payload))
    assert info.value.reason == "decode"


def test_alive_counter_check_accepts_steps_and_wraps_rejects_repeats_and_jumps():
    check = codec.AliveCounterCheck()
    assert [check.check(c) for c in (14, 15, 0, 1)] == [None, None, None, None]
    assert check.check(1) == "repeat"
    assert check.check(3) == "jump"
    assert check.check(4) is None  # resynchronised on the frame that jumped
    check.reset()
    assert check.check(11) is None


def test_receiver_counts_each_e2e_failure_by_reason():
    config = make_config()
    link = BoomLink(config, ["left"])
    good = [boom_frame(config, counter=c) for c in range(4)]
    bad_crc = boom_frame(config, counter=4)
    bad_crc.data[6] ^= 0xFF
    foreign = boom_frame(config, counter=4)
    foreign.arbitration_id = (foreign.arbitration_id & ~0xFF) | 0x33
    wrong_id = can.Message(arbitration_id=BOOM_ID, is_extended_id=True,
                           data=codec.encode_status(codec.EdgeStatus(
                               ServiceState.OK, (), False, 0, 0, False), 4))
    for msg in (*good, good[3], bad_crc, foreign, wrong_id, boom_frame(config, counter=6)):
        link.handle_frame(msg)
    stats = link.stats()
    assert stats["frames_syncing"] == 2  # trust comes with the third in-sequence frame
    assert stats["frames_received"] == 2
    assert stats["rx_rejects"] == {"length": 0, "crc": 1, "data_id": 1, "decode": 0,
                                   "range": 0, "repeat": 1, "jump": 1, "source": 1, "future": 0,
                                   "late": 0}


def test_receiver_ignores_other_traffic_without_counting_it_as_a_reject():
    link = BoomLink(make_config(), ["left"])
    link.handle_frame(can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False))
    link.handle_frame(can.Message(arbitration_id=STATUS_ID, data=b"\x00" * 8))
    stats = link.stats()
    assert stats["frames_ignored"] == 2
    assert sum(stats["rx_rejects"].values()) == 0


def test_bus_off_error_frame_is_counted():
    link = BoomLink(make_config(), ["left"])
    link.handle_frame(can.Message(arbitration_id=0x40, is_error_frame=True, data=b"\x00" * 8))
    errors = link.stats()["can_errors"]
    assert errors["bus_off"] == 1 and errors["error_frame"] == 1


CONFIG = make_config()
IDS = st.sampled_from([BOOM_ID, BOOM_ID ^ 0x01, BOOM_ID ^ 0x100, STATUS_ID, 0x1FFFFFFF, 0])


VALID = st.builds(
    lambda state, view, plan, counter: codec.encode_boom_status(
        codec.BoomStatus(state, view, plan, None), counter),
    st.sampled_from(list(codec.BoomState)), st.booleans(), st.integers(0, 4095),
    st.integers(0, 15))
PAYLOADS = st.one_of(st.binary(min_size=0, max_size=8), VALID)


@settings(max_examples=300, deadline=None)
@given(frames=st.lists(st.tuples(IDS, PAYLOADS, st.booleans()), max_size=20))
def test_random_frames_never_crash_the_receiver_nor_pass_without_a_valid_crc(frames):
    link = BoomLink(CONFIG, ["left", "right"])
    for ident, data, extended in frames:
        before = link.stats()["frames_received"]
        link.handle_frame(can.Message(arbitration_id=ident, data=data, is_extended_id=extended))
        if link.stats()["frames_received"] > before:
            assert ident == BOOM_ID and extended and len(data) == 8
            assert check_profile2_crc(data, 0x20)


def test_target_pages_are_encoded_in_page_order_with_consecutive_counters_that_wrap():
    record = codec.TargetRecord(3, 1, 2, False, 1.0, (0.1, 0.2, 0.3), (0.0, 0.0, 1.0))
    frames = codec.encode_target_pages(record, first_counter=14)
    decoded = [codec.decode_target_page(TARGET_ID, payload) for payload in frames]
    assert [(counter, page) for counter, page, _ in decoded] == [(14, 0), (15, 1), (0, 2), (1, 3)]
