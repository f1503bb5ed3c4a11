"""`grains bag info|export|replay|recover`: inspect, convert, republish and salvage MCAP recordings.

  grains bag info FILE [--json]                       keys, counts, rates, duration, schemas
  grains bag export FILE --key K --csv OUT            one key (or registry name) as flat CSV
  grains bag replay FILE [--rate 1|N|max] [--connect EP] [--keys K ...]
                                                      republish unchanged (put_raw), recorded timing / rate
  grains bag recover FILE [--out FILE]                salvage the complete chunks of a crashed recording
"""
from __future__ import annotations

import json
import math

from services.tools.cli.errors import CliError


def register(sub) -> None:
    p = sub.add_parser("bag", help="inspect, export, replay and recover MCAP recordings")
    bsub = p.add_subparsers(dest="bag_command", required=True)

    i = bsub.add_parser("info", help="keys, message counts, rates, duration, schemas")
    i.add_argument("file")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=run_info)

    e = bsub.add_parser("export", help="export one key as CSV (wrench: t_s, fx_N, fy_N first)")
    e.add_argument("file")
    e.add_argument("--key", required=True, help="zenoh key, key expression or registry topic name")
    e.add_argument("--csv", required=True, help="output CSV file")
    e.set_defaults(func=run_export)

    r = bsub.add_parser("replay", help="republish a recording with its original timing")
    r.add_argument("file")
    r.add_argument("--rate", default="1", help="time scale: 1 = real time, N = N times faster, max = no pacing")
    r.add_argument("--connect", default=None, help="router endpoint (default: the rover router)")
    r.add_argument("--keys", nargs="+", default=None, help="only these keys / key expressions / topic names")
    r.add_argument("--source", default="bag_replay", help="bus source name of this replayer")
    r.set_defaults(func=run_replay)

    c = bsub.add_parser("recover", help="salvage every complete chunk of a file whose writer died")
    c.add_argument("file")
    c.add_argument("--out", default=None, help="recovered file (default FILE stem + .recovered.mcap)")
    c.set_defaults(func=run_recover)


def _existing(path: str) -> str:
    from pathlib import Path

    if not Path(path).is_file():
        raise CliError(f"no such file: {path}")
    return path


def run_info(args) -> int:
    from shared import bag

    try:
        bi = bag.info(_existing(args.file))
    except bag.BagError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(bi.as_dict(), indent=1) if args.json else bag.format_info(bi))
    return 0


def run_export(args) -> int:
    from shared import bag

    try:
        n = bag.export_csv(_existing(args.file), args.key, args.csv)
    except bag.BagError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {n} rows to {args.csv}")
    return 0


def parse_rate(text: str) -> float:

    if text.lower() in ("max", "inf"):
        return math.inf
    try:
        rate = float(text)
    except ValueError:
        raise CliError(f"--rate must be a number or 'max', not {text!r}") from None
    if not rate > 0:
        raise CliError("--rate must be > 0")
    return rate


REPLAY_LINGER_S = 1.0
REPLAY_MATCH_S = 2.0     # longest wait for the network to report the subscribers it knows of


def _declare_replay_publishers(bus, info, keys) -> dict:
    """One publisher per recorded key, all declared before the first message is sent: a publisher
    declared at its key's first message can lose that message while its declaration travels."""
    from shared import bag
    from shared import topics as T

    wanted = bag.key_filter(keys)
    publishers = {}
    for ch in info.channels:
        if not wanted(ch.key):
            continue
        topic = T.topic_for_key(ch.key)
        if topic is None:
            raise CliError(f"recorded key {ch.key!r} is not in the topic registry")
        # block: a replay delivers every recorded message, also of keys the rover lets drop
        # (a CPU-hog suite run lost 4 of 115 at --rate 10)
        publishers[ch.key] = bus.publisher(topic, block=True, **bag.key_parts(topic, ch.key))
    return publishers


def _await_matching(publishers, stop, timeout_s: float = REPLAY_MATCH_S) -> None:
    """Wait until every publisher has a matching subscriber, or `timeout_s`: keys nobody listens
    to are replayed anyway (zenoh drops them at the source), so the wait is only bounded."""
    import time

    deadline = time.monotonic() + timeout_s
    while not stop.is_set() and time.monotonic() < deadline:
        if all(p.matched() is not False for p in publishers):
            return
        stop.wait(0.02)


def run_replay(args) -> int:
    import signal
    import threading

    from shared import bag
    from shared.bus import ZenohBus
    from shared.zenoh_config import DEFAULT_ROVER_PORT, client_config, endpoint

    rate = parse_rate(args.rate)
    path = _existing(args.file)
    try:
        info = bag.info(path)      # fail early, with the bag's own message, on an unfinished file
    except bag.BagError as exc:
        raise CliError(str(exc)) from None
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        bus = ZenohBus(args.source, client_config(args.connect or endpoint(DEFAULT_ROVER_PORT)), retry_s=3.0)
    except ConnectionError as exc:
        raise CliError(str(exc)) from None
    try:
        publishers = _declare_replay_publishers(bus, info, args.keys)
        _await_matching(publishers.values(), stop)
    except CliError:
        bus.close()
        raise

    def sink(key: str, payload: bytes) -> None:
        publishers[key].put_raw(payload)

    try:
        n = bag.replay(path, sink, rate=rate, topics=args.keys, stop=stop.is_set,
                       sleep=lambda dt: stop.wait(dt))
        # zenoh has no flush: closing the session at once can drop what is still queued to send (a
        # CPU-hog suite run received 111 and 113 of 115 at --rate 10); linger as a socket would
        stop.wait(REPLAY_LINGER_S)
    finally:
        bus.close()
    print(f"replayed {n} messages from {path} at rate {args.rate}")
    return 0


def run_recover(args) -> int:
    from pathlib import Path

    from shared import bag

    src = Path(_existing(args.file))
    out = args.out or str(src.with_name(src.stem + ".recovered.mcap"))
    try:
        rep = bag.recover(src, out)
    except bag.BagError as exc:
        raise CliError(str(exc)) from None
    print(f"recovered {rep.messages} messages on {rep.channels} channel(s) ({rep.schemas} schemas) "
          f"into {rep.out}; salvage stopped at: {rep.stopped_by}")
    return 0
