"""The GenICam base against the real GenTL stack: harvesters + the genicam wheel's viky.cti
(three simulated devices, serials "0", "1", "2"). Nothing here is mocked."""

from __future__ import annotations

import threading
from pathlib import Path

import genicam
import pytest

from drivers.base import FrameTimeout, SensorDisconnected
from drivers.blaze import read_scan3d
from drivers.genicam import (
    GenICamDevice,
    NoProducerError,
    SharedHarvester,
    find_producers,
    list_devices,
    set_node,
)
from drivers.pixel_formats import Scan3d
from edge.cli import main


@pytest.fixture(scope="module")
def viky() -> Path:
    path = Path(genicam.__file__).with_name("viky.cti")
    assert path.is_file(), f"viky.cti is missing from the installed genicam package ({path})"
    return path


def small_intensity(rate_hz: float):
    """A configure() for fast streaming tests: 100 x 100 Mono8 intensity only."""

    def configure(node_map) -> None:
        selector = node_map.get_node("ComponentSelector")
        selector.value = "Range"
        node_map.get_node("ComponentEnable").value = False
        selector.value = "Intensity"
        node_map.get_node("PixelFormat").value = "Mono8"
        node_map.get_node("Width").value = 100
        node_map.get_node("Height").value = 100
        node_map.get_node("AcquisitionFrameRate").value = rate_hz

    return configure


@pytest.fixture
def device_factory(viky):
    opened: list[GenICamDevice] = []

    def make(serial: str, rate_hz: float = 200.0) -> GenICamDevice:
        device = GenICamDevice(f"cam{serial}", [viky], serial, small_intensity(rate_hz))
        device.open()
        opened.append(device)
        return device

    yield make
    for device in opened:
        device.close()


def test_producers_come_from_the_gentl_path_variable_directories(viky):
    found = find_producers("", {"GENICAM_GENTL64_PATH": f"/nonexistent:{viky.parent}"})
    assert viky.resolve() in found


def test_an_explicit_cti_that_does_not_exist_is_an_error_naming_it(viky):
    with pytest.raises(NoProducerError, match="/no/such.cti"):
        find_producers(f"{viky}:/no/such.cti", {})


def test_no_producer_anywhere_says_where_it_looked():
    with pytest.raises(NoProducerError, match="GENICAM_GENTL64_PATH"):
        find_producers("", {})


def test_viky_enumerates_its_three_devices_with_vendor_model_serial(viky):
    rows = list_devices(viky)
    assert sorted(row.serial for row in rows) == ["0", "1", "2"]
    assert {row.model for row in rows} == {"Viky"}
    assert {row.vendor for row in rows} == {"Machine Vision Games Ltd."}
    assert {row.access for row in rows} == {"readwrite"}


