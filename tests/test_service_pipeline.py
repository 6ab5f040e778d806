"""The perception worker: frames cropped on arrival are joined, not cropped again; the
stage works on the newest frame set, drops are counted once per sensor, a failure costs
one frame set, a hung stage is named by the heartbeats, and the newest frame set is
never dropped for its age (ages are injected, so no test rides on timing)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from service_support import PassGate, RecordingLink

from drivers.recording import RecordingWriter
from drivers.replay_config import ReplaySensorConfig
from edge.config import load_config
from edge.metrics import Metrics
from edge.model import Frame, FrameSet, FusedCloud, Plan, Rock, Segmentation, Target
from edge.perception.fusion import crop_frame, fuse
from edge.planning import TargetGate
from edge.service import perception
from edge.service.byte_budget import array_bytes
from edge.service.heartbeat import Heartbeats
from edge.service.mailbox import Mailbox
from edge.service.perception import (
    PERCEPTION_STAGE,
    PLANNING_STAGE,
    FrameCrops,
    PerceptionWorker,
)

SENSORS = ("left", "right")
WAIT_S = 10.0  # generous: these waits end on events, the limit only catches a deadlock


def frame_set(number: int, age_s: float = 0.0) -> FrameSet:
    """A two-sensor frame set taken `age_s` ago."""
    taken_s = time.monotonic() - age_s
    return FrameSet(number, {name: Frame(name, "SIM", number, taken_s,
                                         np.zeros((1, 1, 3), np.float32))
                             for name in SENSORS})


class Script:
    """Stand-ins for fusion, segmentation and planning that record who ran on what."""

    def __init__(self) -> None:
        self.fused: list[int] = []
        self.segmented: list[int] = []
        self.fuse_hook = lambda number: None
        self.segment_hook = lambda number: None
        self.plan_hook = lambda number: None

    def fuse(self, frame_set: FrameSet, transforms, config) -> FusedCloud:
        self.fuse_hook(frame_set.id)
        self.fused.append(frame_set.id)
        return FusedCloud(frame_set.id, frame_set.timestamp_s, np.zeros((0, 3)))

    def segment(self, cloud: FusedCloud) -> Segmentation:
        self.segment_hook(cloud.frame_set_id)
        self.segmented.append(cloud.frame_set_id)
        return Segmentation(np.zeros(0, np.int32), [])

    def make_plan(self, cloud: FusedCloud, segmentation, config, aim: bool = True) -> Plan:
        self.plan_hook(cloud.frame_set_id)
        return Plan(cloud.frame_set_id, cloud.timestamp_s, [], [], [])


def scripted_worker(metrics: Metrics, heartbeats: Heartbeats | None = None,
                    processed: list[int] | None = None) -> tuple[PerceptionWorker, Script]:
    script = Script()
    done = processed if processed is not None else []
    worker = PerceptionWorker(
        config=load_config(), transforms={}, segmenter=script, gate=PassGate(),
        link=RecordingLink(), metrics=metrics, heartbeats=heartbeats or Heartbeats(8.0),
        targets_allowed=lambda: True,
        on_processed=lambda frame_set, plan: done.append(frame_set.id))
    worker._fuse = script.fuse
    worker._make_plan = script.make_plan
    return worker, script


def stale(metrics: Metrics, sensor: str) -> float:
    return metrics.registry.get_sample_value("rockbreaker_frames_dropped_total",
                                             {"sensor": sensor, "reason": "stale"})


def wait_until(predicate, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def grate_frame(sensor: str, seq: int, xyz_m: np.ndarray | None = None) -> Frame:
    """A sensor frame (identity pose) of a flat patch 0.2 m above the grate's bars."""
    config = load_config()
    grate = config.site.grate
    if xyz_m is None:
        x, y = np.meshgrid(np.linspace(*grate.x_range, 40), np.linspace(*grate.y_range, 30))
        xyz_m = np.stack([x, y, np.full_like(x, grate.top_z + 0.2)], axis=-1)
    return Frame(sensor, "SIM", seq, 100.0 + seq / 30, xyz_m.astype(np.float32))


