"""The Prometheus exposition: names, zero-initialised series, promtool-clean."""

from __future__ import annotations

import math
import subprocess
import urllib.request

import pytest

from edge.metrics import DRIVER_COUNTERS, DRIVER_GAUGES, DROP_REASONS, Metrics
from edge.model import ServiceState


def scrape(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        return response.read().decode()


def promtool_check_metrics(text: str) -> subprocess.CompletedProcess:
    return subprocess.run(["promtool", "check", "metrics"], input=text, capture_output=True,
                          text=True, check=False)


@pytest.fixture
def served():
    metrics = Metrics(["left", "right"], ["perception"])
    metrics.add_boomlink(lambda: {"frames_sent": {"EDGE_STATUS": 12, "EDGE_TARGET": 3},
                                  "can_errors": {"send": 1}, "rx_rejects": {"crc": 2},
                                  "controller_timeouts": 1})
    port = metrics.serve("127.0.0.1", 0)
    yield metrics, port
    metrics.close()


def test_port_zero_binds_a_free_port_on_localhost(served) -> None:
    _, port = served
    assert port > 0
    assert "rockbreaker_frames_total" in scrape(port)


def test_every_sensor_and_drop_reason_exists_at_zero_before_any_event(served) -> None:
    _, port = served
    text = scrape(port)
    for sensor in ("left", "right"):
        for reason in DROP_REASONS:
            assert (f'rockbreaker_frames_dropped_total{{reason="{reason}",sensor="{sensor}"}} 0.0'
                    in text)
        assert f'rockbreaker_sensor_reconnects_total{{sensor="{sensor}"}} 0.0' in text
        assert f'rockbreaker_frames_total{{sensor="{sensor}"}} 0.0' in text


def test_every_sensor_has_every_driver_series_before_its_first_stats(served) -> None:
    metrics, port = served
    text = scrape(port)
    for sensor in ("left", "right"):
        for name, _, _ in DRIVER_COUNTERS:
            assert f'{name}_total{{sensor="{sensor}"}} 0.0' in text
        for name, _, _ in DRIVER_GAUGES:
            assert f'{name}{{sensor="{sensor}"}} NaN' in text


def test_driver_stats_are_exported_under_the_common_names(served) -> None:
    metrics, _ = served
    # a GenICam device after one loss and recovery, and the simulator's own key names
    metrics.driver_stats.update("left", {"reconnects": 2, "lost": 1, "incomplete": 7,
                                         "connected": True, "last_frame_id": 4711,
                                         "timeout": 3})
    metrics.driver_stats.update("right", {"disconnects": 1, "last_frame_id": None})
    value = metrics.registry.get_sample_value
    assert value("rockbreaker_sensor_device_recreations_total", {"sensor": "left"}) == 2
    assert value("rockbreaker_sensor_device_losses_total", {"sensor": "left"}) == 1
    assert value("rockbreaker_sensor_incomplete_buffers_total", {"sensor": "left"}) == 7
    assert value("rockbreaker_sensor_device_connected", {"sensor": "left"}) == 1
    assert value("rockbreaker_sensor_device_frame_id", {"sensor": "left"}) == 4711
    assert value("rockbreaker_sensor_device_losses_total", {"sensor": "right"}) == 1
    assert value("rockbreaker_sensor_device_recreations_total", {"sensor": "right"}) == 0
    assert math.isnan(value("rockbreaker_sensor_device_frame_id", {"sensor": "right"}))
    assert math.isnan(value("rockbreaker_sensor_device_connected", {"sensor": "right"}))


def test_exposition_passes_promtool_check_metrics(served) -> None:
    metrics, port = served
    metrics.drop("left", "timeout")
    metrics.driver_stats.update("left", {"reconnects": 1, "lost": 1, "connected": False,
                                         "last_frame_id": 12})
    metrics.latency.labels("total").observe(0.04)
    result = promtool_check_metrics(scrape(port))
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip() == "" and result.stderr.strip() == ""


def test_state_is_one_hot_and_coded(served) -> None:
    metrics, port = served
    metrics.set_state(ServiceState.BLIND)
    text = scrape(port)
    assert 'rockbreaker_state{state="BLIND"} 1.0' in text
    assert 'rockbreaker_state{state="OK"} 0.0' in text
    assert "rockbreaker_state_code 3.0" in text


def test_boom_link_counters_are_read_at_scrape_time(served) -> None:
    _, port = served
    text = scrape(port)
    assert 'rockbreaker_can_rx_rejects_total{reason="crc"} 2.0' in text
    assert 'rockbreaker_can_errors_total{kind="send"} 1.0' in text
    assert "rockbreaker_controller_timeouts_total 1.0" in text


def test_an_unknown_drop_reason_is_a_bug_not_a_new_series() -> None:
    with pytest.raises(ValueError, match="unknown drop reason"):
        Metrics(["left"]).drop("left", "cosmic_ray")
