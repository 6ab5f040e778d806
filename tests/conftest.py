"""Session set-up shared by every test module, and the rule every test keeps: no child
process outlives it."""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from process_support import live_children

#: how long a test's children may take to end after it (a station's close, a killed
#: worker's reaping) on a loaded machine
CHILDREN_GRACE_S = 30.0


@pytest.fixture(scope="session", autouse=True)
def compiled_pipeline_loops() -> None:
    """Compile (or load) the pipeline's numba loops once, before any test runs: the
    service tests start `edge run` as a subprocess and time its first OK status, which
    must not include a first-ever compile (the on-disk cache makes later loads fast)."""
    from edge.config import load_config
    from edge.warm_up import warm_up

    warm_up(load_config())


@pytest.fixture(autouse=True)
def no_child_outlives_its_test() -> Iterator[None]:
    """Fails the test that leaves a child process running (a simulated station never
    closed, a worker never ended), and kills what it left: a leaked child at the end of
    the session kept multiprocessing's exit handler waiting for it."""
    before = set(live_children(os.getpid()))
    yield
    deadline_s = time.monotonic() + CHILDREN_GRACE_S
    while (left := {pid: command for pid, command in live_children(os.getpid()).items()
                    if pid not in before}) and time.monotonic() < deadline_s:
        time.sleep(0.1)
    if left:
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        pytest.fail(f"child processes outlived the test: {left}")


@pytest.fixture(scope="session")
def simulated_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One scene of `edge simulate` (seed 11, the default config): scene_0000.ply, its
    truth (.labels.npy, .json) and scene_0000/, both sensors' frames as a recording.
    Read by the command tests of several modules; a test that alters it works on a copy."""
    from edge.cli import main

    directory = tmp_path_factory.mktemp("simulated")
    assert main(["simulate", "--out", str(directory), "--scenes", "1", "--seed", "11"]) == 0
    return directory
