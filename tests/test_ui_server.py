"""The operator view's HTTP API: bodies against the documented schema, read-only, the
token rule for other addresses."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from ui_support import check_schema, get, two_rock_plan

from edge.config import ConfigError, GrateConfig, load_config
from edge.ui.live import LiveView
from edge.ui.server import OperatorServer, SnapshotUnavailable

HEALTH = {"state": "OK", "reason": "2 sensors up", "checks": [], "sensors": {}, "plan_age_s": 0.1,
          "link": {key: None for key in ("controller_alive", "controller_trust", "boom_state",
                                         "boom_in_view", "accepted_plan_id", "plan_id",
                                         "plan_acked",
                                         "plans_sent", "targets_sent", "link_fault")},
          "blackbox": None}


def _refuse(reason: str) -> str:
    raise SnapshotUnavailable("the black box is disabled")


@pytest.fixture
def served():
    view = LiveView(GrateConfig(), 0.01, clock=lambda: 1.5)
    server = OperatorServer("127.0.0.1", 0, "", view, lambda: dict(HEALTH), _refuse)
    server.start()
    try:
        yield view, f"http://127.0.0.1:{server.port}"
    finally:
        server.close()


def test_before_the_first_plan_the_plan_is_empty_and_the_view_unavailable(served) -> None:
    _, url = served
    status, body = get(url + "/api/plan")
    plan = json.loads(body)
    assert status == 200 and plan["frame_id"] is None and plan["rocks"] == []
    check_schema("plan", plan)
    assert get(url + "/api/view.png")[0] == 503


def test_the_plan_its_age_and_both_pictures_are_served(served) -> None:
    view, url = served
    points, plan = two_rock_plan()
    view.update(points, plan, frame_timestamp_s=1.0)
    body = json.loads(get(url + "/api/plan")[1])
    check_schema("plan", body)
    assert body["frame_id"] == 7 and body["age_s"] == 0.5
    assert len(body["rocks"]) == 2 and len(body["targets"]) == 1
    for layer in ("view", "height"):
        status, png = get(url + f"/api/view.png?layer={layer}")
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert status == 200 and image.shape == (600, 600, 3)
    assert get(url + "/api/view.png?layer=x")[0] == 400


def test_health_is_versioned_and_the_api_is_read_only(served) -> None:
    _, url = served
    body = json.loads(get(url + "/api/health")[1])
    check_schema("health", body)
    assert body["api"] == 1
    assert get(url + "/api/plan", method="PUT")[0] == 405
    assert get(url + "/api/plan", method="DELETE")[0] == 405
    assert get(url + "/api/plan", method="POST")[0] == 405
    status, refused = get(url + "/api/snapshot", method="POST")
    assert status == 503 and "disabled" in json.loads(refused)["error"]
    assert get(url + "/nowhere")[0] == 404


def test_another_address_requires_the_token_on_every_request() -> None:
    view = LiveView(GrateConfig(), 0.01)
    with pytest.raises(ValueError, match="requires a token"):
        OperatorServer("0.0.0.0", 0, "", view, lambda: dict(HEALTH), _refuse)
    server = OperatorServer("0.0.0.0", 0, "s3cret", view, lambda: dict(HEALTH), _refuse)
    server.start()
    try:
        url = f"http://127.0.0.1:{server.port}"
        for path in ("/", "/api/plan", "/api/health", "/api/view.png"):
            assert get(url + path)[0] == 401, path
        assert get(url + "/api/snapshot", method="POST")[0] == 401
        assert get(url + "/api/plan", {"Authorization": "Bearer wrong"})[0] == 401
        assert get(url + "/api/plan", {"Authorization": "Bearer s3cret"})[0] == 200
        assert get(url + "/?token=s3cret")[0] == 200
    finally:
        server.close()


def test_the_config_refuses_another_bind_address_without_a_token(tmp_path) -> None:
    site = tmp_path / "site.toml"
    site.write_text('[ui]\nbind = "0.0.0.0"\n')
    with pytest.raises(ConfigError, match=r"ui.*token"):
        load_config(site)
