"""DeviceClock: device buffer timestamps mapped onto host time.monotonic()."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.device_clock import DeviceClock

PERIOD_S = 0.05
BOOT_S = 1000.0  # the host's monotonic time when the device clock read 0


def test_queued_buffers_keep_their_exposure_spacing_not_their_fetch_time():
    clock = DeviceClock()
    # the first buffer is fetched as it arrives (2 ms transfer); the next three sat in the
    # queue and were all fetched at once, 0.3 s later
    first = clock.host_time_s(int(1.0e9), BOOT_S + 1.0 + 0.002)
    queued = [
        clock.host_time_s(int((1.0 + k * PERIOD_S) * 1e9), BOOT_S + 1.3 + 0.0001 * k)
        for k in (1, 2, 3)
    ]
    assert first == pytest.approx(BOOT_S + 1.002)
    assert queued == pytest.approx([BOOT_S + 1.002 + k * PERIOD_S for k in (1, 2, 3)])


def test_a_later_buffer_with_less_delay_lowers_the_offset():
    clock = DeviceClock()
    clock.host_time_s(int(1.0e9), BOOT_S + 1.010)  # 10 ms late
    assert clock.host_time_s(int(1.05e9), BOOT_S + 1.052) == pytest.approx(BOOT_S + 1.052)


def test_a_device_without_timestamps_is_stamped_at_arrival():
    clock = DeviceClock()
    assert clock.host_time_s(0, 42.5) == 42.5


def test_a_device_clock_running_slow_is_followed():
    clock = DeviceClock(drift=1e-4)
    delay_s = 0.002
    for k in range(2000):  # 100 s at 20 fps, device 50 ppm slow
        host_s = BOOT_S + k * PERIOD_S
        device_ns = int(k * PERIOD_S * (1 - 50e-6) * 1e9)
        stamped = clock.host_time_s(device_ns, host_s + delay_s)
    assert stamped == pytest.approx(host_s + delay_s, abs=0.001)


def test_reset_forgets_a_device_clock_that_restarted():
    clock = DeviceClock()
    clock.host_time_s(int(500e9), BOOT_S + 500.001)
    clock.reset()
    assert clock.host_time_s(int(0.1e9), BOOT_S + 600.0) == pytest.approx(BOOT_S + 600.0)


@given(st.lists(st.tuples(st.integers(1, 10**12), st.floats(0.0, 1.0)), min_size=1, max_size=50))
def test_a_frame_is_never_stamped_after_it_arrived(samples):
    clock = DeviceClock()
    arrival_s = 0.0
    for device_ns, wait_s in sorted(samples):
        arrival_s = max(arrival_s, device_ns * 1e-9) + wait_s
        assert clock.host_time_s(device_ns, arrival_s) <= arrival_s
