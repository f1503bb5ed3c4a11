"""`grains foxglove`: the live rover graph in Foxglove, over the Foxglove WebSocket protocol (loopback only).

  grains foxglove [--connect tcp/127.0.0.1:7447] [--credentials FILE] [--port 8765] [--duration-s S]

A client of the rover router: every key the logger records is forwarded as it arrives, on the same
channel names, JSON schemas and Foxglove views (/foxglove/map, /foxglove/objects, ...) as the
logger's MCAP bags (services/logger/foxglove.py), so deploy/foxglove/grains_layout.json works live
and on a bag alike. Needs the `foxglove` extra (pip install -e '.[foxglove]': foxglove-sdk).
"""
from __future__ import annotations

import threading
import time


def register(sub) -> None:
    p = sub.add_parser("foxglove", help="serve the live rover graph to Foxglove on ws://127.0.0.1:PORT (foxglove-sdk)")
    p.add_argument("--connect", default=None, help="rover router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--credentials", default=None, help="file with user:password for the router")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port on 127.0.0.1 (0 = a free one)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: Ctrl-C)")
    p.set_defaults(func=run)


class FoxgloveBridge:
    """(key, payload) records in; Foxglove channels of a foxglove.Context out (created on first use)."""

    def __init__(self, context, topics=None):
        import foxglove

        from services.logger import foxglove as views
        from shared import topics as T

        self._fg, self._views, self._T = foxglove, views, T
        self.context = context
        self.topics = topics if topics is not None else T.logged_topics()
        self._view = views.FoxgloveView()
        self._channels: dict[str, object] = {}
        self._lock = threading.Lock()          # zenoh callbacks arrive on several threads
        self.forwarded = 0

    def _channel(self, topic: str, schema_name: str, schema_data: bytes):
        ch = self._channels.get(topic)
        if ch is None:
            schema = self._fg.Schema(name=schema_name, encoding="jsonschema", data=schema_data)
            ch = self._channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding="json",
                                                          context=self.context)
        return ch

    def on_record(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        from services.logger.core import schema_bytes

        t = next((t for t in self.topics if t.matches(key)), None)
        if t is None:
            return
        now = log_time_ns or time.time_ns()
        with self._lock:
            self._channel(key, t.type.SCHEMA, schema_bytes(t)).log(payload, log_time=now)
            for topic, schema_name, data in self._view.derive(t.name, payload):
                self._channel(topic, schema_name, self._views.schema_bytes(schema_name)).log(data, log_time=now)
            self.forwarded += 1


def run(args) -> int:
    from services.tools.cli.errors import CliError
    from shared.bus import open_cli_bus
    from shared.zenoh_config import DEFAULT_ROVER_PORT, endpoint

    try:
        import foxglove
    except ImportError:
        raise CliError("foxglove-sdk is not installed: pip install -e '.[foxglove]'") from None
    ep = args.connect or endpoint(DEFAULT_ROVER_PORT)
    try:
        bus = open_cli_bus("grains_foxglove", ep, args.credentials, retry_s=2.0)
    except ConnectionError:
        raise CliError(f"no router at {ep}: is the graph up (grains up)?") from None
    context = foxglove.Context()
    server = foxglove.start_server(name="grains", host="127.0.0.1", port=args.port, context=context)
    bridge = FoxgloveBridge(context)
    t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
    try:
        print(f"Foxglove: open ws://127.0.0.1:{server.port} (Open connection > Foxglove WebSocket); "
              f"layout deploy/foxglove/grains_layout.json", flush=True)
        with bus:
            for t in bridge.topics:
                bus.subscribe_raw(t.pattern, lambda key, payload: bridge.on_record(key, payload))
            while t_end is None or time.monotonic() < t_end:
                time.sleep(0.2)     # the bridge runs on the bus callbacks; this only waits for the end
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    print(f"forwarded {bridge.forwarded} messages", flush=True)
    return 0
