"""systemd's notify protocol spoken directly over a unix datagram socket.

No libsystemd binding: the protocol is one datagram of newline-separated
KEY=VALUE lines to the socket named by NOTIFY_SOCKET (a path, or an abstract
name written with a leading '@'). Outside systemd the notifier is inert, so
the service runs the same under a terminal and under the unit.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    """Sends READY / STATUS / WATCHDOG / STOPPING to the service manager, if any."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = _socket_address(env.get("NOTIFY_SOCKET", ""))
        self.watchdog_interval_s = _watchdog_interval_s(env)
        self.sent: dict[str, int] = {"READY": 0, "WATCHDOG": 0, "STATUS": 0, "STOPPING": 0}
        self.errors = 0
        self._socket: socket.socket | None = None
        if self.address is not None:
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._socket is not None

    def ready(self, status: str = "") -> None:
        self._send("READY", "READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> None:
        self._send("STATUS", f"STATUS={text}")

    def watchdog(self) -> None:
        self._send("WATCHDOG", "WATCHDOG=1")

    def stopping(self, status: str = "stopping") -> None:
        self._send("STOPPING", f"STOPPING=1\nSTATUS={status}")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None

    def _send(self, kind: str, message: str) -> None:
        if self._socket is None or self.address is None:
            return
        try:
            self._socket.sendto(message.encode(), self.address)
            self.sent[kind] += 1
        except OSError as exc:
            # The manager may be restarting; a lost ping must not stop the service.
            self.errors += 1
            log.warning("notify socket %r: %s", self.address, exc.strerror or exc)


def _socket_address(value: str) -> str | bytes | None:
    """NOTIFY_SOCKET as a sendto() address: '@name' is the abstract namespace."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    log.warning("NOTIFY_SOCKET=%r is neither a path nor an abstract name; ignored", value)
    return None


def _watchdog_interval_s(env: dict[str, str] | os._Environ[str]) -> float | None:
    """Half of WATCHDOG_USEC, as sd_watchdog_enabled() advises; None when unset or not ours."""
    usec = env.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID", "")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r is not an integer; watchdog pings disabled", usec)
        return None
    return value / 2e6 if value > 0 else None
