"""SimStation: the simulated world in a child process, frames through shared memory."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path

import numpy as np
import pytest
from process_support import niceness

from drivers import create_sensor
from drivers.base import FrameTimeout, SensorDisconnected
from drivers.context import SensorContext
from drivers.sim import SimWorld, shared_world
from drivers.sim import station as station_module
from drivers.sim.shared import WORLD_KEY
from drivers.sim.station import GRACE_SIGNAL, TERM_GRACE_S, SimStation
from edge.config import Config, load_config
from edge.poses import sensor_transforms
from edge.service.app import App

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config()


@pytest.fixture(scope="module")
def station(config):
    """One station for the tests that only read its frames (a strike changes the world, a
    close, a stop or a signal ends it: those tests have a station of their own)."""
    station = SimStation(config)
    yield station
    station.close()


def test_the_default_config_runs_the_simulated_world_in_a_child_process(config):
    context = SensorContext()
    world = shared_world(config, context)
    try:
        assert isinstance(world, SimStation)
        assert shared_world(config, context) is world
    finally:
        world.close()
    in_process = config.model_copy(update={"sim": config.sim.model_copy(update={"process": False})})
    assert isinstance(shared_world(in_process, SensorContext()), SimWorld)


def test_station_frames_are_the_in_process_worlds_frames(config, station):
    world = SimWorld(config)
    for name, pose in sensor_transforms(config).items():
        for seq in (0, 1, 7):
            remote = station.frame(name, pose, seq=seq, timestamp_s=station.start_s + 0.1)
            local = world.frame(name, pose, seq=seq, timestamp_s=world.start_s + 0.1)
            assert remote.sensor == name and remote.serial == local.serial and remote.seq == seq
            for field in ("xyz_m", "intensity", "confidence", "truth_ids"):
                remote_array, local_array = getattr(remote, field), getattr(local, field)
                assert remote_array.dtype == local_array.dtype, field
                assert np.array_equal(remote_array, local_array, equal_nan=True), field


def test_frames_handed_out_are_copies_that_the_next_frame_leaves_alone(config, station):
    pose = sensor_transforms(config)["left"]
    first = station.frame("left", pose, seq=1, timestamp_s=station.start_s)
    kept = first.xyz_m.copy()
    station.frame("left", pose, seq=2, timestamp_s=station.start_s)
    assert np.array_equal(first.xyz_m, kept, equal_nan=True)


def test_a_strike_through_the_station_breaks_the_rock_every_sensor_sees(config):
    poses = sensor_transforms(config)
    station = SimStation(config)
    try:
        target = next(rock for rock in station.truth_rocks() if rock.oversize)
        before = {name: station.frame(name, pose, seq=0, timestamp_s=station.start_s)
                  for name, pose in poses.items()}
        assert any(target.id in frame.truth_ids for frame in before.values())
        version = station.version
        assert station.break_rock_near(np.r_[target.centroid_m[:2], target.bounds_m[1, 2]])
        assert not station.break_rock_near(np.array([50.0, 50.0, 0.0]))
        assert target.id not in {rock.id for rock in station.truth_rocks()}
        for name, pose in poses.items():
            frame = station.frame(name, pose, seq=1, timestamp_s=station.start_s)
            assert target.id not in frame.truth_ids
        assert station.version == version + 1
    finally:
        station.close()


def test_new_loads_come_on_the_station_clock_and_reach_the_frames(config):
    """The physics process dumps loads by itself (no frame asks for them), below the
    cameras' priority, and the render process shows them."""
    often = config.model_copy(update={"sim": config.sim.model_copy(  # seed 9: a load adds
        update={"load_interval_s": 0.5, "rocks": (2, 12), "seed": 9})})   # (test_sim_world)
    station = SimStation(often)
    try:
        pose = sensor_transforms(config)["left"]
        first = station.frame("left", pose, seq=0, timestamp_s=station.start_s)
        before = {rock.id for rock in station.truth_rocks()}
        deadline = time.monotonic() + 30.0
        while station.version == 0 and time.monotonic() < deadline:
            station.frame("left", pose, seq=1, timestamp_s=0.0)  # the version comes with it
            time.sleep(0.1)
        assert station.version > 0
        after = {rock.id for rock in station.truth_rocks()}
        assert after - before  # new rocks, not only fewer
        latest = station.frame("left", pose, seq=0, timestamp_s=station.start_s)
        assert not np.array_equal(latest.truth_ids, first.truth_ids)
        assert set(np.unique(latest.truth_ids)) - {-1} <= after
        physics = station._physics  # noqa: SLF001 - its priority is the point
        lowest = niceness(physics.pid)
        # below the render child, or both at 19, the lowest there is (a suite run at nice
        # 15 puts the render child there too)
        assert lowest > niceness(station._process.pid) or lowest == 19  # noqa: SLF001
        # its exit on end of file is pinned below, not the machine's load: at 19 beside
        # other work a load's dump can outlast the close's wait (then SIGTERM ends it)
        with contextlib.suppress(PermissionError):  # not root: the niceness it was given
            os.setpriority(os.PRIO_PROCESS, physics.pid, os.getpriority(os.PRIO_PROCESS, 0))
    finally:
        station.close()
    assert station._physics.exitcode == 0  # noqa: SLF001


