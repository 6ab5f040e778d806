"""The live page in a real browser (Debian's headless Chromium through its ChromeDriver),
served by a running service on the simulator."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from browser_support import have_chromium, open_chromium
from service_support import LOSS_TOLERANT, PATIENT_S, STARTUP_S, service_config, wait_for
from ui_support import check_schema, get

from edge.service.app import App
from edge.ui.live import LiveView
from edge.ui.server import OperatorServer

SCREENSHOTS = Path(__file__).resolve().parent.parent / "out" / "screenshots"

pytestmark = pytest.mark.skipif(not have_chromium(),
                                reason="Debian's chromium and chromium-driver are not installed")


@pytest.fixture(scope="module")
def service(tmp_path_factory) -> Iterator[App]:
    """One service for the module's tests. Its registration residual, whose worker process
    starts with the first one, waits past the module's end: started inside a test (on a
    loaded machine the module outlasts the default 60-s interval) the worker was a child
    born in that test and alive after it, which the conftest fails."""
    config = service_config(tmp_path_factory.mktemp("ui"), LOSS_TOLERANT)
    config = config.model_copy(update={"metrics": config.metrics.model_copy(
        update={"registration_interval_s": 86400.0})})
    app = App(config, environ={})
    app.start()
    try:
        assert app.first_set_done.wait(STARTUP_S), f"no frame set within {STARTUP_S:.0f} s"
        wait_for(lambda: app.last_plan is not None and len(app.last_plan.rocks) > 0,
                 PATIENT_S, "a plan with rocks")
        yield app
    finally:
        app.stop()


@pytest.fixture
def browser(tmp_path) -> Iterator[object]:
    driver = open_chromium(tmp_path / "chromium", console_log=True)
    try:
        yield driver
    finally:
        driver.quit()


def _page_counts(driver) -> tuple[str | None, int, int]:
    return tuple(driver.execute_script(
        "return [document.body.dataset.frameId || null,"
        " document.querySelectorAll('#overlay .rock').length,"
        " document.querySelectorAll('#overlay .target').length]"))


def _console_errors(driver) -> list[str]:
    return [entry["message"] for entry in driver.get_log("browser")
            if entry["level"] == "SEVERE"]


def test_the_running_service_serves_the_page_and_api_bodies_of_the_documented_schema(
        service: App) -> None:
    url = f"http://127.0.0.1:{service.ui.port}"
    status, page = get(url + "/")
    assert status == 200 and b'id="overlay"' in page
    wait_for(lambda: json.loads(get(url + "/api/health")[1])["state"] in ("OK", "DEGRADED"),
             30.0, "the service seeing")
    plan = json.loads(get(url + "/api/plan")[1])
    health = json.loads(get(url + "/api/health")[1])
    check_schema("plan", plan)
    check_schema("health", health)
    assert plan["rocks"]
    assert {check["name"] for check in health["checks"]} >= {
        "sensor left", "sensor right rate", "stage perception", "boom controller",
        "black box"}


def test_the_page_shows_the_plan_updates_with_it_and_logs_no_console_error(
        service: App, browser) -> None:
    # The service's own plans, frozen in a view of the test's: the page must show exactly
    # what /api/plan says, then follow when the next plan arrives.
    first_cloud, first_plan = service.worker.last_cloud, service.last_plan
    view = LiveView(service.config.site.grate, service.config.ui.resolution_m)
    view.update(first_cloud.points_m, first_plan, first_plan.timestamp_s)
    server = OperatorServer("127.0.0.1", 0, "", view, service.health, service.snapshot)
    server.start()
    try:
        url = f"http://127.0.0.1:{server.port}"
        browser.get(url + "/")
        api = json.loads(get(url + "/api/plan")[1])
        expected = (str(api["frame_id"]), len(api["rocks"]), len(api["targets"]))
        wait_for(lambda: _page_counts(browser) == expected, 20.0,
                 f"the page showing {expected}")
        wait_for(lambda: browser.find_element("id", "state").text in ("OK", "DEGRADED"), 20.0,
                 "the state on the page")
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        browser.save_screenshot(str(SCREENSHOTS / "operator-page.png"))

        wait_for(lambda: service.last_plan.frame_set_id != first_plan.frame_set_id, 20.0,
                 "the service's next plan")
        later_plan, later_cloud = service.last_plan, service.worker.last_cloud
        view.update(later_cloud.points_m, later_plan, later_plan.timestamp_s)
        api = json.loads(get(url + "/api/plan")[1])
        expected = (str(api["frame_id"]), len(api["rocks"]), len(api["targets"]))
        assert expected[0] == str(later_plan.frame_set_id)
        wait_for(lambda: _page_counts(browser) == expected, 20.0,
                 f"the page following to {expected}")
        time.sleep(1.0)  # a few more refreshes, for errors they might log
        assert _console_errors(browser) == []
    finally:
        server.close()


def test_the_exit_summary_states_the_metrics_own_counts(service: App) -> None:
    wait_for(lambda: service.record.latency_quantiles_s() is not None, PATIENT_S, "a plan")
    registry = service.metrics.registry

    def counts() -> tuple[int, int]:
        return (int(registry.get_sample_value("rockbreaker_frame_sets_total")),
                int(registry.get_sample_value("rockbreaker_frame_sets_processed_total")))

    before = counts()
    summary = "\n".join(service.summary(12.0))
    after = counts()
    formed, processed = (int(n) for n in re.findall(
        r"(\d+) frame sets formed, (\d+) processed", summary)[0])
    # the service runs on: the summary's counts lie between a scrape before and one after
    assert before[0] <= formed <= after[0] and before[1] <= processed <= after[1]
    assert processed > 0
    assert "frame to plan: p50" in summary and "states: BOOT at" in summary
    assert f"operator page: http://127.0.0.1:{service.ui.port}/" in summary
