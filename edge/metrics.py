"""The service's Prometheus metrics, on a registry of their own.

A dedicated CollectorRegistry (not the process-global default) keeps two
service instances in one test process apart and keeps library metrics out.
Every known label combination (each sensor, each drop reason, each stage,
each state) is created at start, so every series exists at zero before its
first event and `rate()` works from the first scrape (docs/formats.md, Metrics).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from edge.model import ServiceState

log = logging.getLogger(__name__)

DROP_REASONS = ("timeout", "incomplete", "sequence_gap", "sync_miss", "queue_overflow", "stale",
                "malformed", "repeated", "future")
#: pipeline stages timed per frame set; "total" is frame acquisition to plan decision.
#: "acquisition" (a frame's acquisition time to its hand-over by the driver) and "pairing"
#: (a frame set's oldest frame to the set formed) are ages: where frames get old before
#: perception sees them. "crop" is per frame (its world-frame crop and normals, made by its
#: sensor's thread on arrival); "fusion" then joins the frame set's crops.
STAGES = ("acquisition", "crop", "pairing", "fusion", "segmentation", "planning", "gate",
          "total")
LATENCY_BUCKETS_S = (0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0)
#: what may ask for a black-box recording (edge.service.blackbox)
BLACKBOX_REASONS = ("fault", "blind", "request", "signal")
TEMPERATURE_VALUES = {"Ok": 0.0, "Critical": 1.0, "Error": 2.0}
#: driver counters (Sensor.stats()) exported per sensor: name, help, the stats keys that
#: feed it (first present wins: the simulator names its device losses "disconnects").
#: Counts the service sees as frame drops (timeouts, sequence gaps) are not repeated here.
DRIVER_COUNTERS = (
    ("rockbreaker_sensor_device_recreations",
     "Times the driver destroyed and re-created the device's acquirer to recover it",
     ("reconnects",)),
    ("rockbreaker_sensor_device_losses", "Times the driver declared the device lost",
     ("lost", "disconnects")),
    ("rockbreaker_sensor_incomplete_buffers",
     "Incomplete buffers reported by the transport layer (GenTL)", ("incomplete",)),
    ("rockbreaker_sensor_unpaired_pictures",
     "Pictures of a stereo pair dropped for want of a partner within pair_tolerance_s",
     ("sync_miss",)),
)
#: driver gauges: NaN where the driver does not report them
DRIVER_GAUGES = (
    ("rockbreaker_sensor_device_connected", "1 while the driver holds the device open",
     ("connected",)),
    ("rockbreaker_sensor_device_frame_id", "The device's frame counter in its last buffer",
     ("last_frame_id",)),
)


class Metrics:
    """Every series the service exports; threads update them directly (thread-safe)."""

    def __init__(self, sensors: Iterable[str], stages_watched: Iterable[str] = ()) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.sensors = tuple(sensors)
        r = self.registry
        self.frames = Counter("rockbreaker_frames", "Frames delivered by each sensor",
                              ["sensor"], registry=r)
        self.dropped = Counter("rockbreaker_frames_dropped",
                               "Frames lost, by sensor and reason", ["sensor", "reason"],
                               registry=r)
        self.dust = Gauge("rockbreaker_dust_index",
                          "Smoothed dust index of each sensor, 0 clear .. 1 opaque",
                          ["sensor"], registry=r)
        self.sensor_up = Gauge("rockbreaker_sensor_up",
                               "1 while the sensor delivers frames", ["sensor"], registry=r)
        self.sensor_rate = Gauge("rockbreaker_sensor_frame_rate_hertz",
                                 "Frames per second delivered, over the last 5 s",
                                 ["sensor"], registry=r)
        self.reconnects = Counter("rockbreaker_sensor_reconnects",
                                  "Successful reconnections after a sensor was lost",
                                  ["sensor"], registry=r)
        self.temperature = Gauge("rockbreaker_sensor_temperature_state",
                                 "Sensor temperature state: 0 Ok, 1 Critical, 2 Error",
                                 ["sensor"], registry=r)
        self.latency = Histogram("rockbreaker_pipeline_latency_seconds",
                                 "Time per pipeline stage; total is frame to plan decision",
                                 ["stage"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.frame_sets = Counter("rockbreaker_frame_sets",
                                  "Frame sets formed by the synchroniser", registry=r)
        self.frame_sets_processed = Counter("rockbreaker_frame_sets_processed",
                                            "Frame sets that went through perception",
                                            registry=r)
        self.frame_sets_late = Counter("rockbreaker_frame_sets_late",
                                       "Frame sets processed although older than the deadline "
                                       "(nothing newer was waiting): a starved CPU or a slow "
                                       "sensor", registry=r)
        self.last_plan_time = Gauge("rockbreaker_last_plan_timestamp_seconds",
                                    "Unix time of the last plan sent (0: none yet)", registry=r)
        self.state = Gauge("rockbreaker_state",
                           "1 for the service's current state, 0 for the others",
                           ["state"], registry=r)
        self.state_code = Gauge("rockbreaker_state_code",
                                "Current state as its EDGE_STATUS value (0 BOOT .. 5 STOPPING)",
                                registry=r)
        self.registration_rmse = Gauge("rockbreaker_registration_rmse_meters",
                                       "Residual between the sensors' overlapping points",
                                       registry=r)
        self.perception_errors = Counter("rockbreaker_perception_errors",
                                         "Frame sets lost to an error inside the pipeline",
                                         registry=r)
        self.rocks_stayed = Counter("rockbreaker_rocks_stayed",
                                    "Rocks measured passing that stayed on the bars "
                                    "[planning] stay_s and became targets", registry=r)
        self.watchdog_pings = Counter("rockbreaker_watchdog_pings",
                                      "WATCHDOG=1 messages sent to systemd", registry=r)
        self.stage_stalls = Counter("rockbreaker_stage_stalls",
                                    "Stages found without heartbeat past the hang limit",
                                    ["stage"], registry=r)
        self.start_time = Gauge("rockbreaker_start_timestamp_seconds",
                                "Unix time the service started", registry=r)
        self.blackbox_snapshots = Counter("rockbreaker_blackbox_snapshots",
                                          "Black-box recordings written, by what asked",
                                          ["reason"], registry=r)
        self.blackbox_refused = Counter("rockbreaker_blackbox_refused",
                                        "Black-box requests refused (one being written)",
                                        registry=r)
        self.blackbox_disk = Gauge("rockbreaker_blackbox_disk_bytes",
                                   "Bytes the black-box recordings occupy", registry=r)
        self.blackbox_held = Gauge("rockbreaker_blackbox_frame_sets",
                                   "Frame sets the black box holds in memory", registry=r)
        for reason in BLACKBOX_REASONS:
            self.blackbox_snapshots.labels(reason)
        self.model_info = Gauge("rockbreaker_model_info",
                                "1 for the segmentation in use: pipeline, model name and the "
                                "SHA-256 of its file (empty for a pipeline without a model)",
                                ["pipeline", "name", "sha256"], registry=r)
        for sensor in self.sensors:
            self.frames.labels(sensor)
            self.dust.labels(sensor).set(float("nan"))
            self.sensor_up.labels(sensor).set(0)
            self.sensor_rate.labels(sensor).set(0)
            self.reconnects.labels(sensor)
            self.temperature.labels(sensor).set(0)
            for reason in DROP_REASONS:
                self.dropped.labels(sensor, reason)
        for stage in STAGES:
            self.latency.labels(stage)
        for stage in stages_watched:
            self.stage_stalls.labels(stage)
        self.registration_rmse.set(float("nan"))
        self.start_time.set(time.time())
        self.set_state(ServiceState.BOOT)
        self.driver_stats = DriverStatsCollector(self.sensors)
        r.register(self.driver_stats)
        self._server: WSGIServer | None = None

    def drop(self, sensor: str, reason: str, count: int = 1) -> None:
        if reason not in DROP_REASONS:
            raise ValueError(f"unknown drop reason {reason!r}")
        if count > 0:
            self.dropped.labels(sensor, reason).inc(count)

    def set_model(self, pipeline: str, name: str = "", sha256: str = "") -> None:
        """The one `rockbreaker_model_info` series: the pipeline and its model."""
        self.model_info.clear()
        self.model_info.labels(pipeline, name, sha256).set(1)

    def set_state(self, state: ServiceState) -> None:
        for member in ServiceState:
            self.state.labels(member.name).set(1 if member == state else 0)
        self.state_code.set(int(state))

    def set_temperature(self, sensor: str, state: str | None) -> None:
        self.temperature.labels(sensor).set(TEMPERATURE_VALUES.get(state or "Ok", 1.0))

    def add_boomlink(self, stats: Callable[[], dict[str, Any]]) -> None:
        """Export the boom link's counters, read from `stats()` at every scrape."""
        self.registry.register(BoomLinkCollector(stats))

    def serve(self, host: str, port: int) -> int:
        """Start the HTTP endpoint; returns the bound port (port 0 picks a free one)."""
        self._server, _thread = start_http_server(port, addr=host, registry=self.registry)
        bound = int(self._server.server_address[1])
        log.info("metrics on http://%s:%d/metrics", host, bound)
        return bound

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None


