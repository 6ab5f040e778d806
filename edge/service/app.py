"""The service as the breaker PC runs it: configuration in, threads wired, clean stop out.

Threads: one acquisition thread per sensor, the frame synchroniser, the
perception worker's two stages (fusion to segmentation; planning), the supervisor
(state, status, metrics, watchdog), the boom link's own scheduler and
receiver, and the metrics endpoint. Every sensor is created through
`drivers.create_sensor` with one shared context, so simulated sensors share
one simulated world (which the simulated boom controller then breaks rocks in).
"""

from __future__ import annotations

import functools
import gc
import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.base import Sensor, SensorDisconnected
from drivers.context import SensorContext
from edge.config import Config, ConfigError
from edge.health.checks import (
    CheckResult,
    FrequencyCheck,
    Level,
    TimestampCheck,
    temperature_check,
)
from edge.health.dust import DustHysteresis, DustLevel, DustMonitor
from edge.metrics import Metrics
from edge.model import Frame, FrameSet, Plan, ServiceState
from edge.service.acquisition import Acquisition, LatestFrames
from edge.service.allocator import MIB, keep_freed_memory, reserve_heap
from edge.service.blackbox import BlackBox, SnapshotRefused
from edge.service.heartbeat import Heartbeats
from edge.service.mailbox import Mailbox
from edge.service.notify import Notifier
from edge.service.perception import STAGES as PERCEPTION_STAGES
from edge.service.perception import PerceptionWorker
from edge.service.realtime import enter_realtime
from edge.service.residual import ResidualWorker
from edge.service.stop_budget import StopBudget
from edge.service.summary import RunRecord, summary_lines
from edge.service.supervisor import TARGET_STATES, Facts, Supervisor
from edge.service.sync import FrameSynchronizer
from edge.stereo.sensor import create_sensor, refuse_without_pictures
from edge.ui.live import LiveView
from edge.ui.server import OperatorServer, SnapshotUnavailable
from edge.warm_up import plan_worst_case, segment_worst_case, worst_plan_input

log = logging.getLogger(__name__)

SYNC_STAGE = "sync"
#: sliding window and allowed shortfall of the per-sensor frame-rate check
RATE_WINDOW_S = 5.0
RATE_TOLERANCE = 0.2
#: the longest the sensors wait for the perception thread's worst-case segmentation
#: (edge.warm_up.segment_worst_case: under a second alone, seconds on a loaded machine)
PREPARE_WAIT_S = 60.0
#: how long stop() waits for each thread before giving up on it
JOIN_TIMEOUT_S = 5.0
#: all of stop()'s waits together: within deploy's TimeoutStopSec (20 s), with the
#: seconds left for closing sensors, the link's STOPPING frames and the endpoint
STOP_BUDGET_S = 15.0
#: states whose start writes the black box
BLACKBOX_STATES = {ServiceState.FAULT: "fault", ServiceState.BLIND: "blind"}
#: the longest stop() waits for a black box being written
BLACKBOX_WAIT_S = 30.0
#: the least a registration residual is waited for (the worker's first one imports Open3D)
RESIDUAL_TIMEOUT_MIN_S = 30.0


DUST_CHECK_LEVELS = {DustLevel.CLEAR: Level.OK, DustLevel.DEGRADED: Level.WARN,
                     DustLevel.BLIND: Level.ERROR}


def _strike_nothing(point_m: np.ndarray) -> None:
    """The simulated boom's strike where no backend provides a world to hit."""
    log.info("simulated strike at %s (no simulated world)", np.round(point_m, 3))


