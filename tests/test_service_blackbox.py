"""The black box: recent frame sets in bounded memory, written as a recording on demand,
within a disk budget, readable by `edge detect`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from drivers.recording import frame_files, read_frame
from edge.cli import main
from edge.config import BlackBoxConfig
from edge.health.checks import Level
from edge.model import Frame, FrameSet
from edge.service.blackbox import BlackBox, SnapshotRefused


class _Clock:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def _frame_set(seq: int, size: int = 48) -> FrameSet:
    rng = np.random.default_rng(seq)
    frames = {}
    for sensor in ("left", "right"):
        xyz = rng.uniform(-1, 1, (size, size, 3)).astype(np.float32)
        frames[sensor] = Frame(sensor=sensor, serial=f"S-{sensor}", seq=seq,
                               timestamp_s=seq / 30, xyz_m=xyz,
                               intensity=rng.integers(0, 4000, (size, size)).astype(np.uint16))
    return FrameSet(seq, frames)


def _box(tmp_path: Path, clock: _Clock, **overrides: float) -> tuple[BlackBox, list]:
    config = BlackBoxConfig(directory=str(tmp_path / "bb"), **{"seconds": 3.0, "rate_hz": 2.0,
                                                                 **overrides})
    written: list = []
    box = BlackBox(config, {"left": "S-left", "right": "S-right"},
                   lambda reason, path, size: written.append((reason, path, size)), clock)
    return box, written


def test_frame_sets_are_kept_at_the_configured_rate_for_the_configured_seconds(tmp_path):
    clock = _Clock()
    box, _ = _box(tmp_path, clock)
    for seq in range(300):  # 10 s at 30 Hz
        box.offer(_frame_set(seq, 4))
        clock.now_s += 1 / 30
    assert box.held() in (6, 7)  # 3 s at 2 Hz


def _set_mb(size: int) -> float:
    """MB of one `_frame_set(seq, size)`: two frames of xyz float32 and intensity uint16."""
    return 2 * size * size * (3 * 4 + 2) / 1e6


def test_the_memory_budget_keeps_as_many_of_the_newest_frame_sets_as_fit(tmp_path):
    clock = _Clock()
    box, _ = _box(tmp_path, clock, memory_budget_mb=2.5 * _set_mb(48))
    for seq in range(6):  # 6 sets due at 2 Hz: 3 s would keep them all
        box.offer(_frame_set(seq))
        clock.now_s += 0.5
    assert box.held() == 2
    target = box.snapshot("request")
    assert box.wait(30.0)
    assert sorted(p.name for p in target.glob("*_left.npz")) == [
        "000004_left.npz", "000005_left.npz"]


def test_a_heavier_frame_set_evicts_more_old_ones_and_the_newest_always_stays(tmp_path):
    clock = _Clock()
    box, _ = _box(tmp_path, clock, memory_budget_mb=3.5 * _set_mb(16))
    for seq in range(3):
        box.offer(_frame_set(seq, 16))
        clock.now_s += 0.5
    assert box.held() == 3
    box.offer(_frame_set(3, 32))  # four light sets' bytes: alone over the budget
    assert box.held() == 1


def test_the_check_warns_while_the_memory_budget_shortens_the_seconds_asked(tmp_path):
    clock = _Clock()
    box, _ = _box(tmp_path, clock, memory_budget_mb=4.5 * _set_mb(32))
    for seq in range(4):
        box.offer(_frame_set(seq, 16))
        clock.now_s += 0.5
    assert box.check().level == Level.OK
    for seq in range(4, 12):  # 3 s at 2 Hz asks for 6-7 sets, the budget holds 4
        box.offer(_frame_set(seq, 32))
        clock.now_s += 0.5
    check = box.check()
    assert box.held() == 4 and check.level == Level.WARN
    assert "of the 3 s asked" in check.message
    for seq in range(12, 24):  # light sets again: the history grows back to 3 s
        box.offer(_frame_set(seq, 16))
        clock.now_s += 0.5
    assert box.held() in (6, 7) and box.check().level == Level.OK


def test_a_snapshot_is_a_recording_that_edge_detect_reads(tmp_path):
    clock = _Clock()
    box, written = _box(tmp_path, clock)
    for seq in range(3):
        box.offer(_frame_set(seq))
        clock.now_s += 0.5
    target = box.snapshot("request")
    assert box.wait(30.0)
    assert written and written[0][0] == "request" and written[0][1] == target
    assert sorted(p.name for p in target.iterdir()) == [
        "000000_left.npz", "000000_right.npz", "000001_left.npz", "000001_right.npz",
        "000002_left.npz", "000002_right.npz", "meta.json"]
    assert json.loads((target / "meta.json").read_text())["sensors"] == {
        "left": "S-left", "right": "S-right"}
    out = tmp_path / "detect"
    assert main(["detect", str(target), "--out", str(out)]) == 0
    assert len(list(out.glob("*.json"))) == 3


def test_a_partial_snapshot_cut_short_is_removed_by_the_next(tmp_path):
    clock = _Clock()
    box, _ = _box(tmp_path, clock)
    stale = tmp_path / "bb" / ".20261220T000000.000Z_fault.partial"
    stale.mkdir(parents=True)
    (stale / "000000_left.npz").write_bytes(b"torn")
    box.offer(_frame_set(0))
    box.snapshot("request")
    assert box.wait(30.0)
    assert not stale.exists() and len(list((tmp_path / "bb").iterdir())) == 1


def test_nothing_held_is_refused_and_nothing_written(tmp_path):
    box, written = _box(tmp_path, _Clock())
    with pytest.raises(SnapshotRefused, match="no frame set"):
        box.snapshot("fault")
    assert not written and not (tmp_path / "bb").exists()


def test_the_oldest_snapshots_go_first_to_keep_the_disk_budget(tmp_path):
    clock = _Clock()
    measure, written = _box(tmp_path, clock)
    measure.offer(_frame_set(0))
    measure.snapshot("request")
    assert measure.wait(30.0)
    one_mb = written[0][2] / 1e6
    box, written = _box(tmp_path, clock, disk_budget_mb=2.5 * one_mb)  # room for two
    box.offer(_frame_set(0))
    for _ in range(3):
        clock.now_s += 0.001
        box.snapshot("request")
        assert box.wait(30.0)
    kept = sorted(p.name for p in (tmp_path / "bb").iterdir())
    assert kept == sorted(path.name for _, path, _ in written[-2:])
    assert box.disk_bytes() <= 2.5 * one_mb * 1e6


def test_a_snapshot_records_the_newest_sets_sensors_in_every_set(tmp_path):
    clock = _Clock()
    box, _ = _box(tmp_path, clock)
    box.offer(_frame_set(0))
    clock.now_s += 0.5
    one_sensor = _frame_set(1)
    del one_sensor.frames["right"]  # the right camera just unplugged
    box.offer(one_sensor)
    target = box.snapshot("fault")
    assert box.wait(30.0)
    assert sorted(p.name for p in target.glob("*.npz")) == ["000000_left.npz",
                                                            "000001_left.npz"]
    assert json.loads((target / "meta.json").read_text())["sensors"] == {"left": "S-left"}


def test_a_snapshot_numbers_each_frame_set_whole_when_the_sensors_numbers_part(tmp_path):
    """A frame dropped by one sensor leaves its sequence numbers one behind the other's:
    the files of a frame set must still share one number, or `edge detect` finds every
    set short of a sensor."""
    clock = _Clock()
    box, _ = _box(tmp_path, clock)
    for number in range(3):
        frame_set = _frame_set(number, 4)
        frame_set.frames["right"] = dataclasses.replace(frame_set.frames["right"],
                                                        seq=number + 7)
        box.offer(frame_set)
        clock.now_s += 0.5
    target = box.snapshot("fault")
    assert box.wait(30.0)
    numbers: dict[int, set[str]] = {}
    for seq, sensor, _ in frame_files(target):
        numbers.setdefault(seq, set()).add(sensor)
    assert numbers == {number: {"left", "right"} for number in range(3)}
    assert read_frame(target / "000002_right.npz").seq == 2