class BoomLinkCollector(Collector):
    """CAN traffic, errors and rejects as the boom link counts them (BoomLink.stats()).

    Counters are read at scrape time instead of mirrored, so the numbers are the
    link's own and cannot drift from what it logs.
    """

    def __init__(self, stats: Callable[[], dict[str, Any]]) -> None:
        self._stats = stats

    def describe(self) -> list:
        return []

    def collect(self) -> Iterator[CounterMetricFamily | GaugeMetricFamily]:
        try:
            stats = self._stats()
        except Exception as exc:  # a failing link must not break the scrape
            log.warning("boom link stats unavailable: %s", exc)
            return
        yield from _labelled_counter("rockbreaker_can_frames_sent",
                                     "CAN frames sent, by message", "message",
                                     stats.get("frames_sent"))
        yield from _labelled_counter("rockbreaker_can_errors", "CAN bus errors, by kind", "kind",
                                     stats.get("can_errors"))
        yield from _labelled_counter("rockbreaker_can_rx_rejects",
                                     "Received frames rejected (E2E, counter, late), by reason",
                                     "reason", stats.get("rx_rejects"))
        yield from _labelled_counter("rockbreaker_plans_refused",
                                     "Plans the link refused to send, by reason", "reason",
                                     stats.get("plans_refused"))
        yield from _single(CounterMetricFamily, "rockbreaker_targets_sent",
                           "Break targets sent to the boom controller (new plans only)",
                           stats.get("targets_sent"))
        yield from _single(CounterMetricFamily, "rockbreaker_plans_sent",
                           "Plans sent to the boom controller", stats.get("plans_sent"))
        yield from _single(CounterMetricFamily, "rockbreaker_controller_timeouts",
                           "Times the boom controller fell silent",
                           stats.get("controller_timeouts"))
        yield from _single(CounterMetricFamily, "rockbreaker_controller_trust_losses",
                           "Times a trusted boom controller repeated or skipped its alive "
                           "counter or stamped a frame in the future",
                           stats.get("controller_trust_losses"))
        yield from _single(GaugeMetricFamily, "rockbreaker_controller_alive",
                           "1 while the boom controller is trusted and its BOOM_STATUS "
                           "arrives in time", stats.get("controller_alive"))
        yield from _single(GaugeMetricFamily, "rockbreaker_can_link_fault",
                           "1 while sending or receiving on the bus keeps failing",
                           stats.get("link_fault"))


