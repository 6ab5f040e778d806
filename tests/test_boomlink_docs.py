"""The vendor document cannot drift from the DBC; `edge dbc`; the breaker PC's CAN set-up."""

from __future__ import annotations

import configparser
import re
import subprocess
import sys
from pathlib import Path

import pytest

from edge.boomlink import codec, vendor_doc
from edge.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "boom-link.md"


def test_vendor_doc_generated_block_matches_the_dbc():
    assert vendor_doc.render(DOC.read_text(encoding="utf-8")) == DOC.read_text(encoding="utf-8"), \
        "docs/boom-link.md is stale: run `edge dbc --write-doc docs/boom-link.md`"


def test_check_doc_fails_on_a_stale_document_and_write_doc_repairs_it(tmp_path):
    stale = tmp_path / "boom-link.md"
    text = DOC.read_text(encoding="utf-8")
    start = text.index(vendor_doc.BEGIN)
    stale.write_text(text[:start] + text[start:].replace("| `Crc` |", "| `CRC` |", 1))
    command = [sys.executable, "-m", "edge", "dbc", "--check-doc", str(stale)]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 1
    assert "out of date" in result.stderr
    assert subprocess.run([sys.executable, "-m", "edge", "dbc", "--write-doc", str(stale)],
                          capture_output=True).returncode == 0
    assert stale.read_text(encoding="utf-8") == text


def test_worked_example_crc_is_the_frames_byte_0():
    block = "\n".join(vendor_doc.worked_example())
    payload = bytes.fromhex(re.search(r"payload ([0-9A-F ]+)", block).group(1))
    _, status = codec.decode_status(codec.frame_id(codec.STATUS, 0x80), payload)
    assert status.plan_id == 42 and status.target_count == 3


def test_worst_case_extended_frame_is_160_bits_and_standard_is_135():
    assert vendor_doc.frame_bits_worst_case(8) == 160
    assert vendor_doc.frame_bits_worst_case(8, extended=False) == 135
    assert vendor_doc.frame_bits_worst_case(0) == 80


def test_edge_dbc_prints_the_absolute_path_of_the_packaged_dbc():
    result = subprocess.run([sys.executable, "-m", "edge", "dbc"], capture_output=True,
                            text=True, check=True)
    path = Path(result.stdout.strip())
    assert path.is_absolute() and path.name == "protocol.dbc"
    assert path.read_text(encoding="utf-8").startswith('VERSION "rockbreaker-boomlink')


def test_can0_network_brings_can0_up_at_the_configured_bit_rate_with_restart():
    parser = configparser.ConfigParser()
    parser.optionxform = str
    parser.read(ROOT / "deploy" / "can0.network")
    assert parser["Match"]["Name"] == "can0"
    assert parser["CAN"]["BitRate"] == "250K"
    assert load_config().can.bitrate == 250_000
    assert parser["CAN"]["RestartSec"] == "100ms"


def test_txqueuelen_rule_holds_the_worst_case_burst_of_one_status_period():
    rule = (ROOT / "deploy" / "network" / "80-can0-txqueuelen.rules").read_text()
    line = next(line for line in rule.splitlines() if line and not line.startswith("#"))
    assert 'KERNEL=="can0"' in line and 'SUBSYSTEM=="net"' in line
    queue = int(re.search(r'ATTR\{tx_queue_len\}="(\d+)"', line).group(1))
    max_targets = int(codec.message(codec.TARGET).get_signal_by_name("Index").maximum) + 1
    assert queue >= 1 + max_targets * len(codec.TARGET_PAGES)


@pytest.mark.parametrize("key,value", [("can.controller_address", 0x80),
                                       ("can.retry_initial_s", 5.0),
                                       ("boom_sim.strike_s", 9.0)])
def test_inconsistent_boom_link_settings_are_a_config_error_naming_the_table(tmp_path, key, value):
    table, name = key.split(".")
    site = tmp_path / "site.toml"
    site.write_text(f"[{table}]\n{name} = {value}\n")
    with pytest.raises(ConfigError, match=rf"config key {table}: .*must"):
        load_config(site)
