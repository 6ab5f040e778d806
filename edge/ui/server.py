"""The operator view's HTTP server: the live page, the JSON API, the view as PNG.

    GET  /                 the live page (shipped with the package, no CDN)
    GET  /api/plan         the current plan (`LiveView.plan_json`)
    GET  /api/health       state, checks, sensors, boom link, plan age
    GET  /api/view.png     the rendered view (?layer=height: the bare height map)
    POST /api/snapshot     write the black box now

Read-only but for the snapshot. On a loopback address anyone on the machine may
read; on any other address every request must carry the configured token
(`Authorization: Bearer TOKEN`, or `?token=TOKEN` for the page itself), else
401. The standard library's threading server: one thread per request, none of
them the loop's.
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from edge.ui.access import is_loopback
from edge.ui.live import API_VERSION, LiveView

log = logging.getLogger(__name__)


class SnapshotUnavailable(Exception):
    """The black box cannot write now (disabled, or a snapshot already being written)."""


class OperatorServer:
    """Serves `view` and the `health` / `snapshot` callables on `host`:`port` (0: any)."""

    def __init__(self, host: str, port: int, token: str, view: LiveView,
                 health: Callable[[], dict[str, Any]],
                 snapshot: Callable[[str], str]) -> None:
        if not is_loopback(host) and not token:
            raise ValueError(f"binding to {host} requires a token")
        self._token = token if not is_loopback(host) else ""
        self.view, self.health, self.snapshot = view, health, snapshot
        page = resources.files("edge.ui").joinpath("static/index.html").read_bytes()
        server = self

        class Handler(_Handler):
            owner = server
            page_bytes = page

        self._httpd = ThreadingHTTPServer((host, port), Handler)
        self._httpd.daemon_threads = True
        self.port = int(self._httpd.server_address[1])
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="ui",
                                        kwargs={"poll_interval": 0.2}, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        if self._thread.ident is not None:
            self._httpd.shutdown()
            self._thread.join(5.0)
        self._httpd.server_close()

    def authorised(self, header: str | None, query_token: str | None) -> bool:
        if not self._token:
            return True
        offered = query_token or ""
        if header and header.startswith("Bearer "):
            offered = header.removeprefix("Bearer ")
        return hmac.compare_digest(offered.encode(), self._token.encode())


class _Handler(BaseHTTPRequestHandler):
    owner: OperatorServer
    page_bytes: bytes
    server_version = "rockbreaker-edge"

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        if not self._allowed(query):
            return
        if url.path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, "text/html; charset=utf-8", self.page_bytes)
        elif url.path == "/api/plan":
            self._json(HTTPStatus.OK, self.owner.view.plan_json())
        elif url.path == "/api/health":
            self._json(HTTPStatus.OK, {"api": API_VERSION, **self.owner.health()})
        elif url.path == "/api/view.png":
            layer = query.get("layer", ["view"])[0]
            if layer not in ("view", "height"):
                self._json(HTTPStatus.BAD_REQUEST, {"api": API_VERSION,
                                                    "error": f"unknown layer {layer!r}"})
                return
            png = self.owner.view.png(layer)
            if png is None:
                self._json(HTTPStatus.SERVICE_UNAVAILABLE,
                           {"api": API_VERSION, "error": "no plan yet"})
            else:
                self._send(HTTPStatus.OK, "image/png", png)
        else:
            self._json(HTTPStatus.NOT_FOUND, {"api": API_VERSION, "error": "not found"})

    def do_POST(self) -> None:  # noqa: N802
        url = urlsplit(self.path)
        if not self._allowed(parse_qs(url.query)):
            return
        if url.path != "/api/snapshot":
            self._json(HTTPStatus.METHOD_NOT_ALLOWED, {"api": API_VERSION,
                                                       "error": "read-only"})
            return
        try:
            path = self.owner.snapshot("request")
        except SnapshotUnavailable as exc:
            self._json(HTTPStatus.SERVICE_UNAVAILABLE, {"api": API_VERSION, "error": str(exc)})
            return
        self._json(HTTPStatus.ACCEPTED, {"api": API_VERSION, "snapshot": path})

    def do_PUT(self) -> None:  # noqa: N802
        self._json(HTTPStatus.METHOD_NOT_ALLOWED, {"api": API_VERSION, "error": "read-only"})

    do_DELETE = do_PATCH = do_PUT  # noqa: N815

    def _allowed(self, query: dict[str, list[str]]) -> bool:
        token = query.get("token", [None])[0]
        if self.owner.authorised(self.headers.get("Authorization"), token):
            return True
        self._json(HTTPStatus.UNAUTHORIZED, {"api": API_VERSION, "error": "token required"})
        return False

    def _json(self, status: HTTPStatus, body: dict[str, Any]) -> None:
        self._send(status, "application/json", json.dumps(body).encode())

    def _send(self, status: HTTPStatus, content_type: str, body: bytes) -> None:
        try:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the page was closed mid-response

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
        log.debug("%s %s", self.address_string(), format % args)
