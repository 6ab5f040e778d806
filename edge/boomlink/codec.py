"""Boom link frames: cantools encoding (strict) plus AUTOSAR E2E profile 2 protection.

Every payload is built and read through the DBC with cantools, never by hand,
so the DBC a controller vendor implements from is the one the service uses.
Byte 0 is the profile 2 CRC-8 over bytes 1..7 and the data id, the low nibble
of byte 1 the alive counter. The data id is the PGN's low byte (the PS byte,
`(frame_id >> 8) & 0xFF`) and the same for all 16 counter values, i.e. the
profile 2 DataIDList is that byte repeated 16 times; cantools takes it as one
int. Identifiers carry the sender's J1939 source address in their low byte.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cantools
from cantools.autosar.end_to_end import apply_profile2_crc, check_profile2_crc
from cantools.database.can import Database, Message

from edge.model import ServiceState

DBC_RESOURCE = "protocol.dbc"
STATUS = "EDGE_STATUS"
TARGET = "EDGE_TARGET"
BOOM = "BOOM_STATUS"
TOOL = "BOOM_TOOL"
COUNTER_MODULO = 16
MAX_PLAN_ID = 4095
MAX_SENSOR_FLAGS = 4
#: EDGE_TARGET pages of one target: 0 header, 1 X/Y, 2 Z/Nx, 3 Ny/Nz.
TARGET_PAGES = (0, 1, 2, 3)
NO_INDEX = 255
#: reasons a received frame is rejected, in the order they are checked
REJECT_REASONS = ("source", "length", "crc", "data_id", "decode", "range", "repeat", "jump",
                  "future", "late")


class BoomState(enum.IntEnum):
    """BOOM_STATUS.State (values are on the wire)."""

    PARKED = 0
    MOVING = 1
    STRIKING = 2
    FAULT = 3


class RejectedFrame(Exception):
    """A received frame that must not be used; `reason` is one of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def dbc_path() -> Path:
    """Absolute path of the DBC shipped as package data."""
    return Path(str(resources.files("edge.boomlink").joinpath(DBC_RESOURCE))).resolve()


@functools.cache
def database() -> Database:
    """The boom link's DBC, loaded once (strict: overlapping signals are an error)."""
    db = cantools.database.load_file(str(dbc_path()), strict=True)
    assert isinstance(db, Database)
    return db


def message(name: str) -> Message:
    return database().get_message_by_name(name)


def frame_id(name: str, source_address: int) -> int:
    """The 29-bit id of message `name` sent from J1939 address `source_address`."""
    return (message(name).frame_id & ~0xFF) | (source_address & 0xFF)


def data_id(arbitration_id: int) -> int:
    """E2E profile 2 data id of a frame: its PGN's low byte (the PS byte)."""
    return (arbitration_id >> 8) & 0xFF


def cycle_time_s(name: str) -> float:
    """The DBC's GenMsgCycleTime of `name`, in seconds."""
    cycle_ms = message(name).cycle_time
    if not cycle_ms:
        raise ValueError(f"DBC message {name} has no cycle time")
    return cycle_ms / 1000.0


@dataclass(frozen=True, slots=True)
class EdgeStatus:
    state: ServiceState
    sensors_up: tuple[bool, ...]
    dust: bool
    plan_id: int
    target_count: int
    controller_silent: bool


@dataclass(frozen=True, slots=True)
class TargetRecord:
    """One target as it goes on the wire (already in the wire frame and rounded by cantools)."""

    plan_id: int
    index: int
    count: int
    boom_frame: bool
    difficulty: float
    point_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    stayed: bool = False  # oversize because it stayed on the bars (Target.stayed)


@dataclass(frozen=True, slots=True)
class BoomStatus:
    state: BoomState
    in_view: bool
    accepted_plan_id: int
    accepted_index: int | None


