"""Device buffer timestamps mapped onto host time, for every camera driver.

A module of its own, without the harvesters import: the mapping is pure arithmetic
on (device ticks, arrival time) pairs, tested on fake time.
"""

from __future__ import annotations


class DeviceClock:
    """Maps a device's buffer timestamps (ns) onto host time.monotonic().

    A buffer's arrival on the host is its device time plus transfer and queueing
    delay, which is never negative and at its least for the buffer fetched first
    after an idle wait. The offset is the running minimum of (arrival - device
    time), allowed to creep up by `drift` s/s so that a device clock running
    slow against the host is followed. A frame's time is then its device time
    plus that offset: when the camera took it, not when we got round to fetching
    it. Devices without timestamps (ticks 0) get their arrival time.
    """

    def __init__(self, drift: float = 1e-4) -> None:
        self._drift = drift
        self._offset_s: float | None = None
        self._last_arrival_s = 0.0

    def reset(self) -> None:
        """Forget the offset (a re-created device may have restarted its clock)."""
        self._offset_s = None

    def host_time_s(self, device_ns: int, arrival_s: float) -> float:
        if device_ns <= 0:
            return arrival_s
        device_s = device_ns * 1e-9
        sample = arrival_s - device_s
        if self._offset_s is None:
            self._offset_s = sample
        else:
            aged = self._offset_s + self._drift * max(arrival_s - self._last_arrival_s, 0.0)
            self._offset_s = min(aged, sample)
        self._last_arrival_s = arrival_s
        return min(device_s + self._offset_s, arrival_s)
