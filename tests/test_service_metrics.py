"""The Prometheus exposition: names, zero-initialised series, promtool-clean."""

from __future__ import annotations

import subprocess
import urllib.request

import pytest

from edge.metrics import DROP_REASONS, Metrics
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


def test_exposition_passes_promtool_check_metrics(served) -> None:
    metrics, port = served
    metrics.drop("left", "timeout")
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
