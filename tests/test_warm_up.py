"""The start-up warm-up that loads the compiled pipeline loops."""

from __future__ import annotations

import sys
import threading

import pytest
from numba.core.registry import CPUDispatcher
from service_support import PassGate, RecordingLink

from edge.config import load_config
from edge.metrics import Metrics
from edge.model import FrameSet
from edge.perception import create_segmenter
from edge.perception.fusion import fuse
from edge.planning import make_plan
from edge.poses import sensor_transforms
from edge.service.heartbeat import Heartbeats
from edge.service.perception import PerceptionWorker
from edge.warm_up import (
    WORST_CASE_PIXELS,
    _dome_frame,
    _sensor_pose,
    _worst_case_frame_set,
    plan_worst_case,
    warm_up,
    worst_case_targets,
    worst_plan_input,
)

OFF_CENTRE = "[site.grate]\nx_range = [2.0, 5.0]\ny_range = [-4.0, -1.0]\ntop_z = 0.3\n"


@pytest.fixture(params=[None, OFF_CENTRE], ids=["default", "off-centre grate"])
def site_config(request, tmp_path):
    """The default config, and one whose grate lies away from the world origin."""
    if request.param is None:
        return load_config(None)
    path = tmp_path / "site.toml"
    path.write_text(request.param)
    return load_config(path)


def test_the_warm_up_dome_goes_all_the_way_to_one_target(site_config) -> None:
    # Every compiled loop, the planner's included, only runs on an oversize rock.
    config = site_config
    cloud = fuse(FrameSet(0, {"warm-up": _dome_frame(config)}),
                 {"warm-up": _sensor_pose(config)}, config)
    segmentation = create_segmenter(config).segment(cloud)
    assert len(segmentation.rocks) == 1
    assert len(make_plan(cloud, segmentation, config).targets) == 1


def test_the_worst_plan_releases_as_many_targets_as_one_plan_carries(site_config) -> None:
    # the planning thread's heap grows to its most at start, not with the day's
    # plan of the most oversize rocks
    config = site_config
    assert worst_case_targets() == 16  # the DBC's target Index 0-15
    cloud, segmentation = worst_plan_input(config, create_segmenter(config))
    assert len(segmentation.rocks) == worst_case_targets()
    assert plan_worst_case(config, cloud, segmentation) == worst_case_targets()


def test_the_service_plans_the_worst_plan_in_its_planning_thread_before_the_sensors(
        tmp_path, monkeypatch) -> None:
    from service_support import running, service_config

    from edge.service import app as service_app
    from edge.service.perception import PLANNING_STAGE

    planned: list[tuple[str, int, bool]] = []
    real = service_app.plan_worst_case

    def recorded(config, cloud, segmentation) -> int:
        targets = real(config, cloud, segmentation)
        planned.append((threading.current_thread().name, targets,
                        any(thread.is_alive() for thread in threading.enumerate()
                            if thread.name.startswith("acquire"))))
        return targets

    monkeypatch.setattr(service_app, "plan_worst_case", recorded)
    with running(service_config(tmp_path)):
        pass
    assert planned == [(PLANNING_STAGE, worst_case_targets(), False)]


def _compiled_signatures() -> dict[str, set[str]]:
    """Every numba dispatcher of the service's modules -> the signatures it holds."""
    return {f"{module_name}.{name}": {str(signature) for signature in value.signatures}
            for module_name, module in list(sys.modules.items())
            if module_name.startswith("edge.")
            for name, value in list(vars(module).items()) if isinstance(value, CPUDispatcher)}


def test_a_simulated_frame_set_after_the_warm_up_compiles_no_loop() -> None:
    # The service's path: crops on arrival, the dust score, fusion, the configured
    # segmenter on its threads, the planner. A compile there held a first plan 1-2 s.
    from drivers.sim import SimWorld
    from edge.health.dust import DustMonitor

    config = load_config()
    transforms = sensor_transforms(config)
    worker = PerceptionWorker(
        config=config, transforms=transforms, segmenter=create_segmenter(config),
        gate=PassGate(), link=RecordingLink(), metrics=Metrics(list(transforms)),
        heartbeats=Heartbeats(8.0), targets_allowed=lambda: True,
        on_processed=lambda frame_set, plan: None)
    dust = {name: DustMonitor(config, transform) for name, transform in transforms.items()}
    world = SimWorld(config, seed=5)  # a pile whose rocks' rims the planner looks at
    warm_up(config, segmenter=worker.segmenter)
    before = _compiled_signatures()
    buffers = worker.segmenter.workspace.capacity()
    try:
        frames = {name: world.render(name, transform, seq=0, timestamp_s=0.0)
                  for name, transform in transforms.items()}
    finally:
        world.close()
    for frame in frames.values():
        worker.crops.add(frame)
        dust[frame.sensor].update(frame)
    plan = worker.process(FrameSet(0, frames))
    assert plan.targets  # the planner ran on oversize rocks
    compiled = {name: sorted(signatures - before.get(name, set()))
                for name, signatures in _compiled_signatures().items()}
    assert {name: new for name, new in compiled.items() if new} == {}
    # the worst case reserved the segmenter's buffers: a real pile grows none of them
    assert worker.segmenter.workspace.capacity() == buffers


def test_the_worst_case_frame_set_is_every_pixel_inside_the_whole_crop() -> None:
    config = load_config()
    frame_set = _worst_case_frame_set(config)
    cloud = fuse(frame_set, dict.fromkeys(frame_set.frames, _sensor_pose(config)), config)
    width, height = WORST_CASE_PIXELS
    assert sorted(frame_set.frames) == sorted(config.sensors)
    assert len(cloud.points_m) == len(config.sensors) * width * height // 2  # stride 2
    grate = config.site.grate
    low, high = cloud.points_m.min(axis=0), cloud.points_m.max(axis=0)
    # the crop's whole height, within a bump
    assert low[2] < grate.top_z + 0.15
    assert high[2] > grate.top_z + config.fusion.max_height_m - 0.15
    assert high[0] - low[0] > 0.99 * (grate.x_range[1] - grate.x_range[0])
    assert high[1] - low[1] > 0.99 * (grate.y_range[1] - grate.y_range[0])


class _FakeClock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def test_progress_says_nothing_when_every_stage_loads_from_the_cache() -> None:
    from edge.warm_up import WarmUpProgress

    said: list[str] = []
    clock = _FakeClock()
    progress = WarmUpProgress(said.append, clock)
    for stage in ("fusion", "segmentation (geometric)", "planning"):
        progress.stage(stage)
        clock.now_s += 0.3
        progress.poll()
    assert said == []


def test_progress_names_the_compiling_stage_once_then_every_ten_seconds() -> None:
    from edge.warm_up import WarmUpProgress

    said: list[str] = []
    clock = _FakeClock()
    progress = WarmUpProgress(said.append, clock)
    progress.stage("fusion")
    clock.now_s += 0.5
    progress.stage("segmentation (geometric)")
    for _ in range(25):
        clock.now_s += 1.0
        progress.poll()
    assert len(said) == 3
    assert "first run after an install" in said[0] and "stage 2/4, segmentation" in said[0]
    assert said[1].startswith("still compiling: stage 2/4")
