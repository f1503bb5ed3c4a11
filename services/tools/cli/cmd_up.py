"""`grains up`, `grains service`, `grains router`: run the process graph or one piece of it."""
from __future__ import annotations

import importlib
import sys

from services.tools.cli.errors import CliError
from shared.zenoh_config import DEFAULT_ROVER_PORT


def register(sub) -> None:
    p = sub.add_parser("up", help="start a profile's processes and supervise them")
    p.add_argument("--profile", default="sim", choices=None)
    p.add_argument("--connect", default=None, help="use this rover router (tcp/127.0.0.1:PORT) instead of starting one")
    p.add_argument("--port", type=int, default=None, help="rover router port (ground router: PORT+1)")
    p.add_argument("--registry", default=None, help="process registry (default deploy/processes.toml)")
    p.add_argument("--log-dir", default=None, help="write each process's output to DIR/NAME.log")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--credentials", default=None,
                   help="user:password file for profiles with auth (default $GRAINS_CREDENTIALS, "
                        "~/.config/grains/credentials; sim: a generated dev default)")
    p.set_defaults(func=run_up)

    s = sub.add_parser("service", help="run one service in the foreground (what the supervisor runs)")
    s.add_argument("name")
    s.add_argument("--registry", default=None)
    s.add_argument("rest", nargs="...", help="options passed to the service (--connect, --clock, ...)")
    s.set_defaults(func=run_service_cmd)

    r = sub.add_parser("router", help="a zenoh router in this process (loopback only)")
    r.add_argument("--port", type=int, default=DEFAULT_ROVER_PORT)
    r.add_argument("--name", default="rover")
    r.add_argument("--dictionary-file", default=None, help="user:password lines; only those users get in")
    r.add_argument("--config", default=None, help="a JSON5 router config (checked: loopback only)")
    r.set_defaults(func=run_router)


def run_up(args) -> int:
    from services.supervisor.main import up
    from shared.process_registry import load_registry

    reg = load_registry(args.registry) if args.registry else load_registry()
    if args.profile not in reg.profiles:
        raise CliError(f"unknown profile {args.profile!r}; known: {', '.join(sorted(reg.profiles))}")
    ground = args.port + 1 if args.port else None
    return up(args.profile, registry_path=args.registry, rover_port=args.port, ground_port=ground,
              connect=args.connect, log_dir=args.log_dir, quiet=args.quiet, credentials_file=args.credentials)


def run_service_cmd(args) -> int:
    from shared.process_registry import load_registry

    reg = load_registry(args.registry) if args.registry else load_registry()
    try:
        spec = reg.process(args.name)
    except KeyError as exc:
        raise CliError(str(exc.args[0])) from None
    module = importlib.import_module(spec.module)
    rest = list(args.rest)
    if "--instance" not in rest:
        rest = ["--instance", spec.name, *rest]
    rc = int(module.main(rest) or 0)
    # The service has undeclared everything, closed its session and flushed its files: leave now.
    # Interpreter teardown with native zenoh threads around can hang (zenoh-python #434), and a
    # service that hangs on exit gets SIGKILLed by the supervisor, which looks like a crash.
    import logging
    import os
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def run_router(args) -> int:
    from services.router.main import run_router as run
    rc = run(args.port, name=args.name, dictionary_file=args.dictionary_file, config_file=args.config)
    # the session is closed: leave now, as a service does (interpreter teardown with native zenoh
    # threads around can hang, zenoh-python #434, and the supervisor would SIGKILL us)
    import logging
    import os
    logging.shutdown()
    os._exit(rc)