def test_a_station_that_died_is_a_disconnected_sensor(config):
    context = SensorContext()
    sensor = create_sensor("left", config, context)
    station = shared_world(config, context)
    try:
        sensor.open()
        assert sensor.read(2.0).xyz_m is not None
        station._process.kill()  # noqa: SLF001 - the child dies as a process can
        station._process.join(5.0)  # noqa: SLF001
        with pytest.raises(SensorDisconnected, match="simulated station process ended"):
            sensor.read(2.0)
    finally:
        station.close()


def test_close_ends_the_child_and_frees_the_frame_buffers(config):
    station = SimStation(config)
    station.frame("left", sensor_transforms(config)["left"], seq=0, timestamp_s=0.0)
    names = [buffer.name for buffer in station._buffers.values()]  # noqa: SLF001
    process = station._process  # noqa: SLF001
    station.close()
    assert not process.is_alive() and process.exitcode == 0
    for name in names:
        with pytest.raises(FileNotFoundError):
            SharedMemory(name=name)
    with pytest.raises(SensorDisconnected):
        station.frame("left", sensor_transforms(config)["left"], seq=1, timestamp_s=0.0)


def test_the_service_stops_its_simulated_station(config):
    free_port = config.model_copy(update={
        "metrics": config.metrics.model_copy(update={"port": 0}),
        "ui": config.ui.model_copy(update={"port": 0})})
    app = App(free_port, environ={})
    app.start()
    try:
        assert app.first_set_done.wait(30.0)
        station = shared_world(app.config, app.context)
        assert isinstance(station, SimStation)
        # the simulated boom strikes the simulated world, through the simulator's own hook
        assert app.controller._on_strike == station.break_rock_near  # noqa: SLF001
        process = station._process  # noqa: SLF001
        assert process.is_alive()
    finally:
        app.stop()
    deadline = time.monotonic() + 10.0
    while process.is_alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not process.is_alive()
    assert not app.context.holds(WORLD_KEY)


def test_the_child_ignores_a_terminal_interrupt_and_ends_when_closed(config):
    station = SimStation(config)
    pose = sensor_transforms(config)["left"]
    station.frame("left", pose, seq=0, timestamp_s=0.0)
    process = station._process  # noqa: SLF001
    os.kill(process.pid, signal.SIGINT)  # a Ctrl-C reaches the group
    time.sleep(0.3)
    assert process.is_alive()
    assert station.frame("left", pose, seq=1, timestamp_s=0.0).xyz_m is not None
    station.close()
    assert process.exitcode == 0


