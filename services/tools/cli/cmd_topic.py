"""`grains status` and `grains topic list|echo|hz`: look at a running graph, in the spirit of ros2 topic."""
from __future__ import annotations

import json
import threading
import time

from services.tools.cli.errors import CliError


def _connect_arg(p) -> None:
    p.add_argument("--connect", default=None, help="router endpoint (default: the rover router of the registry)")
    p.add_argument("--credentials", default=None,
                   help="credentials directory (the operator's file is used) or a user:password file")


def register(sub) -> None:
    s = sub.add_parser("status", help="alive services, their publish rates, restarts and rejected messages")
    _connect_arg(s)
    s.add_argument("--ground-connect", default=None,
                   help="ground router endpoint (default: the registry's; skipped if none answers)")
    s.add_argument("--window", type=float, default=2.0, help="seconds of heartbeats to measure rates over")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=run_status)

    t = sub.add_parser("topic", help="keys of the registry: list, echo, hz")
    tsub = t.add_subparsers(dest="topic_cmd", required=True)
    tl = tsub.add_parser("list", help="every key with its type, rate, QoS; --live adds what is flowing")
    _connect_arg(tl)
    tl.add_argument("--live", action="store_true", help="listen for --window s and show measured rates")
    tl.add_argument("--window", type=float, default=2.0)
    tl.set_defaults(func=run_topic_list)
    te = tsub.add_parser("echo", help="decoded messages as JSON lines")
    _connect_arg(te)
    te.add_argument("key", help="a topic name (e.g. wrench) or a key expression (rover/ft/wrench, rover/**)")
    te.add_argument("-n", "--count", type=int, default=0, help="stop after N messages (0 = until Ctrl-C)")
    te.add_argument("--timeout", type=float, default=0.0, help="stop after S seconds (0 = never)")
    te.set_defaults(func=run_topic_echo)
    th = tsub.add_parser("hz", help="measured rate of a key")
    _connect_arg(th)
    th.add_argument("key")
    th.add_argument("--window", type=float, default=5.0)
    th.set_defaults(func=run_topic_hz)


def _bus(args, name: str):
    from shared.bus import open_cli_bus
    from shared.process_registry import load_registry
    from shared.zenoh_config import endpoint

    ep = args.connect or endpoint(load_registry().routers["rover"].port)
    try:
        return open_cli_bus(name, ep, args.credentials)
    except ConnectionError as exc:
        raise CliError(f"no router at {ep}: is the graph running? ({exc})") from None


def _resolve(key: str):
    """A topic name or key expression -> (key expression, Topic or None)."""
    from shared import topics as T

    if key in T.TOPICS:
        return T.TOPICS[key].pattern, T.TOPICS[key]
    return key, T.topic_for_key(key)


def run_topic_list(args) -> int:
    from shared import topics as T

    counts: dict[str, int] = {}
    if args.live:
        bus = _bus(args, "grains-topic")
        lock = threading.Lock()

        def on_any(key, _payload):
            with lock:
                counts[key] = counts.get(key, 0) + 1
        bus.subscribe_raw("**", on_any)
        time.sleep(args.window)   # measuring window, not synchronisation
        bus.close()
    print(f"{'name':18s} {'key':30s} {'type':24s} {'rate':>7s} {'qos':28s} log sum" + ("  live Hz" if args.live else ""))
    for t in T.TOPICS.values():
        q = f"{t.qos.priority}/{t.qos.congestion}{'/express' if t.qos.express else ''}"
        rate = f"{t.rate_hz:g}" if t.rate_hz else "event"
        line = (f"{t.name:18s} {t.key_template:30s} {t.type.__name__:24s} {rate:>7s} {q:28s} "
                f"{'y' if t.logged else '-':>3s} {'y' if t.summarised else '-':>3s}")
        if args.live:
            n = sum(c for k, c in counts.items() if t.matches(k))
            line += f"  {n / args.window:7.1f}"
        print(line)
    return 0


def run_topic_echo(args) -> int:
    from shared import topics as T

    pattern, topic = _resolve(args.key)
    bus = _bus(args, "grains-echo")
    done = threading.Event()
    n = [0]
    lock = threading.Lock()

    def on_raw(key, payload):
        t = topic if topic is not None and topic.matches(key) else T.topic_for_key(key)
        if t is not None:
            msg = bus.decode(t, payload)
            line = json.dumps({"key": key, "type": t.type.__name__, "msg": json.loads(msg.model_dump_json())}) \
                if msg is not None else json.dumps({"key": key, "rejected": payload[:200].decode(errors="replace")})
        else:
            line = json.dumps({"key": key, "raw": payload[:200].decode(errors="replace")})
        with lock:
            if done.is_set():
                return
            print(line, flush=True)
            n[0] += 1
            if args.count and n[0] >= args.count:
                done.set()
    bus.subscribe_raw(pattern, on_raw)
    try:
        done.wait(args.timeout or None)
    except KeyboardInterrupt:
        pass
    bus.close()
    return 0


