"""Clean stop: SIGTERM in the middle of a plan sends STOPPING on the bus and exits 0, both
in-process (the real signal path of App.run) and as the `edge run` process systemd starts."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import can
import cantools
from service_support import (
    LOSS_TOLERANT,
    PATIENT_S,
    PROCESS_STARTUP_S,
    STARTUP_S,
    BusObserver,
    refused_run,
    service_config,
    wait_for,
)

from edge.boomlink import dbc_path
from edge.model import ServiceState
from edge.service.app import STOP_BUDGET_S, App
from edge.service.stop_budget import StopBudget

ROOT = Path(__file__).resolve().parent.parent


def test_sigterm_mid_plan_sends_stopping_and_run_returns_zero(tmp_path: Path) -> None:
    config = service_config(tmp_path, LOSS_TOLERANT)
    bus = BusObserver(config.can.channel)
    sent_at: list[int] = []

    def terminate_mid_plan() -> None:
        wait_for(lambda: any(e.name == "EDGE_TARGET" for e in bus.snapshot()), STARTUP_S,
                 "a plan on the bus")
        sent_at.append(len(bus.snapshot()))
        os.kill(os.getpid(), signal.SIGTERM)

    handler_before = signal.getsignal(signal.SIGTERM)
    killer = threading.Thread(target=terminate_mid_plan, daemon=True)
    killer.start()
    try:
        status = App(config, environ={}).run(duration_s=STARTUP_S + PATIENT_S)
        killer.join(1.0)
        time.sleep(0.2)
    finally:
        bus.close()
    assert status == 0
    assert sent_at, "SIGTERM was never sent"
    statuses = [e for e in bus.snapshot() if e.name == "EDGE_STATUS"]
    assert ServiceState(statuses[-1].signals["State"]) == ServiceState.STOPPING
    last_target = max(i for i, e in enumerate(bus.snapshot()) if e.name == "EDGE_TARGET")
    first_stopping = next(i for i, e in enumerate(bus.snapshot()) if e.name == "EDGE_STATUS"
                          and e.signals["State"] == ServiceState.STOPPING)
    assert last_target < first_stopping
    assert signal.getsignal(signal.SIGTERM) is handler_before


def _notify_socket(path: Path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.2)
    return sock


def _drain(sock: socket.socket, into: list[tuple[float, str]]) -> None:
    while True:
        try:
            into.append((time.monotonic(), sock.recv(4096).decode()))
        except TimeoutError:
            return


def test_edge_run_process_becomes_ok_serves_clean_metrics_and_stops_on_sigterm(
        tmp_path: Path) -> None:
    """The default config (30 fps sim sensors) as systemd runs it: notify socket, CAN log.
    How soon it is OK is the service benchmark's figure: on a loaded machine it takes
    many times its idle time, so the deadlines here are only generous."""
    can_log = tmp_path / "can.log"
    site = tmp_path / "site.toml"
    site.write_text(f'[metrics]\nport = 0\n[ui]\nport = 0\n[can]\nlog = "{can_log}"\n'
                    + LOSS_TOLERANT)
    sock = _notify_socket(tmp_path / "notify.sock")
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify.sock"),
           "WATCHDOG_USEC": "4000000"}
    proc = subprocess.Popen([sys.executable, "-m", "edge", "run", "--config", str(site)],
                            cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    messages: list[tuple[float, str]] = []
    stderr_lines: list[str] = []
    reader = threading.Thread(target=lambda: stderr_lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + PROCESS_STARTUP_S
        while not any("READY=1" in text for _, text in messages):
            assert time.monotonic() < deadline, "no READY=1:\n" + "".join(stderr_lines)
            assert proc.poll() is None, "edge run died:\n" + "".join(stderr_lines)
            _drain(sock, messages)
        port = int(next(m.group(1) for line in stderr_lines
                        if (m := re.search(r"metrics on http://127\.0\.0\.1:(\d+)/", line))))
        url = f"http://127.0.0.1:{port}/metrics"

        def plans_sent() -> bool:
            text = urllib.request.urlopen(url, timeout=5).read().decode()
            return re.search(r"^rockbreaker_plans_sent_total [1-9]", text, re.M) is not None

        wait_for(plans_sent, PROCESS_STARTUP_S, "a plan sent (mid-plan)")
        exposition = urllib.request.urlopen(url, timeout=5).read().decode()
        proc.send_signal(signal.SIGTERM)
        signalled_s = time.monotonic()
        status = proc.wait(timeout=PATIENT_S)
        stop_s = time.monotonic() - signalled_s
        _drain(sock, messages)
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    assert status == 0, "".join(stderr_lines)
    # within the unit's stop timeout, past which systemd kills it (a simulated station's
    # children tearing their interpreters down at nice 19 once took 20 s of it)
    assert stop_s < _unit_timeout_stop_s(), "".join(stderr_lines)
    assert any("STATUS=OK" in text for _, text in messages)
    assert any(text.startswith("STOPPING=1") for _, text in messages)
    assert any(text == "WATCHDOG=1" for _, text in messages)
    check = subprocess.run(["promtool", "check", "metrics"], input=exposition,
                           capture_output=True, text=True, check=False)
    assert check.returncode == 0 and not (check.stdout + check.stderr).strip(), check.stdout
    db = cantools.database.load_file(str(dbc_path()))
    status_id = db.get_message_by_name("EDGE_STATUS").frame_id
    states = [db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)["State"]
              for msg in can.LogReader(str(can_log)) if msg.arbitration_id == status_id]
    assert states[-1] == ServiceState.STOPPING
    assert ServiceState.OK in states


def _unit_timeout_stop_s() -> float:
    unit = (ROOT / "deploy" / "rockbreaker-edge.service").read_text()
    return float(re.search(r"^TimeoutStopSec=(\d+)$", unit, re.M).group(1))


def test_edge_run_with_the_metrics_port_taken_exits_2_with_one_line(tmp_path: Path, capsys,
                                                                   caplog) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        site = tmp_path / "site.toml"
        site.write_text(f"[metrics]\nport = {port}\n[ui]\nport = 0\n")
        line = refused_run(site, capsys, caplog)
    assert f"metrics.port: cannot listen on 127.0.0.1:{port}" in line


def test_edge_run_with_a_missing_calibration_file_exits_2_after_cleaning_up(
        tmp_path: Path, capsys, caplog) -> None:
    site = tmp_path / "site.toml"
    missing = tmp_path / "nowhere" / "calibration.toml"
    site.write_text(f'[metrics]\nport = 0\n[ui]\nport = 0\n[calibration]\nfile = "{missing}"\n')
    assert str(missing) in refused_run(site, capsys, caplog)


def test_every_wait_of_a_stop_draws_on_one_budget_within_the_units_stop_timeout():
    now_s = [0.0]
    budget = StopBudget(15.0, clock=lambda: now_s[0])
    assert budget.wait_s(5.0) == 5.0
    now_s[0] = 12.0  # three threads stuck 4 s each
    assert budget.wait_s(5.0) == 3.0
    now_s[0] = 16.0
    assert budget.wait_s(30.0) == 0.0  # the black box's wait included
    # seconds left after the budget for the sensors' close and the link's STOPPING frames
    assert _unit_timeout_stop_s() >= STOP_BUDGET_S + 3.0