def _handles_sigterm(pid: int) -> bool:
    """Whether the process has a SIGTERM handler of its own (a child past its imports)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


def test_after_a_sigterm_the_children_serve_out_the_grace_then_end_unclosed(config):
    """systemd's stop signals the whole group, multiprocessing's exit handler terminates
    the children of a station never closed: both end, and no sooner than the grace that
    gives a stopping service the time to close its station first (a lower bound: a
    loaded machine can only make it longer)."""
    station = SimStation(config)
    try:
        station.frame("left", sensor_transforms(config)["left"], seq=0, timestamp_s=0.0)
        children = (station._process, station._physics)  # noqa: SLF001
        # the physics child may still be importing: a SIGTERM then would be the default's
        deadline_s = time.monotonic() + 120.0
        while not all(_handles_sigterm(child.pid) for child in children) and (
                time.monotonic() < deadline_s):
            time.sleep(0.1)
        signalled_s = time.monotonic()
        for child in children:
            os.kill(child.pid, signal.SIGTERM)
        ends = {station._process: {-GRACE_SIGNAL},  # noqa: SLF001
                # or at end of file on its pipe, when the render child went first
                station._physics: {-GRACE_SIGNAL, 0}}  # noqa: SLF001
        for child in children:
            child.join(120.0)  # generous: children at nice 19 on a loaded machine
            assert child.exitcode in ends[child], child.name
            assert time.monotonic() - signalled_s >= TERM_GRACE_S, child.name
    finally:
        station.close()


def test_the_children_end_when_their_parent_is_killed(tmp_path):
    script = ("import sys, time\n"
              "from drivers.sim.station import SimStation\n"
              "from edge.config import load_config\n"
              "station = SimStation(load_config())\n"
              "print(station._process.pid, station._physics.pid, flush=True)\n"
              "time.sleep(600)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        children = [int(pid) for pid in parent.stdout.readline().split()]
        assert len(children) == 2
    finally:
        parent.kill()
        parent.wait(30.0)
    deadline_s = time.monotonic() + 30.0
    while (alive := [pid for pid in children if _running(pid)]) and (
            time.monotonic() < deadline_s):
        time.sleep(0.1)
    assert not alive


def _stopped_within(pid: int, wait_s: float) -> bool:
    """Whether every thread of `pid` is stopped (state T) within `wait_s`: a group stop
    reaches each thread of a process on its own way back to user space."""
    deadline_s = time.monotonic() + wait_s
    while True:
        states = [(task / "stat").read_text().rsplit(")", 1)[1].split()[0]
                  for task in Path(f"/proc/{pid}/task").iterdir()]
        if all(state in "Tt" for state in states) or time.monotonic() >= deadline_s:
            return all(state in "Tt" for state in states)
        time.sleep(0.01)


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_a_child_that_does_not_answer_is_a_timeout_and_its_late_answer_is_passed_over(
        config, monkeypatch):
    """On a station of its own: on the module's, beside two CPU-bound processes, the
    stopped child's frame came back once (not understood); this pins the timeout."""
    station = SimStation(config)
    try:
        pose = sensor_transforms(config)["left"]
        first = station.frame("left", pose, seq=0, timestamp_s=0.0)
        # short only for the stopped child: a loaded machine's first frame takes longer
        monkeypatch.setattr(station_module, "REPLY_TIMEOUT_S", 0.5)
        process = station._process  # noqa: SLF001
        os.kill(process.pid, signal.SIGSTOP)
        try:
            assert _stopped_within(process.pid, 30.0), "the child's threads did not stop"
            with pytest.raises(FrameTimeout, match="did not answer"):
                station.frame("left", pose, seq=1, timestamp_s=0.0)
            assert _stopped_within(process.pid, 0.0), "the child was resumed meanwhile"
        finally:
            os.kill(process.pid, signal.SIGCONT)
            monkeypatch.undo()
        later = station.frame("left", pose, seq=0, timestamp_s=0.0)  # the same frame again
        assert np.array_equal(later.xyz_m, first.xyz_m, equal_nan=True)
        assert station.truth_rocks()  # the control pipe is in step too
    finally:
        station.close()