@dataclass(frozen=True, slots=True)
class ToolSample:
    """BOOM_TOOL: the latest recorded tool tip position (boom base frame, metres on this
    side of the wire, whole millimetres on it) and the count of samples recorded."""

    sample_id: int
    position_m: tuple[float, float, float]


def _protect(name: str, signals: dict[str, object], counter: int) -> bytes:
    msg = message(name)
    payload = msg.encode({"Crc": 0, "AliveCounter": counter % COUNTER_MODULO, **signals},
                         strict=True)
    protected = apply_profile2_crc(bytes(payload), data_id(msg.frame_id))
    assert protected is not None
    return bytes(protected)


def encode_status(status: EdgeStatus, counter: int) -> bytes:
    """EDGE_STATUS payload; raises cantools EncodeError for out-of-range fields."""
    flags = list(status.sensors_up[:MAX_SENSOR_FLAGS])
    flags += [False] * (MAX_SENSOR_FLAGS - len(flags))
    signals: dict[str, object] = {
        "State": int(status.state),
        "SensorCount": min(len(status.sensors_up), MAX_SENSOR_FLAGS),
        "Dust": int(status.dust),
        "PlanId": status.plan_id,
        "TargetCount": status.target_count,
        "ControllerSilent": int(status.controller_silent),
    }
    signals.update({f"Sensor{i + 1}Up": int(up) for i, up in enumerate(flags)})
    return _protect(STATUS, signals, counter)


def target_pages(record: TargetRecord) -> tuple[int, ...]:
    """Pages that carry `record`: only the header page for an empty plan."""
    return (0,) if record.count == 0 else TARGET_PAGES


def encode_target_page(record: TargetRecord, page: int, counter: int) -> bytes:
    """One EDGE_TARGET page of `record`; raises cantools EncodeError when out of range."""
    x, y, z = record.point_m
    nx, ny, nz = record.normal
    body: dict[int, dict[str, object]] = {
        0: {"Count": record.count, "TargetFrame": int(record.boom_frame),
            "Stayed": int(record.stayed), "Difficulty": record.difficulty},
        1: {"X": x, "Y": y},
        2: {"Z": z, "Nx": nx},
        3: {"Ny": ny, "Nz": nz},
    }
    signals = {"Page": page, "PlanId": record.plan_id, "Index": record.index, **body[page]}
    return _protect(TARGET, signals, counter)


def encode_target_pages(record: TargetRecord, first_counter: int) -> list[bytes]:
    """All pages of `record` in sending order, the alive counter stepping from `first_counter`."""
    return [encode_target_page(record, page, first_counter + offset)
            for offset, page in enumerate(target_pages(record))]


def encode_boom_status(status: BoomStatus, counter: int) -> bytes:
    """BOOM_STATUS payload (the controller's side; used by the simulated controller)."""
    index = NO_INDEX if status.accepted_index is None else status.accepted_index
    signals = {
        "State": int(status.state),
        "InView": int(status.in_view),
        "AcceptedPlanId": status.accepted_plan_id,
        "AcceptedIndex": index,
    }
    return _protect(BOOM, signals, counter)


def encode_boom_tool(sample: ToolSample, counter: int) -> bytes:
    """BOOM_TOOL payload (the controller's side; used by the simulated controller); raises
    cantools EncodeError for a position beyond the wire's +-32.767 m."""
    x, y, z = (round(float(value) * 1000.0) for value in sample.position_m)
    return _protect(TOOL, {"SampleId": sample.sample_id % COUNTER_MODULO, "X": x, "Y": y,
                           "Z": z}, counter)


def decode_boom_tool(arbitration_id: int, payload: bytes) -> tuple[int, ToolSample]:
    """(alive counter, ToolSample in metres) of a checked BOOM_TOOL frame; RejectedFrame
    otherwise."""
    counter, values = check_frame(TOOL, arbitration_id, payload)
    position = (values["X"] / 1000.0, values["Y"] / 1000.0, values["Z"] / 1000.0)
    return counter, ToolSample(int(values["SampleId"]), position)