def test_edge_devices_prints_a_table_of_every_device(viky, capsys):
    assert main(["devices", "--cti", str(viky)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["PRODUCER", "VENDOR", "MODEL", "SERIAL", "ACCESS"]
    serials = sorted(line.split()[-2] for line in out[1:4])
    assert serials == ["0", "1", "2"]
    assert out[-1] == "3 device(s) on 1 producer(s)"


def test_edge_devices_without_a_producer_exits_1_with_a_message(monkeypatch, capsys):
    monkeypatch.delenv("GENICAM_GENTL64_PATH", raising=False)
    assert main(["devices"]) == 1
    assert "no GenTL producer (.cti) found" in capsys.readouterr().err


def test_edge_devices_names_a_producer_that_cannot_load_and_lists_the_others(
    viky, tmp_path, capsys
):
    (tmp_path / "broken.cti").write_bytes(b"not a shared library")
    assert main(["devices", "--cti", f"{tmp_path}:{viky}"]) == 0
    captured = capsys.readouterr()
    assert "broken.cti cannot be loaded" in captured.err
    assert captured.out.splitlines()[-1] == "3 device(s) on 1 producer(s)"
    assert main(["devices", "--cti", str(tmp_path)]) == 1


def test_two_devices_stream_at_once_through_one_shared_harvester(viky, device_factory):
    first, second = device_factory("0"), device_factory("1")
    shared = SharedHarvester.acquire([viky])
    try:
        assert len(shared.harvester.image_acquirers) == 2
    finally:
        shared.release()
    ids: dict[str, list[int]] = {"0": [], "1": []}

    def stream(device: GenICamDevice) -> None:
        for _ in range(50):
            ids[device.serial].append(device.fetch(2.0).frame_id)

    threads = [threading.Thread(target=stream, args=(d,)) for d in (first, second)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(ids["0"]) == len(ids["1"]) == 50
    assert all(b > a for a, b in zip(ids["0"], ids["0"][1:], strict=False))


def test_a_hundred_times_the_buffer_pool_streams_without_buffer_starvation(device_factory):
    # 4 buffers (GenICamDevice's num_buffers): a buffer not queued back would stall the
    # stream within 4 frames; 400 at 200 Hz is 2 s
    device = device_factory("2")
    seqs = [device.fetch(2.0).seq for _ in range(400)]
    stats = device.stats()
    assert stats["frames"] == 400 and stats["timeout"] == 0 and stats["reconnects"] == 0
    # seq keeps the device's frame-id gaps: it advances by 1 + frames missed
    assert seqs[-1] - seqs[0] == 399 + stats["sequence_gap"]


def test_a_fetch_timeout_is_a_counted_drop_not_a_hang(device_factory):
    device = device_factory("0", rate_hz=1.0)
    device.fetch(3.0)  # the next frame is a second away
    outcome: list[str] = []

    def read() -> None:
        try:
            device.fetch(0.05)
            outcome.append("frame")
        except FrameTimeout:
            outcome.append("timeout")

    worker = threading.Thread(target=read)
    worker.start()
    worker.join(10.0)
    assert not worker.is_alive(), "fetch did not return"
    assert outcome == ["timeout"]
    assert device.stats()["timeout"] == 1
    device.fetch(3.0)  # still streaming after the drop
    assert device.stats()["connected"] and device.stats()["reconnects"] == 0


def test_repeated_timeouts_alone_do_not_declare_a_device_still_held_lost(device_factory):
    device = device_factory("1", rate_hz=1.0)
    device.fetch(3.0)
    for _ in range(3):  # the third triggers the access-status check
        with pytest.raises(FrameTimeout):
            device.fetch(0.02)
    stats = device.stats()
    assert stats["timeout"] == 3 and stats["lost"] == 0 and stats["connected"]


def _stream_until(device: GenICamDevice, stop: threading.Event, errors: list) -> None:
    while not stop.is_set():
        try:
            device.fetch(1.0)
        except (FrameTimeout, SensorDisconnected) as exc:
            errors.append(exc)


def _wait_frames(device: GenICamDevice, more: int) -> None:
    target = device.counters["frames"] + more
    while device.counters["frames"] < target:
        threading.Event().wait(0.01)


def test_a_device_destroyed_from_outside_mid_stream_recovers_as_a_reconnect(viky, device_factory):
    first, second = device_factory("0"), device_factory("1")
    stop, errors = threading.Event(), []
    threads = [
        threading.Thread(target=_stream_until, args=(d, stop, errors), daemon=True)
        for d in (first, second)
    ]
    for thread in threads:
        thread.start()
    try:
        _wait_frames(first, 10)
        shared = SharedHarvester.acquire([viky])
        try:
            with shared.lock.exclusive():  # the lock keeps harvesters' own state consistent
                victim = next(
                    ia
                    for ia in shared.harvester.image_acquirers
                    if ia.is_valid() and ia.device.module.serial_number == "0"
                )
                victim.destroy()
        finally:
            shared.release()
        _wait_frames(first, 10)
        _wait_frames(second, 10)
    finally:
        stop.set()
        for thread in threads:
            thread.join(10.0)
    assert not any(thread.is_alive() for thread in threads), "a stream is stuck"
    assert first.stats()["reconnects"] == 1 and first.stats()["lost"] == 1
    # device 0's recovery re-enumerated the producer, which swept device 1's acquirer
    # away too: it re-created without a deadlock and kept streaming
    assert second.stats()["reconnects"] == 1
    assert first.stats()["connected"] and second.stats()["connected"]
    # the loss surfaced once, as the Sensor contract says; the next fetch recovered
    # (waiting for the re-creation may cost a fetch its deadline on a loaded machine)
    lost = [e for e in errors if isinstance(e, SensorDisconnected)]
    assert len(lost) == 1 and "cam0" in str(lost[0])


def test_a_re_enumeration_invalidates_every_device_and_all_recover_together(viky, device_factory):
    devices = [device_factory(serial) for serial in ("0", "1", "2")]
    for device in devices:
        device.fetch(2.0)
    shared = SharedHarvester.acquire([viky])
    try:
        before = shared.generation
        shared.reenumerate()
        assert shared.generation == before + 1
    finally:
        shared.release()
    for device in devices:
        device.fetch(2.0)
        assert device.stats()["reconnects"] == 1


def test_a_serial_that_is_not_there_fails_open_naming_the_present_ones(viky):
    device = GenICamDevice("ghost", [viky], "42", small_intensity(20.0))
    with pytest.raises(SensorDisconnected, match=r"'42'.*present: \['0', '1', '2'\]"):
        device.open()
    device.close()


def test_set_node_reports_a_missing_feature_and_leaves_the_device_alone(device_factory,
                                                                         caplog):
    device = device_factory("0", rate_hz=20.0)
    with caplog.at_level("INFO", logger="drivers.genicam"):
        assert not set_node(device.node_map, "OperatingMode", "LongRange", sensor="cam")
    assert "cam: device has no OperatingMode" in caplog.text


def test_a_caller_that_closes_and_reopens_a_lost_device_gets_it_back_as_a_reconnect(
        viky, device_factory):
    device = device_factory("1", rate_hz=100.0)
    device.fetch(2.0)
    shared = SharedHarvester.acquire([viky])
    with shared.lock.exclusive():
        shared.harvester.image_acquirers[0].destroy()
    shared.release()
    with pytest.raises(SensorDisconnected, match="acquirer destroyed"):
        device.fetch(2.0)
    device.close()  # what the service's acquisition thread does on SensorDisconnected
    device.open()
    device.fetch(2.0)
    assert device.stats()["reconnects"] == 1 and device.stats()["lost"] == 1


def test_scan3d_description_is_read_from_the_range_component(device_factory):
    device = device_factory("2", rate_hz=20.0)
    # viky: per-coordinate scale 1, offset 0, no invalid flag, millimetres, no intrinsics
    assert read_scan3d(device.node_map, "cam") == Scan3d(unit_m=1e-3)


def test_feature_reads_a_value_and_gives_the_default_for_a_missing_or_lost_device(viky):
    device = GenICamDevice("cam", [viky], "0", small_intensity(25.0))
    assert device.feature("AcquisitionFrameRate", "closed") == "closed"
    device.open()
    try:
        assert device.feature("AcquisitionFrameRate") == 25.0
        assert device.feature("TemperatureState", "absent") == "absent"
    finally:
        device.close()


def test_recovery_retries_under_a_capped_backoff_until_the_device_comes_back(viky):
    failures = {"left": 0}
    base = small_intensity(100.0)

    def configure(node_map) -> None:  # the camera refuses its settings twice after a loss
        if failures["left"]:
            failures["left"] -= 1
            raise SensorDisconnected("cam: camera not ready")
        base(node_map)

    device = GenICamDevice("cam", [viky], "2", configure, backoff_s=(0.05, 0.08))
    device.open()
    try:
        device.fetch(2.0)
        shared = SharedHarvester.acquire([viky])
        with shared.lock.exclusive():
            shared.harvester.image_acquirers[0].destroy()
        shared.release()
        failures["left"] = 2
        messages = []
        while True:
            try:
                device.fetch(0.01)
                break
            except SensorDisconnected as exc:
                messages.append(str(exc))
            except FrameTimeout:
                pass  # the re-created camera's first frame is not there yet
        assert "acquirer destroyed" in messages[0]
        assert sum("camera not ready; retry in" in m for m in messages) == 2
        assert any("next reconnect in" in m for m in messages)  # waited, did not hammer
        assert device.stats()["reconnects"] == 1 and device.stats()["lost"] == 1
    finally:
        device.close()


def test_three_devices_survive_repeated_re_enumerations_while_streaming(viky, device_factory):
    devices = [device_factory(serial) for serial in ("0", "1", "2")]
    stop, errors = threading.Event(), []
    threads = [
        threading.Thread(target=_stream_until, args=(d, stop, errors), daemon=True) for d in devices
    ]
    for thread in threads:
        thread.start()
    shared = SharedHarvester.acquire([viky])
    try:
        for _ in range(5):
            for device in devices:  # each streams again before the next re-creation
                _wait_frames(device, 3)
            shared.reenumerate()
        for device in devices:
            _wait_frames(device, 3)
    finally:
        shared.release()
        stop.set()
        for thread in threads:
            thread.join(10.0)
    assert not any(thread.is_alive() for thread in threads), "a stream is stuck"
    # waiting for the others' re-creation may cost a fetch its deadline, never the device
    assert not [e for e in errors if isinstance(e, SensorDisconnected)]
    assert all(device.stats()["reconnects"] == 5 for device in devices)
    assert all(device.stats()["lost"] == 0 for device in devices)
