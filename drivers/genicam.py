"""The one place that owns harvesters: producers, shared Harvesters, devices, fetch, recovery.

harvesters 1.4.3 has sharp edges this module hides from the drivers:
- `Harvester.update()` destroys EVERY acquirer of that Harvester, so all
  devices on one producer set share one `SharedHarvester` with a
  readers-writer lock (fetches share it, update/create take it exclusively)
  and a generation counter: a device whose acquirer was swept away by
  another device's recovery notices the new generation and re-creates.
- `fetch()` restarts its timer on every incomplete buffer, so a lossy link
  can block forever; we use `try_fetch()` under our own deadline and count
  incomplete buffers through the acquirer's INCOMPLETE_BUFFER callback.
- There is no disconnect event: a device is declared lost on fetch errors,
  an invalidated acquirer, or a failed access check after repeated timeouts,
  and recovered with destroy(), update(), create() under a capped backoff.
- A buffer never queued back starves acquisition: data is copied out and the
  buffer queued back inside `with buffer:` before anything else happens.
- Its wait for a buffer (GenTL EventGetData) holds the GIL, so we poll without
  waiting and sleep between polls instead.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from genicam.genapi import GenericException as GenApiError
from genicam.gentl import GenericException as GenTLError
from genicam.gentl import GenTLProducer
from harvesters.core import Harvester, ImageAcquirer

from drivers.base import FrameIncomplete, FrameTimeout, SensorDisconnected
from drivers.device_clock import DeviceClock
from drivers.pixel_formats import Part
from drivers.rwlock import ReadWriteLock
from edge.config import ConfigError

log = logging.getLogger(__name__)

GENTL_PATH_VARIABLE = "GENICAM_GENTL64_PATH"
#: GenTL DEVICE_ACCESS_STATUS values, for `edge devices` and the access check
ACCESS_STATUS = {
    0: "unknown",
    1: "readwrite",
    2: "readonly",
    3: "noaccess",
    4: "busy",
    5: "open_readwrite",
    6: "open_readonly",
}
_OPEN_READWRITE = 5


class NoProducerError(SensorDisconnected):
    """No GenTL producer (.cti) could be found or loaded; the message says where we looked."""


def find_producers(cti: str = "", environ: dict[str, str] | None = None) -> list[Path]:
    """GenTL producer files: `cti` (colon-separated files or directories), else the
    directories of GENICAM_GENTL64_PATH scanned for *.cti. Raises NoProducerError."""
    environ = dict(os.environ) if environ is None else environ
    source = f"--cti/cti {cti!r}" if cti else f"{GENTL_PATH_VARIABLE}"
    entries = cti if cti else environ.get(GENTL_PATH_VARIABLE, "")
    found: list[Path] = []
    for entry in filter(None, entries.split(os.pathsep)):
        path = Path(entry).expanduser()
        if path.is_dir():
            found.extend(sorted(path.glob("*.cti")))
        elif path.is_file():
            found.append(path)
        elif cti:
            raise NoProducerError(f"GenTL producer {path} (from {source}) does not exist")
    unique = list(dict.fromkeys(path.resolve() for path in found))
    if not unique:
        where = repr(entries) if entries else "unset"
        raise NoProducerError(f"no GenTL producer (.cti) found in {source} ({where})")
    return unique


def check_producer(path: Path) -> None:
    """Load and unload a producer once: harvesters skips one that fails to load with only
    a log line, which would look like a producer without devices."""
    producer = GenTLProducer.create_producer()
    try:
        producer.open(str(path))
    except GenTLError as exc:
        raise NoProducerError(f"GenTL producer {path} cannot be loaded: {exc}") from None
    producer.close()


def producers_for(name: str, cti: str) -> list[Path]:
    """find_producers() for `config.sensors[name]`: a missing producer is a site set-up
    error, reported at start-up as the config key to fix (the CLI exits 2)."""
    try:
        return find_producers(cti)
    except NoProducerError as exc:
        raise ConfigError(f"config key sensors.{name}.cti: {exc}") from None


class SharedHarvester:
    """One harvesters.Harvester per set of producer files, shared by every device on it."""

    _registry: dict[tuple[Path, ...], SharedHarvester] = {}
    _registry_lock = threading.Lock()

    def __init__(self, producers: tuple[Path, ...]) -> None:
        self.producers = producers
        for producer in producers:
            check_producer(producer)
        self.harvester = Harvester()
        try:
            for producer in producers:
                self.harvester.add_file(str(producer), check_existence=True)
            self.harvester.update()
        except (GenTLError, OSError) as exc:
            self.harvester.reset()
            raise NoProducerError(f"GenTL producers {[str(p) for p in producers]}: {exc}") from None
        self.lock = ReadWriteLock()
        self.generation = 0
        self._users = 0

    @classmethod
    def acquire(cls, producers: list[Path]) -> SharedHarvester:
        """The shared Harvester for these producers, created on first use (reference counted)."""
        key = tuple(producers)
        with cls._registry_lock:
            shared = cls._registry.get(key)
            if shared is None:
                shared = cls(key)
                cls._registry[key] = shared
            shared._users += 1
            return shared

    def release(self) -> None:
        """Drop one user; the last one resets the Harvester and unloads the producers."""
        with SharedHarvester._registry_lock:
            self._users -= 1
            if self._users > 0:
                return
            SharedHarvester._registry.pop(self.producers, None)
        with self.lock.exclusive():
            self.harvester.reset()

    def reenumerate(self) -> None:
        """Re-enumerate now (a plugged-in device, an operator's rescan): every device on
        this Harvester re-creates its acquirer on its next fetch. Never call
        harvester.update() directly: it destroys acquirers other threads are fetching from."""
        with self.lock.exclusive():
            self.refresh(self.generation)

    def refresh(self, seen_generation: int) -> None:
        """Re-enumerate devices (caller holds the exclusive lock). Skipped when another
        device already refreshed since `seen_generation`, so one loss costs one update()."""
        if self.generation != seen_generation:
            return
        log.info("re-enumerating GenTL devices of %s", ", ".join(p.name for p in self.producers))
        self.harvester.update()
        self.generation += 1


@dataclass(frozen=True, slots=True)
class Acquisition:
    """One fetched buffer, copied out: its parts, the device's frame id and clock ticks,
    our gap-preserving sequence number, and its host time.monotonic() (DeviceClock)."""

    parts: list[Part]
    frame_id: int
    seq: int
    device_timestamp_ns: int
    timestamp_s: float


class _Incomplete:
    """try_fetch gave up because the producer discarded an incomplete buffer."""


_STALE = object()
_DESTROYED = object()
#: between polls for a buffer; bounds the latency a frame gets from polling
_POLL_S = 0.002
#: harvesters' own deadline per poll: one non-blocking look at the event queue
_POLL_WAIT_S = 1e-4


class _IncompleteCounter:
    """The harvesters Callback the acquirer calls for every discarded incomplete buffer."""

    def __init__(self) -> None:
        self.count = 0

    def emit(self, context: object = None) -> None:
        self.count += 1


def _copy_parts(buffer: Any) -> list[Part]:
    parts = []
    for component in buffer.payload.components:
        if component is None or component.data is None:
            raise FrameIncomplete("buffer has a component harvesters cannot map")
        parts.append(
            Part(
                component.data_format,
                int(component.width),
                int(component.height),
                np.array(component.data, copy=True),
            )
        )
    return parts


class GenICamDevice:
    """One GenICam device opened by serial number, fetched with a timeout, recovered on loss.

    `configure(node_map)` is called on every (re-)creation, before start(), so a
    recovered camera comes back with the same settings. Owned by one thread.
    """

    def __init__(
        self,
        name: str,
        producers: list[Path],
        serial: str,
        configure: Callable[[Any], None],
        *,
        num_buffers: int = 4,
        backoff_s: tuple[float, float] = (0.2, 10.0),
        timeouts_before_check: int = 3,
    ) -> None:
        self.name = name
        self.serial = serial
        self._producers = producers
        self._configure = configure
        self._num_buffers = num_buffers
        self._backoff_s = backoff_s
        self._timeouts_before_check = timeouts_before_check
        self._shared: SharedHarvester | None = None
        self._ia: Any = None
        self._generation = -1
        self._lost_reason: str | None = None
        self._lost_generation = -1
        self._failures = 0
        self._next_attempt_s = 0.0
        self._consecutive_timeouts = 0
        self._incomplete = _IncompleteCounter()
        self._last_frame_id: int | None = None
        self._clock = DeviceClock()
        self.seq = -1
        self.counters = {
            "frames": 0,
            "timeout": 0,
            "incomplete": 0,
            "sequence_gap": 0,
            "reconnects": 0,
            "lost": 0,
        }
        self.last_device_timestamp_ns = 0

    # --- life cycle ---------------------------------------------------------------------

    def open(self) -> None:
        """Load the producers, open the device and start acquisition (SensorDisconnected)."""
        if self._shared is None:
            self._shared = SharedHarvester.acquire(self._producers)
        was_lost = self._lost_reason is not None
        try:
            with self._shared.lock.exclusive():
                try:
                    self._create_locked()
                except SensorDisconnected:
                    # The device list may predate the device (plugged in, or back after a
                    # close()/open() reconnect by the caller): enumerate once and retry.
                    self._shared.refresh(self._shared.generation)
                    self._create_locked()
        except (SensorDisconnected, GenTLError, GenApiError) as exc:
            # Let go of the producer, so a later open() starts from a fresh enumeration
            # when this was its only user.
            self._shared.release()
            self._shared = None
            if isinstance(exc, SensorDisconnected):
                raise
            raise SensorDisconnected(
                f"{self.name}: cannot open device {self.serial}: {exc}"
            ) from None
        if was_lost:
            self.counters["reconnects"] += 1

    def close(self) -> None:
        """Stop and destroy the acquirer, release the shared Harvester; safe twice."""
        if self._shared is None:
            return
        with self._shared.lock.exclusive():
            self._destroy_locked()
        self._shared.release()
        self._shared = None

    @property
    def node_map(self) -> Any:
        """The remote device's node map, unlocked: for single-threaded use (set-up, tests);
        threads sharing a producer read features with feature()."""
        if self._ia is None:
            raise SensorDisconnected(f"{self.name}: device {self.serial} is not open")
        return self._ia.remote_device.node_map

    def feature(self, name: str, default: Any = None) -> Any:
        """A feature's current value, read under the shared lock (so no other device's
        recovery can destroy the node map mid-read); `default` when absent or lost."""
        if self._shared is None:
            return default
        with self._shared.lock.shared():
            if not self.connected or self._shared.generation != self._generation:
                return default
            if not self._ia.is_valid():
                return default
            try:
                return get_node(self._ia.remote_device.node_map, name, default)
            except GenTLError:
                return default

    @property
    def connected(self) -> bool:
        return self._ia is not None and self._lost_reason is None

    def stats(self) -> dict[str, Any]:
        stats: dict[str, Any] = dict(self.counters)
        stats["incomplete"] = self.counters["incomplete"] + self._incomplete.count
        stats["connected"] = self.connected
        stats["last_frame_id"] = self._last_frame_id
        stats["device_timestamp_ns"] = self.last_device_timestamp_ns
        return stats

    # --- acquisition --------------------------------------------------------------------

    def fetch(self, timeout_s: float) -> Acquisition:
        """The next complete buffer within `timeout_s`; raises FrameTimeout, FrameIncomplete,
        or SensorDisconnected while the device is lost (recovery runs inside this call)."""
        deadline = time.monotonic() + timeout_s
        if self._shared is None:
            raise SensorDisconnected(f"{self.name}: device {self.serial} is not open")
        if self._lost_reason is not None or self._ia is None:
            self._recover(deadline)
        fetched = self._fetch_shared(deadline)
        if fetched is _DESTROYED:
            self._mark_lost("acquirer destroyed", needs_update=True)
            raise SensorDisconnected(f"{self.name}: device {self.serial} lost (acquirer destroyed)")
        if fetched is _STALE:
            # Not a loss of this device: another device's recovery re-enumerated the
            # producer. Re-create at once, so the healthy camera misses only a frame or two.
            log.info("%s: acquirer swept away by a re-enumeration; re-creating", self.name)
            self._lost_reason, self._lost_generation = "re-enumerated", -1
            self._recover(deadline)
            fetched = self._fetch_shared(deadline)
        if isinstance(fetched, _Incomplete):
            raise FrameIncomplete(f"{self.name}: incomplete buffer from device {self.serial}")
        if not isinstance(fetched, tuple):
            self.counters["timeout"] += 1
            self._consecutive_timeouts += 1
            if self._consecutive_timeouts >= self._timeouts_before_check:
                self._check_access()
            raise FrameTimeout(f"{self.name}: no frame from device {self.serial} in {timeout_s} s")
        parts, frame_id, ticks, arrival_s = fetched
        self._consecutive_timeouts = 0
        self._advance_sequence(frame_id)
        self.counters["frames"] += 1
        self.last_device_timestamp_ns = ticks
        timestamp_s = self._clock.host_time_s(ticks, arrival_s)
        return Acquisition(parts, frame_id, self.seq, ticks, timestamp_s)

    def _fetch_shared(self, deadline: float) -> object:
        """Poll for a buffer until `deadline`: (parts, frame id, ticks, arrival time),
        _STALE when another device's update() swept our acquirer away, _DESTROYED when
        it was destroyed otherwise, an _Incomplete, or None on timeout.

        harvesters waits for buffers inside GenTL's EventGetData without releasing the
        GIL, which stalls every other thread of the service (perception, the CAN
        scheduler) for as long as the wait. So each poll asks GenTL not to wait at all,
        and the waiting happens in time.sleep() between polls, outside the shared lock,
        which also lets a recovering device in within one poll period.
        """
        assert self._shared is not None
        counter = self._incomplete
        before = counter.count
        while True:
            with self._shared.lock.shared():
                if self._shared.generation != self._generation:
                    return _STALE
                if not self._ia.is_valid():
                    return _DESTROYED
                try:
                    buffer = self._ia.try_fetch(timeout=_POLL_WAIT_S)
                except (GenTLError, IndexError, AttributeError) as exc:
                    # IndexError/AttributeError: harvesters' view of a destroyed acquirer
                    self._mark_lost(f"fetch failed: {type(exc).__name__}: {exc}", needs_update=True)
                    raise SensorDisconnected(
                        f"{self.name}: device {self.serial} lost ({exc})"
                    ) from None
                if buffer is not None:
                    return self._copy_out(buffer)
            if counter.count > before:
                return _Incomplete()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            time.sleep(min(_POLL_S, remaining))

    def _copy_out(self, buffer: Any) -> tuple[list[Part], int, int, float]:
        """Everything we need from a buffer, copied, then the buffer is queued back."""
        arrival_s = time.monotonic()
        with buffer:  # queued back on exit, whatever happens while copying
            module = buffer.module
            frame_id = int(module.frame_id)
            try:
                ticks = int(module.timestamp_ns)
            except GenTLError:
                ticks = 0
            try:
                parts = _copy_parts(buffer)
            except FrameIncomplete:
                self.counters["incomplete"] += 1
                raise
        return parts, frame_id, ticks, arrival_s

    def _advance_sequence(self, frame_id: int) -> None:
        """Count frame ids missing since the last buffer and advance `seq` past them, so a
        sequence gap stays visible downstream; a restart (reconnect, wrap) advances by one."""
        last = self._last_frame_id
        step = 1
        if last is not None and frame_id > last + 1:
            step = frame_id - last
            self.counters["sequence_gap"] += step - 1
        self._last_frame_id = frame_id
        self.seq += step

    def _check_access(self) -> None:
        """After repeated timeouts, ask the producer whether we still hold the device."""
        self._consecutive_timeouts = 0
        try:
            status = int(self._ia.device.module.access_status)
        except (GenTLError, AttributeError) as exc:
            status, detail = -1, str(exc)
        else:
            detail = ACCESS_STATUS.get(status, str(status))
        if status != _OPEN_READWRITE:
            self._mark_lost(f"access check after timeouts: {detail}", needs_update=True)
            raise SensorDisconnected(f"{self.name}: device {self.serial} lost ({detail})")

    # --- loss and recovery --------------------------------------------------------------

    def _mark_lost(self, reason: str, *, needs_update: bool) -> None:
        if self._lost_reason is None:
            log.warning("%s: device %s lost: %s", self.name, self.serial, reason)
            self.counters["lost"] += 1
        self._lost_reason = reason
        self._lost_generation = self._generation if needs_update else -1

    def _recover(self, deadline: float) -> None:
        """destroy(), update() (once per loss across the producer), create() under backoff."""
        now = time.monotonic()
        if now < self._next_attempt_s:
            time.sleep(max(min(self._next_attempt_s, deadline) - now, 0.0))
            if time.monotonic() < self._next_attempt_s:
                raise SensorDisconnected(
                    f"{self.name}: device {self.serial} lost ({self._lost_reason}); "
                    f"next reconnect in {self._next_attempt_s - time.monotonic():.1f} s"
                )
        assert self._shared is not None
        with self._shared.lock.exclusive():
            self._destroy_locked()
            try:
                if self._lost_generation >= 0:
                    self._shared.refresh(self._lost_generation)
                self._create_locked()
            except (SensorDisconnected, GenTLError, GenApiError) as exc:
                self._failures += 1
                low, high = self._backoff_s
                self._next_attempt_s = time.monotonic() + min(low * 2 ** (self._failures - 1), high)
                self._lost_generation = self._shared.generation
                raise SensorDisconnected(
                    f"{exc}; retry in {self._next_attempt_s - now:.1f} s"
                ) from None
        log.info("%s: device %s reconnected", self.name, self.serial)
        self.counters["reconnects"] += 1
        self._failures = 0

    def _destroy_locked(self) -> None:
        if self._ia is None:
            return
        with contextlib.suppress(GenTLError, AttributeError, IndexError):
            self._ia.destroy()
        self._ia = None

    def _create_locked(self) -> None:
        """create() by serial, configure, start (caller holds the exclusive lock)."""

        assert self._shared is not None
        harvester = self._shared.harvester
        try:
            ia = harvester.create({"serial_number": self.serial})
        except (ValueError, GenTLError, GenApiError) as exc:
            serials = sorted(str(info.serial_number) for info in harvester.device_info_list)
            raise SensorDisconnected(
                f"{self.name}: cannot open device serial {self.serial!r} ({exc}); "
                f"present: {serials}"
            ) from None
        try:
            ia.num_buffers = self._num_buffers
            ia.timeout_period_on_update_event_data_call = 0  # never wait holding the GIL
            # The old acquirer's incomplete buffers stay counted.
            self.counters["incomplete"] += self._incomplete.count
            self._incomplete = _IncompleteCounter()
            ia.add_callback(ImageAcquirer.Events.INCOMPLETE_BUFFER, self._incomplete)
            self._configure(ia.remote_device.node_map)
            ia.start()
        except Exception as exc:
            with contextlib.suppress(GenTLError):
                ia.destroy()
            if isinstance(exc, SensorDisconnected):
                raise
            raise SensorDisconnected(
                f"{self.name}: device {self.serial} failed to start: {type(exc).__name__}: {exc}"
            ) from None
        self._ia = ia
        self._generation = self._shared.generation
        self._lost_reason = None
        self._last_frame_id = None
        self._clock.reset()
        self._consecutive_timeouts = 0


def set_node(node_map: Any, name: str, value: Any, *, sensor: str) -> bool:
    """Set a feature if the device has it and it is writable; one log line when not."""
    if not node_map.has_node(name):
        log.info("%s: device has no %s; leaving it as it is", sensor, name)
        return False
    node = node_map.get_node(name)
    try:
        if _readable(node) and node.value == value:
            return True
        node.value = value
    except GenApiError as exc:
        log.info("%s: cannot set %s = %r (%s)", sensor, name, value, str(exc).split(":")[0])
        return False
    return True


def execute_node(node_map: Any, name: str, *, sensor: str) -> bool:
    """Run a command feature if the device has it; one log line when it cannot."""
    if not node_map.has_node(name):
        log.info("%s: device has no %s; leaving it as it is", sensor, name)
        return False
    try:
        node_map.get_node(name).execute()
    except GenApiError as exc:
        log.info("%s: cannot run %s (%s)", sensor, name, str(exc).split(":")[0])
        return False
    return True


def _readable(node: Any) -> bool:
    try:
        node.value  # noqa: B018 - the read is the test
    except GenApiError:
        return False
    return True


def get_node(node_map: Any, name: str, default: Any = None) -> Any:
    """A feature's value, or `default` where the device lacks it or cannot read it now."""
    if not node_map.has_node(name):
        return default
    try:
        return node_map.get_node(name).value
    except GenApiError:
        return default


@dataclass(frozen=True, slots=True)
class DeviceRow:
    """One line of `edge devices`."""

    vendor: str
    model: str
    serial: str
    access: str


def list_devices(producer: Path) -> list[DeviceRow]:
    """Every device one producer enumerates, on a Harvester of its own (so the rows are
    that producer's and nothing is left open afterwards)."""
    check_producer(producer)
    harvester = Harvester()
    try:
        harvester.add_file(str(producer), check_existence=True)
        harvester.update()
        rows = []
        for info in harvester.device_info_list:
            status = _info(info, "access_status", 0)
            rows.append(
                DeviceRow(
                    vendor=str(_info(info, "vendor", "?")),
                    model=str(_info(info, "model", "?")),
                    serial=str(_info(info, "serial_number", "?")),
                    access=ACCESS_STATUS.get(int(status), str(status)),
                )
            )
        return rows
    except (GenTLError, OSError) as exc:
        raise NoProducerError(f"GenTL producer {producer}: {exc}") from None
    finally:
        harvester.reset()


def _info(info: Any, key: str, default: Any) -> Any:
    """A device-info property; producers may refuse some (NotAvailable)."""
    try:
        value = getattr(info, key)
    except GenTLError:
        return default
    return default if value is None else value