class SensorHealth:
    """Liveness, dust and temperature of one sensor, updated by its acquisition thread:
    `on_frame` before the frame is queued for perception, `score_dust` after it."""

    def __init__(self, name: str, config: Config, sensor_to_world: np.ndarray,
                 metrics: Metrics) -> None:
        self.name = name
        self.seen = TimestampCheck(f"sensor {name}", error_s=config.health.sensor_lost_s)
        self.rate = FrequencyCheck(f"sensor {name} rate", min_hz=config.sensors[name].rate_hz,
                                   window_s=RATE_WINDOW_S, tolerance=RATE_TOLERANCE)
        self.rate_level = Level.OK
        self.first_frame_s: float | None = None
        self.dust = DustMonitor(config, sensor_to_world)
        self.level = DustHysteresis(config)
        self.dust_index: float | None = None
        self.temperature: str | None = None
        self._metrics = metrics

    def on_frame(self, frame: Frame) -> None:
        now_s = time.monotonic()
        if self.first_frame_s is None:
            self.first_frame_s = now_s
        self.seen.update(now_s)
        self.rate.tick(now_s)
        if frame.temperature_state != self.temperature:
            self.temperature = frame.temperature_state
            check = temperature_check(self.name, frame.temperature_state)
            log.log(logging.WARNING if check.level else logging.INFO, "%s: %s",
                    self.name, check.message)
            self._metrics.set_temperature(self.name, frame.temperature_state)

    def score_dust(self, frame: Frame) -> None:
        """The frame's dust index and level (0.3 ms a frame: not on perception's path; the
        state that gates targets follows at the supervisor's rate anyway)."""
        reading = self.dust.update(frame)
        self.dust_index = None if reading is None else float(reading.index)
        self.level.update(self.dust_index)
        self._metrics.dust.labels(self.name).set(float("nan") if reading is None
                                                 else reading.index)

    def checks(self, now_s: float) -> list[CheckResult]:
        """This sensor's named checks: frames seen, rate, dust, temperature."""
        dust = self.level.level
        return [
            self.seen.result(now_s),
            self.rate.result(now_s),
            CheckResult(f"sensor {self.name} dust", DUST_CHECK_LEVELS[dust],
                        f"dust {dust.name.lower()}"
                        + ("" if self.dust_index is None else f" (index {self.dust_index:.2f})")),
            temperature_check(f"sensor {self.name} temperature", self.temperature),
        ]

    def up(self, now_s: float) -> bool:
        age = self.seen.age_s(now_s)
        return age is not None and age <= self.seen.error_s

    def check_rate(self, now_s: float) -> None:
        """Export the measured frame rate; log when it falls below the configured one (a
        slow link or an overloaded host shows here before frames are lost)."""
        result = self.rate.result(now_s)
        rate_hz = result.values["rate_hz"]
        self._metrics.sensor_rate.labels(self.name).set(rate_hz)
        if result.level == Level.ERROR or result.level == self.rate_level:
            return
        if self.first_frame_s is None or now_s - self.first_frame_s < RATE_WINDOW_S:
            return  # a window not yet full of frames reads low: no warning at start-up
        # hysteresis: a rate hovering at the limit must not flood the journal
        recovered_hz = self.rate.min_hz * (1 - RATE_TOLERANCE / 2)
        if result.level == Level.OK and rate_hz < recovered_hz:
            return
        log.log(logging.WARNING if result.level else logging.INFO, "%s: %s",
                result.name, result.message)
        self.rate_level = result.level


#: the boom link's facts on the operator's page (`/api/health` "link")
LINK_FIELDS = ("controller_alive", "controller_trust", "boom_state", "boom_in_view",
               "accepted_plan_id", "plan_id", "plan_acked", "plans_sent", "targets_sent",
               "link_fault")


