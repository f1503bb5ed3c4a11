"""`grains ground`: the operator's view of the downlink.

  grains ground [--connect tcp/127.0.0.1:PORT] [--credentials DIR_OR_FILE]
      live terminal dashboard: a read-only client of the ground router (subscribes to
      ground/downlink/summary; it neither acknowledges nor archives: that is the ground station's job)
  grains ground --report OUT [--archive DIR]
      self-contained HTML digest of the ground station's MCAP archive
"""
from __future__ import annotations

import sys

from services.tools.cli.errors import CliError
from shared.zenoh_config import DEFAULT_GROUND_PORT, endpoint


def register(sub) -> None:
    p = sub.add_parser("ground", help="ground dashboard (live) or --report OUT (HTML digest of the archive)")
    p.add_argument("--report", default=None, metavar="OUT", help="write the HTML digest to OUT and exit")
    p.add_argument("--archive", default=None, help="ground station archive dir (default its --archive-dir default)")
    p.add_argument("--connect", default=None, help=f"ground router endpoint (default {endpoint(DEFAULT_GROUND_PORT)})")
    p.add_argument("--credentials", default=None,
                   help="credentials directory (the operator's file) or a user:password file (default $GRAINS_CREDENTIALS)")
    p.add_argument("--delay", default="moon", help="one-way light delay to show (moon | mars-min | mars-max | SECONDS)")
    p.add_argument("--duration-s", type=float, default=None, help="stop the dashboard after this long")
    p.set_defaults(func=run)


def run(args) -> int:
    from services.ground_station.main import DEFAULT_ARCHIVE_DIR

    if args.report:
        from services.ground_station.report import write_report

        archive = args.archive or str(DEFAULT_ARCHIVE_DIR)
        try:
            n = write_report(archive, args.report)
        except FileNotFoundError as exc:
            raise CliError(str(exc)) from None
        print(f"wrote {args.report}: {n} summaries from {archive}")
        return 0
    return _dashboard(args)


def _dashboard(args) -> int:
    import threading
    import time

    from services.ground_station.core import GroundView, validate
    from services.space_link.core import parse_delay
    from shared import credentials
    from shared import topics as T
    from shared.bus import ZenohBus
    from shared.zenoh_config import DEFAULT_GROUND_PORT, client_config, endpoint

    try:
        view = GroundView(light_delay_s=parse_delay(args.delay))
        creds = credentials.for_client(args.credentials)
        bus = ZenohBus("ground_dashboard", client_config(args.connect or endpoint(DEFAULT_GROUND_PORT),
                                                          credentials=creds), retry_s=3.0)
    except (ValueError, credentials.CredentialsError, ConnectionError) as exc:
        raise CliError(str(exc)) from None
    seen: set[tuple[str, int]] = set()
    lock = threading.Lock()

    def on_payload(_key, payload):
        s, why = validate(payload)
        with lock:
            if s is None:
                view.on_reject(why)
            elif (s.link_epoch, s.summary_seq) not in seen:     # retransmitted copies shown once
                seen.add((s.link_epoch, s.summary_seq))
                view.on_summary(s, time.time_ns())

    bus.subscribe_raw(T.topic("ground_summary").key(), on_payload)
    tty = sys.stdout.isatty()
    t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
    try:
        while t_end is None or time.monotonic() < t_end:
            with lock:
                text = view.render()
            sys.stdout.write(("\x1b[H\x1b[2J" if tty else "") + text + "\n")
            sys.stdout.flush()
            time.sleep(1.0)     # redraw period
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
    return 0
