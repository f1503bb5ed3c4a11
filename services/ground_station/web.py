"""The ground station's live page: a small HTTP server on 127.0.0.1 (standard library only).

  GET  /                 the page (services/ground_station/static/index.html, app.js, style.css)
  GET  /api/state        the whole LiveModel state as JSON
  GET  /api/events       server-sent events: `state` (all) on connect, then `update` (new datums and
                         the small lists) whenever the model changes, at least once a second (the
                         page takes the server's time from it: staleness is judged on ground time)
  POST /api/ack          {"alarm_id": N, "operator": "name"}: acknowledge; the record goes to `on_ack`
                         (the ground station stores it in its ledger) before the answer
Why http.server: one page, a few JSON routes and one SSE stream per viewer; a threading server
does that without a dependency (SSE needs no handshake, unlike a WebSocket), and the data
model stays in live.py, where unit tests drive it without sockets.
"""
from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Callable

from services.ground_station.live import LiveModel

STATIC = {"/": ("index.html", "text/html; charset=utf-8"), "/app.js": ("app.js", "text/javascript; charset=utf-8"),
          "/style.css": ("style.css", "text/css; charset=utf-8")}
HEARTBEAT_S = 1.0


class LiveHub:
    """The model behind a lock; viewers wait on its condition for changes."""

    def __init__(self, model: LiveModel, clock: Callable[[], int] = time.time_ns):
        self.model = model
        self.clock = clock
        self.cond = threading.Condition()
        self.closed = False

    def update(self, fn) -> None:
        with self.cond:
            fn(self.model)
            self.cond.notify_all()

    def snapshot(self, since_datum: int = 0) -> dict:
        with self.cond:
            return self.model.state(self.clock(), since_datum)

    def wait_change(self, version: int, timeout_s: float) -> None:
        with self.cond:
            if self.model.version == version and not self.closed:
                self.cond.wait(timeout_s)

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()


def _handler(hub: LiveHub, on_ack: Callable[[dict], None]):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, fmt, *args):     # the service log is not an access log
            pass

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):
            path = self.path.split("?", 1)[0]
            if path in STATIC:
                name, ctype = STATIC[path]
                body = resources.files("services.ground_station").joinpath("static", name).read_bytes()
                return self._send(200, body, ctype)
            if path == "/api/state":
                return self._send(200, json.dumps(hub.snapshot()).encode(), "application/json")
            if path == "/api/events":
                return self._events()
            self._send(404, b"not found", "text/plain")

        def _events(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            state = hub.snapshot()
            try:
                self.wfile.write(b"event: state\ndata: " + json.dumps(state).encode() + b"\n\n")
                self.wfile.flush()
                last = state["last_datum"]
                while not hub.closed:
                    hub.wait_change(state["version"], HEARTBEAT_S)
                    state = hub.snapshot(since_datum=last)
                    last = state["last_datum"]
                    self.wfile.write(b"event: update\ndata: " + json.dumps(state).encode() + b"\n\n")
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError):
                pass        # the viewer went away
            self.close_connection = True

        def do_POST(self):
            if self.path != "/api/ack":
                return self._send(404, b"not found", "text/plain")
            try:
                n = int(self.headers.get("Content-Length", "0"))
                req = json.loads(self.rfile.read(min(n, 4096)) or b"{}")
                alarm_id, operator = int(req["alarm_id"]), str(req.get("operator", "operator"))[:40]
            except (ValueError, KeyError, TypeError):
                return self._send(400, b'{"error": "want {\\"alarm_id\\": N, \\"operator\\": name}"}', "application/json")
            rec = {}
            hub.update(lambda m: rec.update(m.ack(alarm_id, operator, hub.clock()) or {}))
            if not rec:
                return self._send(409, b'{"error": "unknown or already acknowledged"}', "application/json")
            on_ack(rec)
            self._send(200, json.dumps(rec).encode(), "application/json")

    return Handler


class GroundWeb:
    """Serve the page for `hub` on 127.0.0.1:port (0 = any free port) in a background thread."""

    def __init__(self, hub: LiveHub, port: int = 0, on_ack: Callable[[dict], None] = lambda rec: None):
        self.hub = hub
        self.server = ThreadingHTTPServer(("127.0.0.1", port), _handler(hub, on_ack))
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/"
        self._thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="ground-web", daemon=True)

    def start(self) -> "GroundWeb":
        self._thread.start()
        return self

    def close(self) -> None:
        self.hub.close()
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(timeout=2.0)