def run_topic_hz(args) -> int:
    pattern, _topic = _resolve(args.key)
    bus = _bus(args, "grains-hz")
    stamps: list[float] = []
    lock = threading.Lock()

    def on_raw(_key, _payload):
        with lock:
            stamps.append(time.monotonic())
    bus.subscribe_raw(pattern, on_raw)
    time.sleep(args.window)   # measuring window
    bus.close()
    with lock:
        s = list(stamps)
    if len(s) < 2:
        print(f"{pattern}: {len(s)} messages in {args.window:g} s")
        return 0
    import numpy as np
    dt = np.diff(s)
    print(json.dumps({"key": pattern, "messages": len(s), "rate_hz": round((len(s) - 1) / (s[-1] - s[0]), 2),
                      "min_dt_ms": round(float(dt.min()) * 1e3, 3), "max_dt_ms": round(float(dt.max()) * 1e3, 3),
                      "std_dt_ms": round(float(dt.std()) * 1e3, 3)}))
    return 0


def run_status(args) -> int:
    """Heartbeats over a window: rates from the deltas of each service's publish counters."""
    from shared import topics as T
    from shared.messages import SupervisorStatus

    from shared.bus import open_cli_bus
    from shared.process_registry import load_registry
    from shared.zenoh_config import endpoint


    registry = load_registry()
    rover_ep = args.connect or endpoint(registry.routers["rover"].port)
    ground_ep = args.ground_connect or (None if args.connect else endpoint(registry.routers["ground"].port))
    beats: dict[str, list] = {}
    lock = threading.Lock()

    def on_hb(hb, _key):
        with lock:
            beats.setdefault(hb.service, []).append((time.monotonic(), hb))
    # A deployment may have the rover segment, the ground segment or both (sim): look at each that answers.
    buses = []
    for ep, hb_topic, prefix in ((rover_ep, "heartbeat", T.LIVELINESS_PREFIX),
                                 (ground_ep, "ground_heartbeat", T.GROUND_LIVELINESS_PREFIX)):
        if ep is None:
            continue
        try:
            b = open_cli_bus("grains-status", ep, args.credentials, retry_s=0.5,
                             segment="ground" if prefix == T.GROUND_LIVELINESS_PREFIX else "rover")
        except ConnectionError:
            continue
        b.subscribe(hb_topic, on_hb)
        buses.append((b, prefix))
    if not buses:
        raise CliError(f"no router answers at {rover_ep}" + (f" or {ground_ep}" if ground_ep else "")
                       + ": is the graph running (grains up)?")
    sup = None
    alive: set[str] = set()
    roles: dict[str, int] = {}      # role -> sessions connected (services, supervisor, tools), per token
    for b, prefix in buses:
        if sup is None:
            replies = b.query(T.topic("supervisor_status").key(), timeout_s=1.0)
            sup = b.decode(T.topic("supervisor_status"), replies[0][1]) if replies else None
        alive |= {k.rsplit("/", 1)[-1] for k in b.liveliness_get(f"{prefix}/*")}
        for k in set(b.liveliness_get(f"{prefix}/**")):     # a session sees its own token twice
            role = k[len(prefix) + 1:].split("/", 1)[0]
            roles[role] = roles.get(role, 0) + 1
    time.sleep(args.window)   # measuring window
    for b, _prefix in buses:
        b.close()
    procs = {p.name: p for p in sup.processes} if isinstance(sup, SupervisorStatus) else {}
    rows = []
    for name in sorted(set(beats) | alive | {n for n in procs if not n.startswith("router_")}):
        hbs = beats.get(name, [])
        rates = {}
        if len(hbs) >= 2:
            (t0, h0), (t1, h1) = hbs[0], hbs[-1]
            for topic_name, count in h1.published.items():
                rates[topic_name] = round((count - h0.published.get(topic_name, 0)) / max(t1 - t0, 1e-9), 1)
        last = hbs[-1][1] if hbs else None
        p = procs.get(name)
        rows.append({"service": name, "alive": name in alive, "ready": last.ready if last else None,
                     "detail": last.detail if last else "", "rates_hz": rates,
                     "rejected": last.rejected if last else None,
                     "restarts": p.restarts if p else None, "state": p.state if p else None})
    connected = {role: roles.get(role, 0) for role in T.ROLES}
    if args.json:
        print(json.dumps({"profile": sup.profile if sup else None, "services": rows, "roles": connected}, indent=1))
        return 0
    print(f"profile: {sup.profile if sup else 'unknown (no supervisor answered)'}")
    print("roles connected: " + ", ".join(f"{r}{'' if n else ' NO'}" + (f" x{n}" if n > 1 else "")
                                          for r, n in connected.items()))
    print(f"{'service':18s} {'alive':5s} {'ready':5s} {'state':8s} {'restarts':>8s} {'rejected':>8s}  rates (Hz)")
    for r in rows:
        rates = ", ".join(f"{k} {v:g}" for k, v in r["rates_hz"].items() if k != "heartbeat") or "-"
        print(f"{r['service']:18s} {'yes' if r['alive'] else 'NO':5s} {str(r['ready']):5s} {str(r['state']):8s} "
              f"{str(r['restarts']):>8s} {str(r['rejected']):>8s}  {rates}  {r['detail'][:40]}")
    return 0 if rows else 1
