"""The whole service in-process with simulated sensors, the virtual bus and the simulated
boom controller, scripted with the fault schema; the bus is observed on a second handle."""

from __future__ import annotations

from pathlib import Path

import pytest
from service_support import PATIENT_S, counter, running, service_config, wait_for

from edge.cli import main
from edge.model import ServiceState

SEEING = {ServiceState.OK, ServiceState.DEGRADED}


def test_unplug_and_replug_degrades_keeps_planning_and_recovers(tmp_path: Path) -> None:
    config = service_config(tmp_path, """
[[sensors.right.faults]]
kind = "disconnect"
at_s = 4.0
for_s = 6.0
""")
    with running(config) as (app, bus):
        wait_for(lambda: counter(app, "rockbreaker_sensor_reconnects_total", sensor="right") == 1
                 and bus.last_state() == ServiceState.OK, PATIENT_S, "reconnect and OK again")
        plans_when_back = app.last_plan
    states = bus.states_since_ok()
    assert states[0] == ServiceState.OK, bus.transitions
    degraded = states.index(ServiceState.DEGRADED)
    assert ServiceState.OK in states[degraded:]
    assert states[-1] == ServiceState.STOPPING
    assert counter(app, "rockbreaker_sensor_reconnects_total", sensor="left") == 0
    assert 0.0 < counter(app, "rockbreaker_sensor_frame_rate_hertz", sensor="left") < 15.0
    # frame sets of the left sensor alone went through perception while right was out
    assert plans_when_back is not None
    assert app.metrics.registry.get_sample_value("rockbreaker_frame_sets_processed_total") > 3
    assert bus.targets_by_state().get(ServiceState.DEGRADED, 0) > 0


def test_both_sensors_lost_is_fault_with_no_targets(tmp_path: Path) -> None:
    config = service_config(tmp_path, """
[[sensors.left.faults]]
kind = "disconnect"
at_s = 3.0
for_s = 4.0
[[sensors.right.faults]]
kind = "disconnect"
at_s = 3.0
for_s = 4.0
""")
    with running(config) as (app, bus):
        wait_for(lambda: ServiceState.FAULT in bus.states_since_ok(), PATIENT_S, "FAULT")
        fault_targets = bus.targets_by_state().get(ServiceState.FAULT, 0)
        # each sensor reconnects on its own thread's retry: under load one comes back
        # seconds after the other, the state DEGRADED between
        wait_for(lambda: bus.states_since_ok()[-1] in SEEING and all(
            counter(app, "rockbreaker_sensor_reconnects_total", sensor=sensor) >= 1
            for sensor in ("left", "right")), PATIENT_S, "recovery after both replugged")
    assert fault_targets == 0
    assert bus.targets_by_state().get(ServiceState.FAULT, 0) == 0
    for sensor in ("left", "right"):
        assert counter(app, "rockbreaker_sensor_reconnects_total", sensor=sensor) == 1
    # the black box wrote the seconds before the FAULT, and edge detect reads them
    assert counter(app, "rockbreaker_blackbox_snapshots_total", reason="fault") >= 1
    snapshot = sorted((tmp_path / "blackbox").glob("*_fault"))[-1]
    assert main(["detect", str(snapshot), "--out", str(tmp_path / "detected")]) == 0
    assert list((tmp_path / "detected").glob("*.json"))


def test_dust_ramp_goes_blind_without_targets_and_recovers_through_degraded(
        tmp_path: Path) -> None:
    # what this pins is the dust's path through the states: a sensor whose frames come
    # late on a loaded machine (the world renders in the test's process) must not be
    # declared down between them, so the loss deadline is far past any frame gap
    ramp = """
[health]
sensor_lost_s = 10.0
"""
    # sim dust 0.25 scores ~0.35 (DEGRADED band), 0.5 ~0.9 and 0.8 ~1.0 (BLIND)
    steps = ((3.0, 1.5, 0.25), (4.5, 1.0, 0.5), (5.5, 3.0, 0.8), (8.5, 1.0, 0.5),
             (9.5, 2.0, 0.25))
    for sensor in ("left", "right"):
        for at_s, for_s, level in steps:
            ramp += f"""
[[sensors.{sensor}.faults]]
kind = "dust"
at_s = {at_s}
for_s = {for_s}
level = {level}
"""
    config = service_config(tmp_path, ramp)
    with running(config) as (app, bus):
        wait_for(lambda: ServiceState.BLIND in bus.states(), PATIENT_S, "BLIND")
        wait_for(lambda: bus.last_state() == ServiceState.OK
                 and ServiceState.BLIND in bus.states(), PATIENT_S, "OK again after the dust")
    states = bus.states_since_ok()
    blind = states.index(ServiceState.BLIND)
    # up through DEGRADED into BLIND, and down again through DEGRADED to OK
    assert states[:blind + 1] == [ServiceState.OK, ServiceState.DEGRADED,
                                  ServiceState.BLIND], bus.transitions
    assert states[blind + 1:] == [ServiceState.DEGRADED, ServiceState.OK,
                                  ServiceState.STOPPING], bus.transitions
    assert bus.targets_by_state().get(ServiceState.BLIND, 0) == 0
    assert app.metrics.registry.get_sample_value("rockbreaker_dust_index",
                                                 {"sensor": "left"}) < 0.25


