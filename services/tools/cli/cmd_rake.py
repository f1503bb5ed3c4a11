"""`grains rake`: send one rake command to a running graph and print its RakeResult as JSON.

Checks that an arm driver is alive (its liveliness token) before sending, then waits for the
result of this rake id. Exit codes: 0 the rake ran (reached the goal or was stopped by the
detector or an operator), 1 the driver answered with a refusal or a fail-safe outcome, 2 no
arm driver / no answer in time (one-line message).
"""
from __future__ import annotations

import json
import threading
import time

from services.tools.cli.errors import CliError
from shared.zenoh_config import DEFAULT_ROVER_PORT, endpoint

RAN = {"reached_goal", "stopped_by_detector", "stopped_by_operator"}


def _xy(text: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise ValueError(f"expected X,Y, got {text!r}")
    return float(parts[0]), float(parts[1])


def register(sub) -> None:
    p = sub.add_parser("rake", help="send one rake to the arm driver and print the result (JSON)")
    p.add_argument("--start", type=_xy, required=True, help="X,Y in m (bed frame)")
    p.add_argument("--goal", type=_xy, required=True, help="X,Y in m")
    p.add_argument("--mv", type=float, required=True, help="motion velocity setting (0, 1]")
    p.add_argument("--cr", type=float, default=0.02, help="spiral radius, m")
    p.add_argument("--av", type=float, default=0.01, help="advance per revolution, m")
    p.add_argument("--depth", type=float, default=0.04, help="m below the surface")
    p.add_argument("--kind", choices=["spiral", "linear"], default="spiral")
    p.add_argument("--connect", default=None, help=f"rover router endpoint (default {endpoint(DEFAULT_ROVER_PORT)})")
    p.add_argument("--credentials", default=None,
                   help="credentials directory (the operator's file is presented) or a user:password file")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds (wall) to wait for the result; default: 3 x the rake's duration + 30 s")
    p.set_defaults(func=run)


def run(args) -> int:
    from shared import topics as T
    from shared.bus import open_cli_bus
    from shared.messages import RakeCommand
    from shared.trajectory import TrajectorySpec, waypoints
    from shared.zenoh_config import DEFAULT_ROVER_PORT, endpoint

    ep = args.connect or endpoint(DEFAULT_ROVER_PORT)
    try:
        duration = waypoints(TrajectorySpec(args.kind, args.start, args.goal, args.mv, args.cr, args.av)).duration_s
    except ValueError as exc:
        raise CliError(f"bad rake: {exc}") from None
    timeout = args.timeout if args.timeout is not None else 3 * duration + 30.0
    rake_id = int(time.time() * 1000) % 2_000_000_000
    try:
        bus = open_cli_bus("grains_rake", ep, args.credentials, retry_s=2.0)
    except ConnectionError:
        raise CliError(f"no router at {ep}: is the graph up (grains up)?") from None
    with bus:
        if not bus.liveliness_get(T.liveliness_key("arm_driver"), timeout_s=2.0):
            raise CliError(f"no arm driver on {ep} (no liveliness token {T.liveliness_key('arm_driver')})")
        done = threading.Event()
        got = []

        def on_result(res, _key):
            if res.rake_id == rake_id and not done.is_set():
                got.append(res)
                done.set()
        bus.subscribe("rake_result", on_result)
        bus.publisher("rake_cmd").put(RakeCommand(
            rake_id=rake_id, start=args.start, goal=args.goal, kind=args.kind, cr=args.cr, av=args.av,
            mv=args.mv, depth=args.depth, requester="grains rake"))
        if not done.wait(timeout):
            raise CliError(f"arm driver did not answer rake {rake_id} within {timeout:.0f} s")
    res = got[0]
    print(json.dumps(json.loads(res.model_dump_json()), indent=1))
    return 0 if res.outcome.value in RAN else 1
