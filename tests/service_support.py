"""Helpers of the tests that run the service or its parts: a test config with a bus
channel of its own, the running service with its bus observed, event waits, metric
reads, and stand-ins for the boom link and the target gate."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import pytest

from edge.boomlink import dbc_path
from edge.cli import main
from edge.config import Config, load_config
from edge.model import Plan, ServiceState
from edge.service.app import App

#: generous deadlines: the suite must pass on a loaded 2-core machine (waits end early)
STARTUP_S = 120.0
PATIENT_S = 60.0
#: an `edge run` process's start to its first frame set: a fresh interpreter's imports,
#: the loops' cache loaded and the simulated station's two children started, all at the
#: test's niceness; at a load average of 18-21 that outlasted 120 s
PROCESS_STARTUP_S = 300.0
#: for the tests whose subject is not sensor loss: at a load average of 10-20 the
#: in-process world delivered 1.4-7.8 of its 10 Hz with gaps over the default 1 s, and a
#: sensor declared down between two frames turned the state FAULT (no targets) and back
LOSS_TOLERANT = "[health]\nsensor_lost_s = 10.0\n"


@dataclass(frozen=True)
class BusEvent:
    t_s: float
    name: str
    signals: dict


class BusObserver:
    """Decodes EDGE_STATUS and EDGE_TARGET with cantools from the link's own DBC."""

    def __init__(self, channel: str) -> None:
        self.db = cantools.database.load_file(str(dbc_path()))
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.events: list[BusEvent] = []
        self.transitions: list[str] = []
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._done.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            try:
                message = self.db.get_message_by_frame_id(msg.arbitration_id)
            except KeyError:
                continue
            if message.name == "BOOM_STATUS":
                continue
            signals = message.decode(msg.data, decode_choices=False)
            # stamped when sent (the virtual bus's wall-clock stamp), on the monotonic
            # clock the tests' windows use: an observer thread starved on a loaded machine
            # must not count a frame sent before a window as sent inside it
            sent_s = time.monotonic() - max(0.0, time.time() - msg.timestamp)
            with self._lock:
                self.events.append(BusEvent(sent_s, message.name, signals))

    def close(self) -> None:
        self._done.set()
        self._thread.join(2.0)
        self.bus.shutdown()

    def snapshot(self) -> list[BusEvent]:
        with self._lock:
            return list(self.events)

    def states(self) -> list[ServiceState]:
        """The EDGE_STATUS states in order, consecutive repeats collapsed."""
        out: list[ServiceState] = []
        for event in self.snapshot():
            if event.name == "EDGE_STATUS":
                state = ServiceState(event.signals["State"])
                if not out or out[-1] != state:
                    out.append(state)
        return out

    def states_since_ok(self) -> list[ServiceState]:
        """`states` from the first OK on: what a scripted fault did, whatever the start-up
        went through (on a loaded machine a station's start can outlast the BOOT grace)."""
        states = self.states()
        return states[states.index(ServiceState.OK):] if ServiceState.OK in states else []

    def last_state(self) -> ServiceState | None:
        states = self.states()
        return states[-1] if states else None

    def targets_by_state(self) -> dict[ServiceState, int]:
        """EDGE_TARGET frames counted under the state of the EDGE_STATUS before them."""
        counts: dict[ServiceState, int] = {}
        state = None
        for event in self.snapshot():
            if event.name == "EDGE_STATUS":
                state = ServiceState(event.signals["State"])
            elif event.name == "EDGE_TARGET" and state is not None:
                counts[state] = counts.get(state, 0) + 1
        return counts

    def targets_after(self, state: ServiceState) -> int:
        """EDGE_TARGET frames sent after the first EDGE_STATUS in `state`."""
        seen = False
        count = 0
        for event in self.snapshot():
            if event.name == "EDGE_STATUS" and event.signals["State"] == state:
                seen = True
            elif event.name == "EDGE_TARGET" and seen:
                count += 1
        return count


def service_config(tmp_path: Path, extra: str = "", rate_hz: float = 10.0) -> Config:
    """The default config with test-friendly overrides and a bus channel of its own.

    The simulated world runs in the test's process (`[sim] process = false`): what these
    tests script are the sensors' faults, the link's and the stages', not the station's.
    A station's two children cost 5-8 s of CPU to start and close, and on a loaded
    machine, niced to 19, tens of seconds of wall; the station has its own tests
    (test_sim_station.py) and runs in the `edge run` process tests and the soak."""
    path = tmp_path / "site.toml"
    path.write_text(f"""
[sensors.left]
rate_hz = {rate_hz}
[sensors.right]
rate_hz = {rate_hz}
[can]
channel = "svc-{uuid.uuid4().hex[:12]}"
[metrics]
port = 0
[ui]
port = 0
[sim]
process = false
[blackbox]
directory = "{tmp_path / 'blackbox'}"
{extra}
""")
    return load_config(path)


class _Transitions(logging.Handler):
    """The supervisor's "state A -> B (reason)" lines, for assertion messages."""

    def __init__(self, into: list[str]) -> None:
        super().__init__(logging.INFO)
        self.into = into

    def emit(self, record: logging.LogRecord) -> None:
        self.into.append(record.getMessage())


@contextlib.contextmanager
def running(config: Config, environ: dict[str, str] | None = None
            ) -> Iterator[tuple[App, BusObserver]]:
    observer = BusObserver(config.can.channel)
    handler = _Transitions(observer.transitions)
    supervisor_log = logging.getLogger("edge.service.supervisor")
    supervisor_log.addHandler(handler)
    level = supervisor_log.level
    supervisor_log.setLevel(logging.INFO)
    app = App(config, environ=environ or {})
    try:
        app.start()
        # the faults' clock starts at the first read (seconds after start when loaded)
        assert app.first_set_done.wait(STARTUP_S), f"no frame set in {STARTUP_S:.0f} s"
        yield app, observer
    finally:
        app.stop()
        time.sleep(0.1)
        observer.close()
        supervisor_log.removeHandler(handler)
        supervisor_log.setLevel(level)


def refused_run(site: Path, capsys: pytest.CaptureFixture[str],
                caplog: pytest.LogCaptureFixture) -> str:
    """`edge run --config site` in this process, refused at its start: exit 2, one line
    on stderr, nothing logged at ERROR on the way out (what `--log-level ERROR` would
    have printed too); that line. The conftest checks that no child outlived it.
    (One `edge run` process test, test_service_stop's, covers the real process; each
    of these refusals in a process of its own cost 2 s of imports.)"""
    capsys.readouterr()
    with caplog.at_level(logging.ERROR):
        status = main(["run", "--config", str(site), "--duration", "5"])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert status == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert not [record for record in caplog.records if record.levelno >= logging.ERROR], \
        caplog.text
    return lines[0]


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def counter(app: App, name: str, **labels: str) -> float:
    value = app.metrics.registry.get_sample_value(name, labels)
    return 0.0 if value is None else value


class RecordingLink:
    def __init__(self) -> None:
        self.offered: list[Plan] = []

    def ready_for_plan(self, frame_set_timestamp_s: float) -> bool:
        return True

    def offer_plan(self, plan: Plan) -> int | None:
        self.offered.append(plan)
        return len(self.offered)


class PassGate:
    """Confirms whatever it is given (the real gate's rules have their own tests)."""

    def update(self, plan: Plan, now_s: float, *, allowed: bool) -> Plan:
        return plan if allowed else Plan(plan.frame_set_id, plan.timestamp_s, plan.rocks,
                                          plan.oversize, [])
