"""The generated part of docs/boom-link.md: message table, worked E2E example, bus load.

The controller vendor implements from the document, so what can drift from
the DBC (signal layout, ranges, value tables, frame ids, CRC example, bus load)
is produced from the DBC here; `edge dbc --write-doc FILE` rewrites the marked
block and a test fails when the committed document differs.
"""

from __future__ import annotations

from pathlib import Path

from cantools.database.can import Message, Signal

from edge.boomlink.codec import (
    BOOM,
    STATUS,
    TARGET,
    TARGET_PAGES,
    TOOL,
    EdgeStatus,
    cycle_time_s,
    data_id,
    database,
    encode_status,
    message,
)
from edge.model import ServiceState

BEGIN = "<!-- BEGIN GENERATED FROM protocol.dbc: edit the DBC, run `edge dbc --write-doc` -->"
END = "<!-- END GENERATED -->"
BITRATE = 250_000


def frame_bits_worst_case(payload_bytes: int, *, extended: bool = True) -> int:
    """Bits on the wire of one data frame with worst-case bit stuffing, intermission included.

    Stuffing applies from SOF to the end of the CRC field: 34 + 8n bits for a
    standard frame, 54 + 8n for an extended one, at most one stuff bit per 4
    after the first; CRC delimiter, ACK, EOF and the 3-bit intermission add 13.
    """
    stuffed = (54 if extended else 34) + 8 * payload_bytes
    return stuffed + 13 + (stuffed - 1) // 4


def _values(signal: Signal) -> str:
    choices = signal.conversion.choices or {}
    return ", ".join(f"{value}={name}" for value, name in sorted(choices.items()))


def _mux(signal: Signal) -> str:
    if signal.is_multiplexer:
        return "mux"
    if signal.multiplexer_ids:
        return "page " + "/".join(str(i) for i in signal.multiplexer_ids)
    return ""


def _signal_row(signal: Signal) -> str:
    kind = "signed" if signal.is_signed else "unsigned"
    cells = [
        f"`{signal.name}`", _mux(signal), str(signal.start), str(signal.length), kind,
        f"{signal.conversion.scale:g}", f"{signal.minimum:g}", f"{signal.maximum:g}",
        signal.unit or "", _values(signal), (signal.comment or "").replace("|", "/"),
    ]
    return "| " + " | ".join(cells) + " |"


def _byte_cell(signals: list[Signal], byte: int) -> str:
    """Which bits of which signals byte `byte` holds (Intel order: bit 0 = LSB of byte 0)."""
    parts = []
    for signal in sorted(signals, key=lambda s: s.start):
        first, last = max(signal.start, 8 * byte), min(signal.start + signal.length, 8 * byte + 8)
        if first >= last:
            continue
        if signal.length == 1:
            parts.append(f"{signal.name} (bit {first % 8})")
        else:
            parts.append(f"{signal.name}[{first - signal.start}..{last - 1 - signal.start}]")
    return ", ".join(parts) or "reserved (0)"