def test_dropped_and_stalled_frames_are_counted_by_reason(tmp_path: Path) -> None:
    # a stall longer than service.stall_reconnect_s (3 s) gets the sensor reopened; the
    # silence is timed from the last frame's arrival, which a starved in-process world
    # delivers a second or more after it was taken, so the stall outlasts it by 5 s
    config = service_config(tmp_path, """
[[sensors.left.faults]]
kind = "drop"
at_s = 2.0
for_s = 3.0
level = 0.5
[[sensors.right.faults]]
kind = "stall"
at_s = 2.0
for_s = 8.0
""")
    with running(config) as (app, bus):
        wait_for(lambda: counter(app, "rockbreaker_sensor_reconnects_total", sensor="right")
                 == 1, PATIENT_S, "the stalled sensor to deliver again")
        left = next(thread.sensor for thread in app._threads  # noqa: SLF001
                    if getattr(thread, "stage", None) == "acquire:left")
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="right",
                   reason="timeout") >= 3
    # every frame the simulated camera never sent is one sequence gap, however few
    # triggers a loaded machine leaves in the window
    dropped = left.stats()["dropped"]
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="left",
                   reason="sequence_gap") == dropped >= 1
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="left",
                   reason="sync_miss") >= 1
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="left",
                   reason="timeout") == 0
    assert counter(app, "rockbreaker_frames_dropped_total", sensor="right",
                   reason="sequence_gap") == 0
    assert counter(app, "rockbreaker_sensor_reconnects_total", sensor="left") == 0
    assert ServiceState.DEGRADED in bus.states()


def test_frame_sets_all_past_the_deadline_are_still_processed_and_counted_late(
        tmp_path: Path) -> None:
    # every frame set is older than 1 ms when segmentation starts (fusing it alone takes
    # longer), as on a starved CPU: the service must go on planning, not drop them all
    config = service_config(tmp_path, "[service]\ndeadline_s = 0.001\n")
    with running(config) as (app, bus):
        wait_for(lambda: counter(app, "rockbreaker_frame_sets_processed_total") >= 10, PATIENT_S,
                 "frame sets processed")
        wait_for(lambda: bus.last_state() == ServiceState.OK, PATIENT_S, "OK")
        processed = counter(app, "rockbreaker_frame_sets_processed_total")
        late = counter(app, "rockbreaker_frame_sets_late_total")
    assert app.first_set_done.is_set()
    assert late >= processed  # counted while processing: the later ones while we read


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_acquisition_thread_is_seen_hung_and_replaced_and_its_sensor_reopened(
        tmp_path: Path) -> None:
    """An exception no handler foresaw ended a sensor's thread for good: its heartbeat was
    unregistered on the way out, so the sensor stayed down unnoticed. The driver raises it
    from the thread's own read (an exception injected at an arbitrary bytecode instead
    lands wherever the thread happens to be: in a library's lock or pipe bookkeeping)."""
    config = service_config(tmp_path, "[health]\nstage_hang_s = 3.0\n")
    with running(config) as (app, bus):
        wait_for(lambda: bus.last_state() == ServiceState.OK, PATIENT_S, "OK")
        thread = next(thread for thread in app._threads  # noqa: SLF001
                      if getattr(thread, "stage", None) == "acquire:left")
        sensor = thread.sensor

        def read_fatally(timeout_s: float) -> None:
            del sensor.read  # once: the successor reads with the driver's own method
            raise SystemExit("an exception no handler in the loop catches")

        sensor.read = read_fatally
        thread.join(PATIENT_S)
        assert not thread.is_alive()
        # each step its own wait: a failure says which one did not come
        wait_for(lambda: counter(app, "rockbreaker_stage_stalls_total", stage="acquire:left")
                 >= 1, PATIENT_S, "the silent stage seen hung")
        wait_for(lambda: counter(app, "rockbreaker_sensor_reconnects_total", sensor="left")
                 >= 1, PATIENT_S, "the successor delivering left's frames again")
        wait_for(lambda: bus.last_state() == ServiceState.OK, PATIENT_S, "OK again")
    assert counter(app, "rockbreaker_stage_stalls_total", stage="acquire:left") == 1
    # FAULT for the round that saw the stage hung, which also started the successor: that
    # round's state may fall between two EDGE_STATUS ticks of the bus, the record has it
    timeline = app.record.timeline
    since_ok = timeline[[change.state for change in timeline].index(ServiceState.OK):]
    assert [change.reason for change in since_ok
            if change.state == ServiceState.FAULT] == ["stage hung: acquire:left"]