class DriverStatsCollector(Collector):
    """The drivers' own counters (Sensor.stats()), from the latest snapshot per sensor.

    Each acquisition thread hands in its sensor's stats (a Sensor is not
    thread-safe, so the scrape never calls into a driver); every configured
    sensor has every series from the start, 0 or NaN until its first snapshot.
    """

    def __init__(self, sensors: Iterable[str]) -> None:
        self._snapshots: dict[str, dict[str, Any]] = {sensor: {} for sensor in sensors}
        self._lock = threading.Lock()

    def update(self, sensor: str, stats: dict[str, Any]) -> None:
        with self._lock:
            self._snapshots[sensor] = stats

    def describe(self) -> list:
        return []

    def collect(self) -> Iterator[CounterMetricFamily | GaugeMetricFamily]:
        with self._lock:
            snapshots = dict(self._snapshots)
        for kind, table, missing in ((CounterMetricFamily, DRIVER_COUNTERS, 0.0),
                                     (GaugeMetricFamily, DRIVER_GAUGES, math.nan)):
            for name, documentation, keys in table:
                family = kind(name, documentation, labels=["sensor"])
                for sensor, stats in snapshots.items():
                    family.add_metric([sensor], _stat(stats, keys, missing))
                yield family


def _stat(stats: dict[str, Any], keys: tuple[str, ...], missing: float) -> float:
    """The first of `keys` that `stats` holds as a number (bools count as 0/1)."""
    for key in keys:
        value = stats.get(key)
        if isinstance(value, bool | int | float):
            return float(value)
    return missing


def _single(kind: type[CounterMetricFamily] | type[GaugeMetricFamily], name: str,
            documentation: str, value: Any) -> Iterator[CounterMetricFamily | GaugeMetricFamily]:
    if isinstance(value, bool | int | float):
        family = kind(name, documentation)
        family.add_metric([], float(value))
        yield family


def _labelled_counter(name: str, documentation: str, label: str,
                      values: Any) -> Iterator[CounterMetricFamily]:
    if isinstance(values, int | float):
        values = {"all": values}
    if not isinstance(values, dict):
        return
    family = CounterMetricFamily(name, documentation, labels=[label])
    for key, value in sorted(values.items()):
        if isinstance(value, int | float):
            family.add_metric([str(key)], float(value))
    yield family
