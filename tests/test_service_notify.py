"""The systemd notify protocol against a real unix datagram socket."""

from __future__ import annotations

import os
import socket
import uuid
from pathlib import Path

import pytest

from edge.service.notify import Notifier


@pytest.fixture
def notify_socket(tmp_path: Path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2.0)
    yield str(path), sock
    sock.close()


def _messages(sock: socket.socket) -> list[str]:
    sock.settimeout(0.2)
    out = []
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except TimeoutError:
        return out


def test_ready_status_watchdog_and_stopping_arrive_as_datagrams(notify_socket) -> None:
    path, sock = notify_socket
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000"})
    notifier.ready("first frame set processed")
    notifier.status("OK: 2 sensors up")
    notifier.watchdog()
    notifier.stopping()
    notifier.close()
    assert _messages(sock) == [
        "READY=1\nSTATUS=first frame set processed",
        "STATUS=OK: 2 sensors up",
        "WATCHDOG=1",
        "STOPPING=1\nSTATUS=stopping",
    ]


def test_watchdog_interval_is_half_of_watchdog_usec() -> None:
    assert Notifier({"WATCHDOG_USEC": "10000000"}).watchdog_interval_s == pytest.approx(5.0)


def test_watchdog_usec_for_another_pid_is_not_ours() -> None:
    env = {"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert Notifier(env).watchdog_interval_s is None


def test_garbage_watchdog_usec_disables_pings_instead_of_crashing() -> None:
    assert Notifier({"WATCHDOG_USEC": "ten"}).watchdog_interval_s is None


def test_abstract_socket_name_with_at_sign_is_reached() -> None:
    name = f"rockbreaker-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2.0)
    try:
        notifier = Notifier({"NOTIFY_SOCKET": f"@{name}"})
        notifier.ready()
        assert sock.recv(4096) == b"READY=1"
        notifier.close()
    finally:
        sock.close()


def test_without_notify_socket_the_notifier_is_inert() -> None:
    notifier = Notifier({})
    notifier.ready()
    notifier.watchdog()
    assert not notifier.enabled
    assert notifier.sent["READY"] == 0


def test_a_vanished_socket_is_counted_not_raised(tmp_path: Path) -> None:
    notifier = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    notifier.watchdog()
    assert notifier.errors == 1
    assert notifier.sent["WATCHDOG"] == 0