class App:
    """One service instance; `start()`, then `stop()` (or `run()` for both, with signals)."""

    def __init__(self, config: Config, *, environ: dict[str, str] | None = None,
                 on_plan: Callable[[FrameSet, Plan, float], None] | None = None) -> None:
        """`environ` replaces os.environ for the notify protocol; `on_plan(frame_set, plan,
        latency_s)` is called after every processed frame set (benchmarks, tests)."""
        from edge.boomlink.link import LINK_THREADS

        if not config.sensors:
            raise ConfigError("config key sensors: no sensor configured")
        from edge.poses import with_boom_frame

        config = with_boom_frame(config)  # refuses boom-frame targets without a measured frame
        self.config = config
        self.names = list(config.sensors)
        self.context = SensorContext()
        self.metrics = Metrics(self.names, [f"acquire:{n}" for n in self.names]
                               + [SYNC_STAGE, *PERCEPTION_STAGES, *LINK_THREADS])
        self.notifier = Notifier(environ)
        self.heartbeats = Heartbeats(config.health.stage_hang_s)
        self.metrics_port: int | None = None
        self.first_set_done = threading.Event()
        self.last_plan: Plan | None = None
        self._on_plan = on_plan
        self._stop = threading.Event()
        self._stopping = threading.Event()
        self._sensors: dict[str, Sensor] = {}
        self._health: dict[str, SensorHealth] = {}
        self._threads: list[threading.Thread] = []
        self._last_set: FrameSet | None = None
        self._opened_at_start: frozenset[str] = frozenset()
        self._residual = ResidualWorker()
        self.transforms: dict[str, np.ndarray] = {}
        self.link: Any = None
        self.controller: Any = None
        self.worker: PerceptionWorker | None = None
        self.supervisor: Supervisor | None = None
        self.view = LiveView(config.site.grate, config.ui.resolution_m)
        self.record = RunRecord()
        self.ui: OperatorServer | None = None
        self.blackbox: BlackBox | None = None
        self._previous_state = ServiceState.BOOT

    # --- life cycle ---------------------------------------------------------------------

    def start(self) -> None:
        config = self.config
        from edge.boomlink import BoomLink
        from edge.perception import create_segmenter
        from edge.planning import TargetGate

        # before any frame is allocated: a frame set's memory serves the next one
        kept = keep_freed_memory()
        if kept:
            log.info("malloc keeps freed memory: %s set", ", ".join(kept))

        try:
            self.metrics_port = self.metrics.serve(config.metrics.host, config.metrics.port)
        except OSError as exc:
            raise ConfigError(f"config key metrics.port: cannot listen on "
                              f"{config.metrics.host}:{config.metrics.port}: "
                              f"{exc.strerror or exc}") from None
        self._start_ui()
        self.link = BoomLink(config, self.names, on_beat=self.heartbeats.beat)
        for stage in self.link.threads:
            self.heartbeats.register(stage)
        self.link.start()
        self.metrics.add_boomlink(self.link.stats)
        segmenter = create_segmenter(config)  # a model that does not fit refuses here
        refuse_without_pictures(config, segmenter)
        model = getattr(segmenter, "model_info", {})
        self.metrics.set_model(segmenter.name, model.get("name", ""), model.get("sha256", ""))
        prepare_planning = self._warm_up(segmenter)
        # Start-up is timed from here, after the compiled loops are loaded (a first run
        # compiles for a minute or more): a replay's trigger grid counts from the
        # sensors' creation, the boot grace from their threads' start (below), not from
        # the process's.
        self.context.start_monotonic_s = time.monotonic()
        opened = self._create_sensors()
        self._opened_at_start = frozenset(opened)
        serials = {name: sensor.serial for name, sensor in self._sensors.items()
                   if name in opened and sensor.serial}
        from edge.poses import sensor_transforms

        self.transforms = sensor_transforms(config, serials)
        if config.blackbox.enabled:
            self.blackbox = BlackBox(config.blackbox, serials, self._blackbox_written)
        if config.boom_sim.enabled:
            from edge.boomlink import SimBoomController

            self.controller = SimBoomController(config, self.context.strike or _strike_nothing)
            self.controller.start()
        frames = LatestFrames(self.names, config.service.queue_size,
                              lambda sensor: self.metrics.drop(sensor, "queue_overflow"))
        self.worker = PerceptionWorker(
            config=config, transforms=self.transforms, segmenter=segmenter,
            gate=TargetGate(config.planning), link=self.link, metrics=self.metrics,
            heartbeats=self.heartbeats, targets_allowed=self.targets_allowed,
            on_processed=self._processed,
            prepare_perception=functools.partial(segment_worst_case, config, segmenter),
            prepare_planning=prepare_planning)
        for name in self.names:
            health = SensorHealth(name, config, self.transforms[name], self.metrics)
            self._health[name] = health
            self._threads.append(Acquisition(self._sensors[name], config, frames, self.metrics,
                                             self.heartbeats, self._stop, health.on_frame,
                                             opened=name in opened,
                                             prepare=self.worker.crops.add,
                                             after_queued=health.score_dust))
        self._threads.append(threading.Thread(target=self._sync_loop,
                                              args=(frames, self.worker.inbox),
                                              name="sync", daemon=True))
        if len(self.names) > 1:
            self._threads.append(threading.Thread(target=self._registration_loop,
                                                  name="registration", daemon=True))
        if config.service.heap_reserve_mb > 0:
            self._threads.append(threading.Thread(target=self._reserve_heap,
                                                  name="heap-reserve", daemon=True))
        self.heartbeats.register(SYNC_STAGE)
        self.supervisor = Supervisor(
            interval_s=config.service.status_interval_s, heartbeats=self.heartbeats,
            metrics=self.metrics, notifier=self.notifier, sample=self._facts,
            publish=self._publish)
        # What is alive now (modules, compiled loops, the scene) lives until exit: frozen
        # out of the collector, a full collection scans only what frame sets leave behind
        # instead of holding the interpreter lock for 60 ms (measured) twice a minute.
        gc.freeze()
        # the stage threads' heaps at their high-water marks before the first frame
        prepare_s = time.monotonic()
        self.worker.start()
        if self.worker.wait_prepared(PREPARE_WAIT_S):
            log.info("worst-case frame set segmented and worst plan planned in %.2f s",
                     time.monotonic() - prepare_s)
        else:
            log.warning("the worst-case segmentation and plan took over %.0f s: starting "
                        "the sensors without waiting for them", PREPARE_WAIT_S)
        # the boot grace counts from here, where the sensors' threads start reading (on
        # a loaded machine opening them and the wait above take seconds)
        self.context.start_monotonic_s = time.monotonic()
        for thread in self._threads:
            thread.start()
        self.supervisor.start()
        log.info("started: sensors %s, boom link %s:%s, metrics port %s",
                 ", ".join(self.names), config.can.interface, config.can.channel,
                 self.metrics_port)

    def _start_ui(self) -> None:
        ui = self.config.ui
        if not ui.enabled:
            return
        try:
            self.ui = OperatorServer(ui.bind, ui.port, ui.token, self.view, self.health,
                                     self.snapshot)
        except OSError as exc:
            raise ConfigError(f"config key ui.port: cannot listen on {ui.bind}:{ui.port}: "
                              f"{exc.strerror or exc}") from None
        self.ui.start()
        log.info("operator page on http://%s:%d/", ui.bind, self.ui.port)

    def _warm_up(self, segmenter: Any) -> Callable[[], object] | None:
        """Load the compiled pipeline loops before the sensors start (edge.warm_up) and
        segment the worst plan's pile here, before the perception thread owns the
        segmenter; the planning thread's preparation: planning that pile
        (`plan_worst_case`). A config the warm-up finds wrong (a stereo sensor without
        its calibration) stops the start on its one line, as the sensors would; any
        other failure is logged and left to the frame sets, where it is counted (no
        preparation then)."""
        from edge.warm_up import WARM_UP_STAGES, WarmUpProgress, warm_up

        try:  # the worst case: in the perception thread (`segment_worst_case`)
            seconds = WarmUpProgress(stages=WARM_UP_STAGES - 1).run_with(
                lambda on_stage: warm_up(self.config, on_stage, segmenter, worst_case=False))
            log.info("compiled pipeline loops loaded in %.1f s", seconds)
            return functools.partial(plan_worst_case, self.config,
                                     *worst_plan_input(self.config, segmenter))
        except ConfigError:
            raise
        except Exception:
            log.exception("pipeline warm-up failed")
            return None

    def stop(self) -> None:
        """STOPPING on the bus and to systemd, then acquisition, link and endpoint closed."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        log.info("stopping")
        budget = StopBudget(STOP_BUDGET_S)
        if self.supervisor is not None and self.supervisor.ident is not None:
            self.supervisor.stop()
            self.supervisor.join(budget.wait_s(JOIN_TIMEOUT_S))
        self.metrics.set_state(ServiceState.STOPPING)
        if self.link is not None:
            self.link.set_status(ServiceState.STOPPING, self.sensors_up(), self._dusty())
        self.notifier.stopping()
        self._stop.set()
        if self.worker is not None:
            self.worker.stop()
        owned = {thread.sensor.name for thread in self._threads
                 if isinstance(thread, Acquisition) and thread.ident is not None}
        for thread in [*self._threads, *(self.worker.threads if self.worker else ())]:
            if thread.ident is None:
                continue  # start() failed before it was started
            thread.join(budget.wait_s(JOIN_TIMEOUT_S))
            if not thread.is_alive():
                continue
            log.error("thread %s did not stop in time", thread.name)
            if isinstance(thread, Acquisition):
                owned.discard(thread.sensor.name)  # stuck in the driver: close it from here
        for name, sensor in self._sensors.items():
            if name in owned:
                continue  # closed by its own acquisition thread
            try:
                sensor.close()
            except Exception as exc:
                log.warning("%s: close failed: %s", name, exc)
        self._residual.close()
        if self.blackbox is not None and not self.blackbox.wait(budget.wait_s(BLACKBOX_WAIT_S)):
            log.error("black box still being written at the end of the stop budget "
                      "(%.0f s); its partial directory is removed by the next snapshot",
                      STOP_BUDGET_S)
        if self.ui is not None:
            self.ui.close()
        if self.controller is not None:
            self.controller.stop()
        self.context.close()
        if self.link is not None:
            self.link.stop()
        self.metrics.close()
        self.notifier.close()
        log.info("stopped")

    def run(self, duration_s: float | None = None) -> int:
        """Start, serve until SIGTERM / SIGINT / `duration_s`, stop; the exit status."""
        requested = threading.Event()
        previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGTERM, signal.SIGINT):
                previous[signum] = signal.signal(signum, lambda *_: requested.set())
            previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, self._snapshot_on_signal)
        started_s = time.monotonic()
        try:
            self.start()
            requested.wait(duration_s)
        finally:
            self.stop()
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        for line in self.summary(time.monotonic() - started_s):
            log.info("summary: %s", line)
        return 0

    def summary(self, duration_s: float) -> list[str]:
        """The end-of-run summary (`edge run` logs it after a clean stop)."""
        addresses = {}
        if self.ui is not None:
            addresses["operator page"] = f"http://{self.config.ui.bind}:{self.ui.port}/"
        if self.metrics_port is not None:
            addresses["metrics"] = f"http://{self.config.metrics.host}:{self.metrics_port}/metrics"
        if self.blackbox is not None:
            addresses["black box"] = str(self.blackbox.directory)
        stats = self.link.stats() if self.link is not None else {}
        return summary_lines(self.record, self.metrics.registry, stats, duration_s, addresses)

    # --- the operator's view and the black box ------------------------------------------

    def health(self) -> dict[str, Any]:
        """`/api/health`: state and reason, every named check, sensors, link, plan age."""
        now_s = time.monotonic()
        checks = [result for name in self.names if name in self._health
                  for result in self._health[name].checks(now_s)]
        checks += self.heartbeats.results(now_s)
        stats = self.link.stats() if self.link is not None else {}
        alive = bool(stats.get("controller_alive", False))
        trust = stats.get("controller_trust", "NO_DATA")
        checks.append(CheckResult("boom controller", Level.OK if alive else Level.ERROR,
                                  "heard" if alive else "silent" if trust == "NO_DATA"
                                  else f"not trusted ({str(trust).lower()})"))
        if self.blackbox is not None:
            checks.append(self.blackbox.check())
        supervisor = self.supervisor
        up = self.sensors_up()
        sensors = {}
        for name in self.names:
            health = self._health.get(name)
            sensors[name] = {
                "up": up[name],
                "rate_hz": None if health is None else round(health.rate.rate_hz(now_s), 2),
                "dust_index": None if health is None or health.dust_index is None
                else round(health.dust_index, 3),
                "dust_level": None if health is None else health.level.level.name.lower(),
            }
        plan = self.last_plan
        return {
            "state": self.state.name,
            "reason": "starting" if supervisor is None else supervisor.reason,
            "checks": [{"name": c.name, "level": c.level.name, "message": c.message}
                       for c in checks],
            "sensors": sensors,
            "link": {key: stats.get(key) for key in LINK_FIELDS},
            "plan_age_s": None if plan is None else round(now_s - plan.timestamp_s, 3),
            "blackbox": None if self.blackbox is None else {
                "directory": str(self.blackbox.directory),
                "frame_sets_held": self.blackbox.held()},
        }

    def snapshot(self, reason: str) -> str:
        """Write the black box now; the recording's directory."""
        if self.blackbox is None:
            raise SnapshotUnavailable("the black box is disabled ([blackbox] enabled)")
        try:
            return str(self.blackbox.snapshot(reason))
        except SnapshotRefused as exc:
            self.metrics.blackbox_refused.inc()
            raise SnapshotUnavailable(str(exc)) from None

    def _snapshot_on_signal(self, *_: object) -> None:
        threading.Thread(target=self._snapshot_quietly, args=("signal",),
                         name="blackbox request", daemon=True).start()

    def _snapshot_quietly(self, reason: str) -> None:
        try:
            log.info("black box requested (%s): %s", reason, self.snapshot(reason))
        except SnapshotUnavailable as exc:
            log.warning("black box not written (%s): %s", reason, exc)

    def _blackbox_written(self, reason: str, path: object, size: int) -> None:
        self.metrics.blackbox_snapshots.labels(reason).inc()
        if self.blackbox is not None:
            self.metrics.blackbox_disk.set(self.blackbox.disk_bytes())

    # --- facts and decisions ------------------------------------------------------------

    @property
    def state(self) -> ServiceState:
        if self._stopping.is_set():
            return ServiceState.STOPPING
        return ServiceState.BOOT if self.supervisor is None else self.supervisor.state

    def targets_allowed(self) -> bool:
        return not self._stopping.is_set() and self.state in TARGET_STATES

    def sensors_up(self) -> dict[str, bool]:
        now_s = time.monotonic()
        return {name: name in self._health and self._health[name].up(now_s)
                for name in self.names}

    def live_sensors(self) -> list[str]:
        """Sensors whose frames go into frame sets: delivering, and not blinded by dust."""
        up = self.sensors_up()
        return [name for name in self.names
                if up[name] and self._health[name].level.level != DustLevel.BLIND]

    def _dusty(self) -> bool:
        return any(health.level.level != DustLevel.CLEAR for health in self._health.values())

    def _facts(self) -> Facts:
        self._replace_dead_acquisition(time.monotonic())
        link_fault = False
        stats = self.link.stats() if self.link is not None else {}
        if isinstance(stats, dict):
            link_fault = bool(stats.get("link_fault", False))
        sent = stats.get("frames_sent", {}) if isinstance(stats, dict) else {}
        return Facts(
            sensors_up=self.sensors_up(),
            dust={name: health.level.level for name, health in self._health.items()},
            link_fault=link_fault,
            absent=tuple(name for name in self.names if name not in self._opened_at_start
                         and (name not in self._health
                              or self._health[name].first_frame_s is None)),
            link_sending=bool(isinstance(sent, dict) and sent.get("EDGE_STATUS", 0)),
            first_set_done=self.first_set_done.is_set(),
            uptime_s=time.monotonic() - self.context.start_monotonic_s,
        )

    def _replace_dead_acquisition(self, now_s: float) -> None:
        """A sensor's thread that ended without a stop is replaced once the supervisor has
        seen its silent stage as hung (counted, FAULT): the new one reopens the sensor."""
        hung = {result.name for result in self.heartbeats.hung(now_s)}
        for index, thread in enumerate(self._threads):
            if (isinstance(thread, Acquisition) and thread.ident is not None
                    and not thread.is_alive() and not self._stop.is_set()
                    and f"stage {thread.stage}" in hung):
                log.error("%s: acquisition thread ended; starting a new one", thread.sensor.name)
                self._threads[index] = thread.successor()
                self._threads[index].start()

    def _publish(self, state: ServiceState, facts: Facts) -> None:
        now_s = time.monotonic()
        reason = self.supervisor.reason if self.supervisor is not None else ""
        self.record.state(facts.uptime_s, state, reason)
        if state != self._previous_state and state in BLACKBOX_STATES:
            self._snapshot_quietly(BLACKBOX_STATES[state])
        self._previous_state = state
        if self.blackbox is not None:
            self.metrics.blackbox_held.set(self.blackbox.held())
        for name, is_up in facts.sensors_up.items():
            self.metrics.sensor_up.labels(name).set(1 if is_up else 0)
            self._health[name].check_rate(now_s)
        if self.link is not None and not self._stopping.is_set():
            self.link.set_status(state, facts.sensors_up, self._dusty())

    # --- wiring -------------------------------------------------------------------------

    def _create_sensors(self) -> set[str]:
        """Create every sensor and try to open it once; those that fail retry in their thread."""
        opened = set()
        for name in self.names:
            try:
                sensor = create_sensor(name, self.config, self.context)  # stereo: with depth
            except ImportError as exc:
                raise ConfigError(f"config key sensors.{name}.driver: backend "
                                  f"{self.config.sensors[name].driver!r} unavailable: "
                                  f"{exc}") from None
            self._sensors[name] = sensor
            try:
                sensor.open()
                opened.add(name)
            except SensorDisconnected as exc:
                log.warning("%s: not available at start (will retry): %s", name, exc)
        return opened


    def _sync_loop(self, frames: LatestFrames, mailbox: Mailbox[FrameSet]) -> None:
        enter_realtime(self.config.service.realtime_priority)
        sync = FrameSynchronizer(self.config.service.sync_tolerance_s,
                                 lambda sensor: self.metrics.drop(sensor, "sync_miss"))
        while not self._stop.is_set():
            self.heartbeats.beat(SYNC_STAGE)
            batch = frames.take_all(0.25)
            sets = [sync.offer(frame, self.live_sensors()) for frame in batch]
            if not batch:
                sets.append(sync.refresh(self.live_sensors()))
            for frame_set in sets:
                if frame_set is not None:
                    self.metrics.frame_sets.inc()
                    self.metrics.latency.labels("pairing").observe(
                        max(0.0, time.monotonic() - frame_set.timestamp_s))
                    mailbox.put(frame_set)
                    if self.blackbox is not None:
                        self.blackbox.offer(frame_set)
        self.heartbeats.unregister(SYNC_STAGE)

    def _processed(self, frame_set: FrameSet, plan: Plan) -> None:
        self._last_set = frame_set
        self.last_plan = plan
        latency_s = time.monotonic() - frame_set.timestamp_s
        self.record.plan(latency_s, len(plan.rocks))
        cloud = self.worker.last_cloud if self.worker is not None else None
        if cloud is not None:
            self.view.update(cloud.points_m, plan, frame_set.timestamp_s)
        if self._on_plan is not None:
            self._on_plan(frame_set, plan, latency_s)
        if not self.first_set_done.is_set():
            self.first_set_done.set()
            log.info("first frame set processed (%d rocks)", len(plan.rocks))

    def _reserve_heap(self) -> None:
        """`service.heap_reserve_mb` of free heap room faulted in `heap_reserve_after_s`
        after the sensors start (`edge.service.allocator.reserve_heap`): by then the black
        box, the queues and the stages' hand-overs hold what an ordinary pile needs, so
        the room is left for what a heavier one needs beyond it, and the resident set
        takes its one step at a time the log names instead of at the heaviest pile."""
        service = self.config.service
        if self._stop.wait(service.heap_reserve_after_s):
            return
        start_s = time.monotonic()
        reserved = reserve_heap(service.heap_reserve_mb)
        if reserved:
            log.info("heap reserve: %.0f MiB of free room faulted in (%.0f ms)",
                     reserved / MIB, 1000 * (time.monotonic() - start_s))

    def _registration_loop(self) -> None:
        """The registration residual every interval, off the supervisor's thread and out
        of this process (`ResidualWorker`): supervision and perception never wait for it."""
        interval_s = self.config.metrics.registration_interval_s
        timeout_s = max(interval_s, RESIDUAL_TIMEOUT_MIN_S)
        while not self._stop.wait(interval_s):
            frame_set = self._last_set
            if frame_set is None or len(frame_set.frames) < 2:
                continue
            try:
                rmse = self._residual.rmse_m(frame_set, self.transforms, timeout_s=timeout_s,
                                             halt=self._stop)
            except Exception:
                log.exception("registration residual of frame set %d failed", frame_set.id)
                continue
            if self._stop.is_set():
                return
            self.metrics.registration_rmse.set(float("nan") if rmse is None else rmse)
