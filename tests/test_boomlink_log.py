"""`[can] log = FILE` records both directions in formats CAN tools read back."""

from __future__ import annotations

import subprocess
import sys
import time

import can
import pytest
from boomlink_support import make_config, make_plan, wait_for

from edge.boomlink import BoomLink, SimBoomController, codec
from edge.boomlink.can_log import CanLog
from edge.config import ConfigError
from edge.model import ServiceState


def _record(path, channel_suffix: str = "") -> None:
    config = make_config({"log": str(path)}, boom_sim={"strike_delay_s": 0.3, "strike_s": 0.1})
    if channel_suffix:
        config = config.model_copy(update={"can": config.can.model_copy(
            update={"channel": config.can.channel + channel_suffix})})
    controller = SimBoomController(config, lambda point: None)
    link = BoomLink(config, ["left"])
    controller.start()
    link.start()
    try:
        link.set_status(ServiceState.OK, {"left": True}, False)
        assert wait_for(lambda: link.ready_for_plan(time.monotonic()))
        assert link.offer_plan(make_plan([(0.2, 0.3, 0.4)])) is not None
        assert wait_for(lambda: link.stats()["plan_acked"])
    finally:
        link.stop()
        controller.stop()


def test_candump_log_holds_both_directions_and_cantools_decode_reads_it(tmp_path):
    path = tmp_path / "boom.log"
    _record(path)
    lines = path.read_text().splitlines()
    assert any(line.endswith(" T") and "18FF1080#" in line for line in lines)
    assert any(line.endswith(" T") and "18FF1180#" in line for line in lines)
    assert any(line.endswith(" R") and "18FF2081#" in line for line in lines)
    with path.open("rb") as log_file:
        decoded = subprocess.run(
            [sys.executable, "-m", "cantools", "decode", "--single-line", str(codec.dbc_path())],
            stdin=log_file, capture_output=True, text=True, check=True).stdout
    assert "EDGE_STATUS(" in decoded and "State: OK" in decoded
    assert "EDGE_TARGET(" in decoded and "X: 0.2 m" in decoded
    assert "BOOM_STATUS(" in decoded and "AcceptedPlanId: 1" in decoded
    assert "State: STOPPING" in decoded


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_asc_and_blf_logs_decode_with_the_dbc(tmp_path, suffix):
    path = tmp_path / f"boom{suffix}"
    _record(path, channel_suffix="-99999")  # digits python-can would take as channel number
    names = dict.fromkeys((codec.STATUS, codec.TARGET, codec.BOOM), 0)
    directions = set()
    db = codec.database()
    for msg in can.LogReader(str(path)):
        name = db.get_message_by_frame_id(msg.arbitration_id).name
        codec.check_frame(name, msg.arbitration_id, bytes(msg.data))  # E2E valid as logged
        names[name] += 1
        directions.add((name, msg.is_rx))
    assert all(count > 0 for count in names.values())
    assert (codec.BOOM, True) in directions and (codec.STATUS, False) in directions


def test_unwritable_log_path_is_a_one_line_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match=r"\[can\] log = .*cannot write it"):
        CanLog(blocker / "sub" / "boom.log", "can0")


def test_unknown_log_suffix_is_a_one_line_error(tmp_path):
    with pytest.raises(ConfigError, match=r"\[can\] log = .*boom\.xyz"):
        CanLog(tmp_path / "boom.xyz", "can0")


class BrokenWriter(can.Listener):
    def on_message_received(self, msg: can.Message) -> None:
        raise RuntimeError("writer bug")


def test_a_failing_log_writer_is_counted_and_the_link_keeps_sending(tmp_path):
    config = make_config({"log": str(tmp_path / "boom.log")})
    link = BoomLink(config, ["left"])
    link.start()
    try:
        link._log._writer = BrokenWriter()  # what a third-party writer bug looks like
        sent = link.stats()["frames_sent"][codec.STATUS]
        assert wait_for(lambda: link.stats()["frames_sent"][codec.STATUS] >= sent + 3)
        assert link.stats()["log_errors"] == 1
        assert link.stats()["can_errors"]["internal"] == 0
    finally:
        link.stop()
