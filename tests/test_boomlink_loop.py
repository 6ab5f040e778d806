"""The whole boom loop over the virtual bus: BoomLink <-> SimBoomController, plan -> ack ->
strike callback (world point) -> park -> ready again only for a newer frame set."""

from __future__ import annotations

import time

import numpy as np
import pytest
from boomlink_support import make_config, make_plan, wait_for

from edge.boomlink import BoomLink, SimBoomController
from edge.model import ServiceState

FAST_BOOM = {"strike_delay_s": 0.4, "strike_s": 0.15}


def _run_loop(config, points):
    struck: list[np.ndarray] = []
    controller = SimBoomController(config, struck.append)
    link = BoomLink(config, ["left", "right"])
    controller.start()
    link.start()
    try:
        link.set_status(ServiceState.OK, {"left": True, "right": True}, False)
        assert wait_for(lambda: link.ready_for_plan(time.monotonic()))
        taken_s = time.monotonic()
        plan_id = link.offer_plan(make_plan(points, timestamp_s=taken_s))
        assert plan_id == 1
        assert wait_for(lambda: link.stats()["plan_acked"])
        assert wait_for(lambda: link.stats()["boom_state"] in ("MOVING", "STRIKING"))
        assert link.stats()["boom_in_view"]
        assert not link.ready_for_plan(time.monotonic())
        assert link.offer_plan(make_plan(points)) is None
        assert wait_for(lambda: len(struck) == 1)
        assert wait_for(lambda: link.stats()["boom_state"] == "PARKED"
                        and not link.stats()["boom_in_view"])
        assert not link.ready_for_plan(taken_s)
        assert link.offer_plan(make_plan(points, timestamp_s=taken_s)) is None
        assert link.ready_for_plan(time.monotonic())
        assert link.offer_plan(make_plan(points, frame_set_id=2)) == 2  # same rock, new plan
        assert wait_for(lambda: link.stats()["plan_acked"])
        stats = link.stats()
        assert sum(stats["rx_rejects"].values()) == 0
        assert sum(controller.rejects.values()) == 0
        return struck[0], stats
    finally:
        link.stop()
        controller.stop()


def test_plan_is_acked_struck_at_the_first_target_and_the_boom_parks():
    config = make_config(boom_sim=FAST_BOOM)
    point, stats = _run_loop(config, [(0.4, -0.3, 0.25), (1.0, 1.0, 0.1)])
    assert point == pytest.approx([0.4, -0.3, 0.25], abs=1e-3)
    assert stats["plans_acked"] == 2
    assert stats["controller_alive"]


def test_boom_frame_targets_are_struck_at_the_world_point():
    angle = np.deg2rad(30)
    world_to_boom = [[np.cos(angle), -np.sin(angle), 0.0, 3.0],
                     [np.sin(angle), np.cos(angle), 0.0, -2.0],
                     [0.0, 0.0, 1.0, 1.5], [0.0, 0.0, 0.0, 1.0]]
    config = make_config({"target_frame": "boom", "boom_transform": world_to_boom},
                         boom_sim=FAST_BOOM)
    point, _ = _run_loop(config, [(-0.7, 0.6, 0.3)])
    assert point == pytest.approx([-0.7, 0.6, 0.3], abs=2e-3)


def test_controller_accepts_only_a_plan_that_edge_status_names_while_the_service_sees():
    config = make_config(boom_sim=FAST_BOOM)
    controller = SimBoomController(config, lambda point: None)
    link = BoomLink(config, ["left"])
    controller.start()
    link.start()
    try:
        link.set_status(ServiceState.DEGRADED, {"left": True}, True)
        assert wait_for(lambda: link.ready_for_plan(time.monotonic()))
        assert link.offer_plan(make_plan([])) == 1
        assert wait_for(lambda: link.stats()["plan_acked"])
        assert controller.status().accepted_plan_id == 1
        assert not controller.strikes  # nothing to break: acknowledged, boom stays parked
        assert link.stats()["boom_state"] == "PARKED"
    finally:
        link.stop()
        controller.stop()


def test_a_slow_scene_keeps_boom_status_flowing_and_the_boom_parks_after_it_returns():
    config = make_config({"controller_timeout_s": 0.3}, boom_sim=FAST_BOOM)
    returned = []

    def slow_break(point_m: np.ndarray) -> None:
        time.sleep(0.6)  # a scene rebuilding its geometry
        returned.append(time.monotonic())

    controller = SimBoomController(config, slow_break)
    link = BoomLink(config, ["left"])
    controller.start()
    link.start()
    try:
        link.set_status(ServiceState.OK, {"left": True}, False)
        assert wait_for(lambda: link.ready_for_plan(time.monotonic()))
        assert link.offer_plan(make_plan([(0.1, 0.2, 0.3)])) == 1
        assert wait_for(lambda: link.stats()["boom_state"] == "STRIKING")
        assert wait_for(lambda: link.stats()["boom_state"] == "PARKED")
        parked_s = time.monotonic()
        assert returned and returned[0] <= parked_s
        assert link.stats()["controller_timeouts"] == 0
        assert controller.strikes and controller.strikes[0] == pytest.approx([0.1, 0.2, 0.3])
    finally:
        link.stop()
        controller.stop()