def _byte_map(msg: Message) -> list[str]:
    """Byte-by-byte layout; one column per multiplexer page."""
    common = [s for s in msg.signals if not s.multiplexer_ids]
    pages = sorted({i for s in msg.signals for i in (s.multiplexer_ids or [])})
    columns = [(f"Page {page}", common + [s for s in msg.signals
                                          if page in (s.multiplexer_ids or [])])
               for page in pages] or [("Content", common)]
    lines = ["| Byte | " + " | ".join(title for title, _ in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for byte in range(msg.length):
        cells = [_byte_cell(signals, byte) for _, signals in columns]
        lines.append(f"| {byte} | " + " | ".join(cells) + " |")
    return lines


def _message_block(msg: Message) -> list[str]:
    sender = ", ".join(msg.senders)
    cycle = f"{msg.cycle_time} ms" if msg.cycle_time else "event"
    lines = [
        f"### {msg.name}",
        "",
        f"Id `0x{msg.frame_id:08X}` (29-bit; PGN `0x{(msg.frame_id >> 8) & 0x3FFFF:05X}`, "
        f"priority {(msg.frame_id >> 26) & 0x7}, source address `0x{msg.frame_id & 0xFF:02X}`), "
        f"DLC {msg.length}, sender {sender}, cycle {cycle}, "
        f"E2E data id `0x{data_id(msg.frame_id):02X}`.",
        "",
        msg.comment or "",
        "",
        "| Signal | Mux | Start bit | Bits | Type | Scale | Min | Max | Unit | Values | Meaning |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    signals = sorted(msg.signals, key=lambda s: (min(s.multiplexer_ids or [-1]), s.start))
    lines += [_signal_row(signal) for signal in signals]
    lines += ["", *_byte_map(msg), ""]
    return lines


def worked_example() -> list[str]:
    """An EDGE_STATUS frame computed by the codec, with the bytes the CRC covers."""
    status = EdgeStatus(ServiceState.OK, (True, True), False, 42, 3, False)
    payload = encode_status(status, counter=5)
    ident = message(STATUS).frame_id
    crc_input = payload[1:] + bytes([data_id(ident)])
    return [
        "### Worked example (EDGE_STATUS)",
        "",
        "State OK, two sensors both up, no dust, PlanId 42, TargetCount 3, controller "
        "heard, AliveCounter 5:",
        "",
        "```",
        f"id      {ident:08X}",
        f"payload {payload.hex(' ').upper()}",
        f"CRC-8 input (bytes 1..7, then data id 0x{data_id(ident):02X}): "
        f"{crc_input.hex(' ').upper()}",
        "CRC-8 AUTOSAR (poly 0x2F, init 0xFF, xorout 0xFF, not reflected) = "
        f"0x{payload[0]:02X} = byte 0",
        f"candump: {ident:08X}#{payload.hex().upper()}",
        "```",
        "",
    ]


def bus_load(max_targets: int) -> list[str]:
    """Worst-case load at 250 kbit/s: both cyclic messages plus a full plan every period."""
    bits = frame_bits_worst_case(8)
    period_s = cycle_time_s(TARGET)
    rows = [
        (STATUS, 1 / cycle_time_s(STATUS)),
        (BOOM, 1 / cycle_time_s(BOOM)),
        (TARGET, max_targets * len(TARGET_PAGES) / period_s),
        (TOOL, 1 / cycle_time_s(TOOL)),  # only in tool calibration mode; counted anyway
    ]
    total_fps = sum(fps for _, fps in rows)
    lines = [
        "### Worst-case bus load",
        "",
        f"An 8-byte extended data frame is at most {bits} bits with worst-case stuffing "
        "(54 + 64 stuffable bits, (54 + 64 - 1) // 4 stuff bits, 13 for CRC delimiter, ACK, "
        "EOF and intermission). The plan is sent at most once per "
        f"{period_s * 1000:.0f} ms period; the worst case is a plan of {max_targets} targets "
        f"x {len(TARGET_PAGES)} pages repeated every period because it is never acknowledged, "
        f"with {TOOL} counted too although it is sent only in tool calibration mode.",
        "",
        "| Message | Frames/s | bit/s |",
        "|---|---|---|",
    ]
    lines += [f"| {name} | {fps:g} | {fps * bits:,.0f} |" for name, fps in rows]
    lines += [
        f"| total | {total_fps:g} | {total_fps * bits:,.0f} "
        f"= {100 * total_fps * bits / BITRATE:.1f} % of {BITRATE // 1000} kbit/s |",
        "",
    ]
    return lines


def generated_section() -> str:
    """The block between BEGIN and END in docs/boom-link.md."""
    db = database()
    max_targets = int(message(TARGET).get_signal_by_name("Index").maximum) + 1
    lines = [BEGIN, "", "## Messages (generated from the DBC)", ""]
    for msg in sorted(db.messages, key=lambda m: m.frame_id):
        lines += _message_block(msg)
    lines += worked_example()
    lines += bus_load(max_targets)
    lines.append(END)
    return "\n".join(lines)


def render(document: str) -> str:
    """`document` with its generated block replaced by the current one."""
    start = document.find(BEGIN)
    end = document.find(END)
    if start < 0 or end < start:
        raise ValueError("document has no generated block (BEGIN/END markers)")
    return document[:start] + generated_section() + document[end + len(END):]


def write_doc(path: Path) -> bool:
    """Rewrite the generated block of `path`; True when it changed."""
    old = path.read_text(encoding="utf-8")
    new = render(old)
    if new != old:
        path.write_text(new, encoding="utf-8")
    return new != old