def count_crops(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The sequence numbers of the frames the perception stage's crops are made of, in
    the order made: `crop_frame` spied on."""
    cropped: list[int] = []

    def counting(frame, transform, config, **decided):
        cropped.append(frame.seq)
        return crop_frame(frame, transform, config, **decided)

    monkeypatch.setattr(perception, "crop_frame", counting)
    return cropped


def test_a_frame_cropped_on_arrival_is_joined_without_being_cropped_again() -> None:
    config = load_config()
    transforms = {name: np.eye(4) for name in SENSORS}
    crops = FrameCrops(transforms, config, Metrics(SENSORS))
    frames = {name: grate_frame(name, 7) for name in SENSORS}
    crops.add(frames["left"])  # "right" did not arrive through an acquisition thread
    cropped_again = []

    def counting(frame, transform, config):
        cropped_again.append(frame.sensor)
        return crops.crop(frame, transform, config)

    cloud = fuse(FrameSet(0, frames), transforms, config, crop=counting)
    expected = fuse(FrameSet(0, frames), transforms, config)
    np.testing.assert_array_equal(cloud.points_m, expected.points_m)
    np.testing.assert_array_equal(cloud.source, expected.source)
    np.testing.assert_array_equal(cloud.normals, expected.normals)
    assert len(cloud.points_m) == 2 * 40 * 30 // config.fusion.pixel_stride
    left = grate_frame("left", 8)
    crops.add(left)
    made = crops.crop(left, transforms["left"], config)
    assert crops.crop(left, transforms["left"], config) is not made  # taken: made anew


def test_taking_a_crop_discards_the_older_crops_of_its_sensor(monkeypatch) -> None:
    config = load_config()
    crops = FrameCrops({"left": np.eye(4)}, config, Metrics(SENSORS))
    cropped = count_crops(monkeypatch)
    frames = [grate_frame("left", seq) for seq in range(3)]
    for frame in frames:
        crops.add(frame)
    crops.crop(frames[2], np.eye(4), config)
    assert cropped == [0, 1, 2]  # on arrival only
    crops.crop(frames[0], np.eye(4), config)
    crops.crop(frames[1], np.eye(4), config)
    assert cropped == [0, 1, 2, 0, 1]  # discarded with the take of frame 2: cropped again


def test_a_heavier_crop_evicts_more_old_crops_to_stay_within_the_crop_budget(
        monkeypatch) -> None:
    light = [grate_frame("left", seq) for seq in range(3)]
    x, y = np.meshgrid(np.linspace(-1.4, 1.4, 80), np.linspace(-1.4, 1.4, 60))
    heavy = grate_frame("left", 3, np.stack([x, y, np.full_like(x, 0.2)], axis=-1))
    config = load_config()
    light_mb = array_bytes(crop_frame(light[0], np.eye(4), config)) / 1e6
    assert array_bytes(crop_frame(heavy, np.eye(4), config)) / 1e6 > 3 * light_mb
    config = config.model_copy(update={"service": config.service.model_copy(
        update={"crop_budget_mb": 3.5 * light_mb})})
    crops = FrameCrops({"left": np.eye(4)}, config, Metrics(SENSORS))
    cropped = count_crops(monkeypatch)
    for frame in light:
        crops.add(frame)
    crops.add(heavy)
    assert cropped == [0, 1, 2, 3]  # on arrival
    crops.crop(light[2], np.eye(4), config)  # its crop forgotten for the heavy one's room
    crops.crop(heavy, np.eye(4), config)  # kept
    assert cropped == [0, 1, 2, 3, 2] and crops.cropped_again == 1


def test_light_crops_are_kept_up_to_the_count_bound_within_the_crop_budget() -> None:
    config = load_config()
    crops = FrameCrops({"left": np.eye(4)}, config, Metrics(SENSORS))
    frames = [grate_frame("left", seq) for seq in range(FrameCrops.KEEP + 1)]
    for frame in frames:
        crops.add(frame)
    assert crops.cropped_again == 0
    crops.crop(frames[1], np.eye(4), config)  # the oldest within the count bound
    crops.crop(frames[0], np.eye(4), config)  # beyond it: made again
    assert crops.cropped_again == 1


def test_a_replayed_tof_frame_beside_a_recorded_pair_gets_image_normals(tmp_path) -> None:
    RecordingWriter(tmp_path, {"left": "TOF", "right": "PAIR"}, {"right": None})
    config = load_config()
    geometric = config.pipeline.geometric.model_copy(update={"voxel_normals": True})
    config = config.model_copy(update={
        "sensors": {name: ReplaySensorConfig(path=str(tmp_path)) for name in SENSORS},
        "pipeline": config.pipeline.model_copy(update={"geometric": geometric})})
    crops = FrameCrops({"left": np.eye(4)}, config, Metrics(SENSORS))
    x, y = np.meshgrid(np.arange(40) * 0.01, np.arange(30) * 0.01)  # a blaze's pixels
    tof = grate_frame("left", 0, np.stack([x, y, np.full_like(x, 0.2)], axis=-1))
    crops.add(tof)
    assert np.isfinite(crops.crop(tof, np.eye(4), config).normals).any()
    assert crop_frame(tof, np.eye(4), config).normals is None  # alone: the voxels' normals


def test_a_frame_that_cannot_be_cropped_on_arrival_fails_in_the_stage_instead() -> None:
    config = load_config()
    crops = FrameCrops({"left": np.eye(4)}, config, Metrics(SENSORS))
    broken = grate_frame("left", 0, np.zeros((4, 4), np.float32))
    crops.add(broken)  # the acquisition thread goes on
    with pytest.raises(ValueError, match="xyz has shape"):
        crops.crop(broken, np.eye(4), config)
    np.testing.assert_array_equal(
        crops.crop(grate_frame("left", 1), np.eye(4), config).points_m,
        crop_frame(grate_frame("left", 1), np.eye(4), config).points_m)


def test_a_busy_stage_takes_the_newest_frame_set_waiting_and_the_others_are_stale() -> None:
    metrics = Metrics(SENSORS)
    processed: list[int] = []
    worker, script = scripted_worker(metrics, processed=processed)
    release = threading.Event()

    def segment_hook(number: int) -> None:
        if number == 0:
            release.wait(WAIT_S)
        else:  # the planning stage has set 0 before the next segmented set could replace it
            wait_until(lambda: processed == [0], "set 0 planned")

    script.segment_hook = segment_hook
    worker.start()
    try:
        worker.inbox.put(frame_set(0))
        wait_until(lambda: script.fused == [0], "set 0 taken")
        for number in (1, 2, 3):  # arrive while 0 is segmented: each replaces the last
            worker.inbox.put(frame_set(number))
        release.set()
        wait_until(lambda: processed[-1:] == [3], "set 3 through")
    finally:
        worker.stop()
    assert script.fused == [0, 3]
    assert processed == [0, 3]
    assert stale(metrics, "left") == stale(metrics, "right") == 2


def test_frame_sets_are_segmented_while_one_is_planned_and_the_newest_goes_next() -> None:
    metrics = Metrics(SENSORS)
    processed: list[int] = []
    worker, script = scripted_worker(metrics, processed=processed)
    release = threading.Event()
    script.plan_hook = lambda number: release.wait(WAIT_S) if number == 0 else None
    worker.start()
    try:
        worker.inbox.put(frame_set(0))
        wait_until(lambda: script.segmented == [0], "set 0 segmented")
        worker.inbox.put(frame_set(1))
        wait_until(lambda: script.segmented == [0, 1], "set 1 segmented while 0 is planned")
        assert processed == [] and stale(metrics, "left") == 0
        worker.inbox.put(frame_set(2))  # segmented while 0 is still planned: replaces 1
        # segmented is noted before the set is handed on: wait for 2 to replace 1 (stale)
        wait_until(lambda: script.segmented == [0, 1, 2] and stale(metrics, "left") == 1,
                   "set 2 segmented and in 1's place")
        release.set()
        wait_until(lambda: processed == [0, 2], "sets 0 and 2 planned")
    finally:
        release.set()
        worker.stop()
    assert stale(metrics, "left") == stale(metrics, "right") == 1


def test_a_frame_set_replaced_before_fusion_is_stale_once_per_sensor() -> None:
    metrics = Metrics(SENSORS)
    worker, _ = scripted_worker(metrics)
    worker.inbox.put(frame_set(0))
    worker.inbox.put(frame_set(1))  # the workers are not started: set 0 waits, is replaced
    assert worker.inbox.take(0.0).id == 1
    assert stale(metrics, "left") == stale(metrics, "right") == 1


def test_a_failing_fusion_costs_one_frame_set_and_the_next_goes_through() -> None:
    metrics = Metrics(SENSORS)
    processed: list[int] = []
    worker, script = scripted_worker(metrics, processed=processed)

    def fuse_hook(number: int) -> None:
        if number == 0:
            raise ValueError("degenerate frame")

    script.fuse_hook = fuse_hook
    worker.start()
    try:
        worker.inbox.put(frame_set(0))
        wait_until(lambda: metrics.perception_errors._value.get() == 1, "the error counted")
        worker.inbox.put(frame_set(1))
        wait_until(lambda: processed == [1], "set 1 through")
    finally:
        worker.stop()
    assert stale(metrics, "left") == 0


@pytest.mark.parametrize(("hook", "stage"), [("fuse_hook", PERCEPTION_STAGE),
                                             ("plan_hook", PLANNING_STAGE)])
def test_a_hung_stage_is_named_by_the_heartbeats(hook: str, stage: str) -> None:
    heartbeats = Heartbeats(hang_s=1.0)
    worker, script = scripted_worker(Metrics(SENSORS), heartbeats)
    entered, release = threading.Event(), threading.Event()

    def hang(number: int) -> None:
        entered.set()
        release.wait(WAIT_S)

    setattr(script, hook, hang)
    worker.start()
    try:
        worker.inbox.put(frame_set(0))
        assert entered.wait(WAIT_S)
        time.sleep(2.0)  # twice the hang limit
        hung = [result.name for result in heartbeats.hung(time.monotonic())]
    finally:
        release.set()
        worker.stop()
    assert hung == [f"stage {stage}"]  # the other stage, idle, keeps beating
    assert set(heartbeats.stages) == {PERCEPTION_STAGE, PLANNING_STAGE}


def test_past_the_deadline_a_frame_set_gives_way_only_to_a_newer_one_already_waiting() -> None:
    metrics = Metrics(SENSORS)
    worker, _ = scripted_worker(metrics)
    stage, _ = worker.threads  # the perception stage: frame sets enter there
    now_s = time.monotonic()
    old = frame_set(0, age_s=10.0)  # far beyond service.deadline_s (0.2 s): no timing luck
    assert stage.newest_in_time(old, now_s) is old  # the newest data is never dropped for age
    assert stale(metrics, "left") == 0
    newer = frame_set(1, age_s=5.0)
    worker.inbox.put(newer)
    assert stage.newest_in_time(old, now_s) is newer  # also past it, but the newest there is
    assert stale(metrics, "left") == stale(metrics, "right") == 1
    fresh, waiting = frame_set(2), frame_set(3)
    worker.inbox.put(waiting)
    assert stage.newest_in_time(fresh, time.monotonic()) is fresh  # in time: kept
    assert worker.inbox.take(0.0) is waiting


def plan_with_a_target(cloud: FusedCloud, segmentation, config, aim: bool = True) -> Plan:
    rock = Rock(0, np.zeros(3), np.ones(3), 10, np.arange(10))
    targets = [Target(0, np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0, 0)] if aim else []
    return Plan(cloud.frame_set_id, cloud.timestamp_s, [rock], [True], targets, aimed=aim)


def test_old_frame_sets_are_processed_and_counted_late_but_release_no_target() -> None:
    config = load_config()
    metrics = Metrics(SENSORS)
    processed: list[int] = []
    link = RecordingLink()
    worker, _ = scripted_worker(metrics, processed=processed)
    worker._gate = TargetGate(config.planning)  # the real gate: max_age_s 0.5, 3 confirmations
    worker._link = link
    worker._make_plan = plan_with_a_target
    ages_s = [10.0 - number for number in range(5)] + [0.0] * 4  # five starved sets, then fresh
    worker.start()
    try:
        for number, age_s in enumerate(ages_s):
            worker.inbox.put(frame_set(number, age_s=age_s))
            wait_until(lambda n=number: processed[-1:] == [n], f"set {number} through")
            if number == 4:
                offered_while_starved = list(link.offered)
    finally:
        worker.stop()
    assert processed == list(range(len(ages_s)))
    assert stale(metrics, "left") == 0
    assert metrics.frame_sets_late._value.get() == 5
    assert offered_while_starved == []  # the gate's rule: nothing from data past max_age_s
    assert link.offered and all(plan.targets for plan in link.offered)
    assert {plan.frame_set_id for plan in link.offered} <= {5, 6, 7, 8}


def test_a_mailbox_has_room_again_once_its_item_is_taken() -> None:
    mailbox: Mailbox[int] = Mailbox(lambda item: None)
    assert mailbox.wait_empty(0.0)
    mailbox.put(1)
    assert not mailbox.wait_empty(0.0)
    threading.Timer(0.05, mailbox.take, args=(0.0,)).start()
    assert mailbox.wait_empty(WAIT_S)


def test_each_stage_thread_prepares_once_before_its_first_frame_set() -> None:
    # the service's worst-case segmentation and worst plan: in the threads whose heaps
    # they are to grow
    metrics = Metrics(SENSORS)
    ran_in: list[str] = []
    processed: list[int] = []
    script = Script()
    worker = PerceptionWorker(
        config=load_config(), transforms={}, segmenter=script, gate=PassGate(),
        link=RecordingLink(), metrics=metrics, heartbeats=Heartbeats(8.0),
        targets_allowed=lambda: True,
        on_processed=lambda frame_set, plan: processed.append(frame_set.id),
        prepare_perception=lambda: ran_in.append(threading.current_thread().name),
        prepare_planning=lambda: ran_in.append(threading.current_thread().name))
    worker._fuse, worker._make_plan = script.fuse, script.make_plan
    assert not worker.wait_prepared(0.0)
    worker.start()
    try:
        assert worker.wait_prepared(WAIT_S)
        assert sorted(ran_in) == sorted([PERCEPTION_STAGE, PLANNING_STAGE])
        worker.inbox.put(frame_set(0))
        wait_until(lambda: processed == [0], "set 0 through")
    finally:
        worker.stop()
    assert sorted(ran_in) == sorted([PERCEPTION_STAGE, PLANNING_STAGE])  # once each
