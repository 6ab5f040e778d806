"""ROS-diagnostics-style checks: frequency, staleness, temperature."""

from __future__ import annotations

from edge.health.checks import (
    FrequencyCheck,
    Level,
    TimestampCheck,
    temperature_check,
    worst,
)


def test_frequency_check_is_ok_at_the_expected_rate() -> None:
    check = FrequencyCheck("frames", min_hz=10.0, window_s=1.0)
    for i in range(10):
        check.tick(100.0 + i * 0.1)
    assert check.result(100.95).level == Level.OK


def test_frequency_check_warns_below_the_minimum_rate() -> None:
    check = FrequencyCheck("frames", min_hz=10.0, window_s=1.0)
    for i in range(4):
        check.tick(100.0 + i * 0.25)
    result = check.result(100.8)
    assert result.level == Level.WARN
    assert "below" in result.message


def test_frequency_check_errors_when_events_stop() -> None:
    check = FrequencyCheck("frames", min_hz=10.0, window_s=1.0)
    check.tick(100.0)
    assert check.result(102.0).level == Level.ERROR


def test_timestamp_check_goes_warn_then_error_as_it_ages() -> None:
    check = TimestampCheck("sensor left", error_s=1.0)
    check.update(50.0)
    assert check.result(50.2).level == Level.OK
    assert check.result(50.7).level == Level.WARN
    assert check.result(51.5).level == Level.ERROR


def test_timestamp_check_never_updated_is_an_error() -> None:
    assert TimestampCheck("stage sync", error_s=1.0).result(0.0).message == "never seen"


def test_timestamp_check_ignores_an_older_stamp() -> None:
    check = TimestampCheck("x", error_s=1.0)
    check.update(10.0)
    check.update(5.0)
    assert check.last_s == 10.0


def test_blaze_temperature_states_map_to_levels() -> None:
    assert temperature_check("left", "Ok").level == Level.OK
    assert temperature_check("left", "Critical").level == Level.WARN
    assert temperature_check("left", "Error").level == Level.ERROR
    assert temperature_check("left", None).level == Level.OK
    assert temperature_check("left", "Melting").level == Level.WARN


def test_worst_picks_the_most_severe_result() -> None:
    results = [temperature_check("a", "Ok"), temperature_check("b", "Error")]
    assert worst(results) == Level.ERROR
    assert worst([]) == Level.OK
