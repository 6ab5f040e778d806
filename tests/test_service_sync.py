"""Frame sets from the frames of the live sensors within the sync tolerance."""

from __future__ import annotations

from collections import Counter

from edge.model import Frame
from edge.service.sync import FrameSynchronizer


def _frame(sensor: str, t: float, seq: int = 0) -> Frame:
    return Frame(sensor=sensor, serial=sensor.upper(), seq=seq, timestamp_s=t, xyz_m=None)


def _sync() -> tuple[FrameSynchronizer, Counter]:
    misses: Counter = Counter()
    return FrameSynchronizer(0.05, lambda sensor: misses.update([sensor])), misses


def test_frames_within_the_tolerance_form_one_set_with_the_oldest_timestamp() -> None:
    sync, misses = _sync()
    assert sync.offer(_frame("left", 10.00), ["left", "right"]) is None
    frame_set = sync.offer(_frame("right", 10.03), ["left", "right"])
    assert frame_set is not None
    assert set(frame_set.frames) == {"left", "right"}
    assert frame_set.timestamp_s == 10.00
    assert not misses


def test_frame_set_ids_increase() -> None:
    sync, _ = _sync()
    ids = []
    for i in range(3):
        sync.offer(_frame("left", i * 0.1), ["left", "right"])
        ids.append(sync.offer(_frame("right", i * 0.1 + 0.01), ["left", "right"]).id)
    assert ids == [0, 1, 2]


def test_a_frame_overtaken_by_a_partner_beyond_the_tolerance_is_a_sync_miss() -> None:
    sync, misses = _sync()
    sync.offer(_frame("left", 10.00), ["left", "right"])
    assert sync.offer(_frame("right", 10.20), ["left", "right"]) is None
    assert misses == {"left": 1}
    frame_set = sync.offer(_frame("left", 10.22), ["left", "right"])
    assert frame_set is not None and frame_set.frames["left"].timestamp_s == 10.22


def test_a_frame_replaced_by_its_own_sensor_before_pairing_is_a_sync_miss() -> None:
    sync, misses = _sync()
    sync.offer(_frame("left", 10.00), ["left", "right"])
    sync.offer(_frame("left", 10.033), ["left", "right"])
    assert misses == {"left": 1}


def test_with_one_sensor_lost_the_other_forms_frame_sets_alone() -> None:
    sync, misses = _sync()
    frame_set = sync.offer(_frame("left", 10.0), ["left"])
    assert frame_set is not None and list(frame_set.frames) == ["left"]
    assert not misses


def test_a_waiting_frame_goes_alone_when_its_partner_is_declared_lost() -> None:
    sync, misses = _sync()
    assert sync.offer(_frame("left", 10.0), ["left", "right"]) is None
    frame_set = sync.refresh(["left"])
    assert frame_set is not None and list(frame_set.frames) == ["left"]
    assert not misses


def test_a_pending_frame_of_a_sensor_that_left_the_live_set_is_a_sync_miss() -> None:
    sync, misses = _sync()
    sync.offer(_frame("right", 10.0), ["left", "right"])
    frame_set = sync.offer(_frame("left", 10.01), ["left"])
    assert frame_set is not None and list(frame_set.frames) == ["left"]
    assert misses == {"right": 1}