def _known_data_ids() -> tuple[int, ...]:
    return tuple(data_id(msg.frame_id) for msg in database().messages)


def check_frame(name: str, arbitration_id: int, payload: bytes) -> tuple[int, dict[str, float]]:
    """E2E-check and strictly decode one frame of message `name`.

    Returns (alive counter, physical signal values). Raises
    RejectedFrame with the reason: wrong length, CRC, a CRC that matches
    another message's data id (a frame meant for a different message), a
    payload cantools cannot decode, or a value outside the DBC's range.
    """
    msg = message(name)
    if len(payload) != msg.length:
        raise RejectedFrame("length", f"{name} needs {msg.length} bytes, got {len(payload)}")
    own = data_id(arbitration_id)
    if not check_profile2_crc(payload, own):
        others = [d for d in _known_data_ids() if d != own and check_profile2_crc(payload, d)]
        if others:
            raise RejectedFrame("data_id", f"{name} frame protected with data id {others[0]:#04x}")
        raise RejectedFrame("crc", f"{name} CRC {payload[0]:#04x} does not match")
    try:
        decoded = msg.decode(payload, decode_choices=False, allow_truncated=False,
                             allow_excess=False)
    except (cantools.database.DecodeError, KeyError, ValueError) as exc:
        raise RejectedFrame("decode", f"{name}: {exc}") from None
    try:
        msg.assert_signals_encodable(decoded, scaling=True)
    except cantools.database.EncodeError as exc:
        raise RejectedFrame("range", f"{name}: {exc}") from None
    return payload[1] & 0x0F, {key: float(value) for key, value in decoded.items()}


def decode_boom_status(arbitration_id: int, payload: bytes) -> tuple[int, BoomStatus]:
    """(alive counter, BoomStatus) of a checked BOOM_STATUS frame; RejectedFrame otherwise."""
    counter, values = check_frame(BOOM, arbitration_id, payload)
    index = int(values["AcceptedIndex"])
    return counter, BoomStatus(
        state=BoomState(int(values["State"])),
        in_view=bool(values["InView"]),
        accepted_plan_id=int(values["AcceptedPlanId"]),
        accepted_index=None if index == NO_INDEX else index,
    )


def decode_status(arbitration_id: int, payload: bytes) -> tuple[int, EdgeStatus]:
    """(alive counter, EdgeStatus) of a checked EDGE_STATUS frame; RejectedFrame otherwise."""
    counter, values = check_frame(STATUS, arbitration_id, payload)
    count = int(values["SensorCount"])
    return counter, EdgeStatus(
        state=ServiceState(int(values["State"])),
        sensors_up=tuple(bool(values[f"Sensor{i + 1}Up"]) for i in range(count)),
        dust=bool(values["Dust"]),
        plan_id=int(values["PlanId"]),
        target_count=int(values["TargetCount"]),
        controller_silent=bool(values["ControllerSilent"]),
    )


def decode_target_page(arbitration_id: int, payload: bytes) -> tuple[int, int, dict[str, float]]:
    """(alive counter, page, signals) of a checked EDGE_TARGET frame; RejectedFrame otherwise."""
    counter, values = check_frame(TARGET, arbitration_id, payload)
    return counter, int(values["Page"]), values


class AliveCounterCheck:
    """Profile 2 counter supervision of one received message: +1 per frame, no repeats, no gaps.

    A jump is rejected and resynchronises on the frame that jumped, so one
    lost frame costs one more frame, not the link.
    """

    def __init__(self) -> None:
        self._last: int | None = None

    def reset(self) -> None:
        """Forget the sequence (after a timeout the next frame starts a new one)."""
        self._last = None

    def check(self, counter: int) -> str | None:
        """None when `counter` is the expected next one, else the reject reason."""
        last, self._last = self._last, counter
        if last is None:
            return None
        delta = (counter - last) % COUNTER_MODULO
        if delta == 1:
            return None
        if delta == 0:
            return "repeat"
        return "jump"
