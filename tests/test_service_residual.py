"""The registration residual's worker process: the same figure as computed in-process,
at idle priority, never waited for past its time or a stop, replaced after an overrun."""

from __future__ import annotations

import dataclasses
import logging
import os
import threading
import time

import numpy as np
import pytest
from process_support import niceness, spawned_children

from calibration.check import registration_rmse_m
from drivers.sim.world import SimWorld, sim_pose
from edge.config import load_config
from edge.model import FrameSet
from edge.service.residual import NICENESS, ResidualWorker

#: long enough for a cold worker (spawn, Open3D import) on a loaded 2-core machine
PATIENT_S = 60.0


@pytest.fixture(scope="module")
def scene() -> tuple[FrameSet, dict[str, np.ndarray]]:
    """A frame set of the default station's two sensors and their true poses."""
    config = load_config()
    world = SimWorld(config)
    transforms = {name: sim_pose(config, name) for name in ("left", "right")}
    frames = {name: world.render(name, pose, seq=1, timestamp_s=0.0)
              for name, pose in transforms.items()}
    return FrameSet(1, frames), transforms


@pytest.fixture
def worker():
    residual = ResidualWorker()
    yield residual
    residual.close()


def _niceness_of_workers() -> list[int]:
    return [niceness(child) for child in spawned_children(os.getpid())]


def test_worker_gives_the_in_process_residual_from_an_idle_priority_process(scene, worker):
    frame_set, transforms = scene
    rmse = worker.rmse_m(frame_set, transforms, timeout_s=PATIENT_S, halt=threading.Event())
    assert rmse is not None
    assert rmse == registration_rmse_m(frame_set, transforms)
    assert _niceness_of_workers() == [NICENESS]


def test_an_overrunning_worker_is_replaced_and_the_next_residual_arrives(scene, worker,
                                                                          caplog):
    frame_set, transforms = scene
    with caplog.at_level(logging.WARNING, logger="edge.service.residual"):
        # no cold worker answers within no time at all
        assert worker.rmse_m(frame_set, transforms, timeout_s=0.0,
                             halt=threading.Event()) is None
    assert "no answer from the worker process" in caplog.text
    assert worker.rmse_m(frame_set, transforms, timeout_s=PATIENT_S,
                         halt=threading.Event()) == registration_rmse_m(frame_set, transforms)


def test_a_stop_ends_the_wait_at_once(scene, worker):
    frame_set, transforms = scene
    halt = threading.Event()
    halt.set()
    start_s = time.monotonic()
    assert worker.rmse_m(frame_set, transforms, timeout_s=PATIENT_S, halt=halt) is None
    assert time.monotonic() - start_s < 1.0


def test_one_sensor_has_no_residual_and_starts_no_worker(scene, worker):
    frame_set, transforms = scene
    alone = FrameSet(1, {"left": frame_set.frames["left"]})
    assert worker.rmse_m(alone, transforms, timeout_s=PATIENT_S,
                         halt=threading.Event()) is None
    assert _niceness_of_workers() == []


def test_a_close_from_another_thread_ends_a_request_in_flight_with_none(scene, worker):
    frame_set, transforms = scene
    # clouds far larger than a pipe's buffer: the cold worker is still starting, so the
    # request is blocked in sending them when the service's stop closes the worker
    heavy = FrameSet(1, {name: dataclasses.replace(frame, xyz_m=np.tile(frame.xyz_m, (8, 1, 1)))
                         for name, frame in frame_set.frames.items()})
    outcome: list[object] = []

    def request() -> None:
        try:
            outcome.append(worker.rmse_m(heavy, transforms, timeout_s=PATIENT_S,
                                         halt=halt))
        except Exception as exc:  # what the service's registration loop would log
            outcome.append(exc)

    halt = threading.Event()
    thread = threading.Thread(target=request)
    thread.start()
    time.sleep(0.2)
    halt.set()
    worker.close()
    thread.join(PATIENT_S)
    assert outcome == [None]
