"""`grains explore`: run a BPES exploration on the sim graph, show progress, save the map (PNG + JSON).

Without --connect it starts the sim profile itself (in-process Supervisor, a free private port,
the scene, seed and `--speed` passed to the sim as extra args, the detector's material set to the
scene's), waits for an armed detector and the explorer, sends one ExploreCommand (the scene's
search area, x_init 1 cm inside its lower-left corner), prints a line per slide from the
explorer's map messages, and on the final ExploreStatus writes DIR/map.png (mean | variance, the
true outline dashed: read from the scene file, which is CLI-side truth, never onboard code) and
DIR/map.json; then it stops the graph it started. With --connect it uses a running graph (whose
sim must run the same scene for the truth outline to mean anything).
"""
from __future__ import annotations

import json
import os
import socket
import threading
import time


def register(sub) -> None:
    p = sub.add_parser("explore", help="BPES exploration on the sim graph; writes the map PNG/JSON")
    p.add_argument("--scene", default="sandbox_square")
    p.add_argument("--slides", type=int, default=20)
    p.add_argument("--out", default="runs/explore", help="folder for map.png and map.json")
    p.add_argument("--speed", type=float, default=10.0, help="sim clock speed-up (sim time / wall time)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mv", type=float, default=None, help="rake MV (default: the explorer's)")
    p.add_argument("--connect", default=None, help="use a running graph at this rover router endpoint")
    p.add_argument("--credentials", default=None, help="user:password file for the router")
    p.add_argument("--log-dir", default=None, help="process logs of the started graph here")
    p.add_argument("--timeout", type=float, default=None, help="wall seconds for the whole exploration")
    p.set_defaults(func=run)


def _free_port_pair() -> int:
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port < 65000:
            with socket.socket() as s2:
                try:
                    s2.bind(("127.0.0.1", port + 1))
                    return port
                except OSError:
                    continue
    raise RuntimeError("no free port pair")


class _Graph:
    """The sim profile under an in-process Supervisor (heartbeats fed to its watchdogs)."""

    def __init__(self, scene, speed: float, seed: int, log_dir: str | None, credentials_file: str | None):
        import tempfile

        from services.supervisor.core import SIM_CAN_PORT_OFFSET, Supervisor
        from services.supervisor.main import _auth_files
        from shared.process_registry import load_registry
        from shared.zenoh_config import endpoint

        reg = load_registry()
        self.port = _free_port_pair()
        self.run_dir = log_dir or tempfile.mkdtemp(prefix="grains-explore-")
        self.auth = _auth_files(reg.profiles["sim"], self.run_dir, None, credentials_file)
        can = endpoint(self.port + SIM_CAN_PORT_OFFSET)
        extra = {"sim": ["--scene", scene.name, "--speed", str(speed), "--seed", str(seed), "--can-channel", can],
                 "ft_reader": ["--can-channel", can], "jamming_detector": ["--material", scene.material.name],
                 "explorer": ["--material", scene.material.name]}
        self.sup = Supervisor(reg, "sim", rover_port=self.port, ground_port=self.port + 1, extra_args=extra,
                              credentials=self.auth, run_dir=self.run_dir, log_dir=log_dir)
        self.endpoint = endpoint(self.port)
        self._stop = threading.Event()

    def start(self) -> None:
        from shared import credentials
        from shared.bus import ZenohBus
        from shared.zenoh_config import client_config

        self.sup.start()
        self._buses = []
        for seg, hb_topic in (("rover", "heartbeat"), ("ground", "ground_heartbeat")):   # the watchdogs' feed
            creds = credentials.load(self.auth[seg]) if seg in self.auth else None
            bus = ZenohBus("supervisor", client_config(self.sup.endpoint_for(seg), credentials=creds))
            bus.subscribe(hb_topic, lambda hb, _k: self.sup.on_heartbeat(hb.service))
            self._buses.append(bus)
        self._thread = threading.Thread(target=self._poll, name="supervisor", daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while not self._stop.wait(0.05):
            self.sup.poll()

    def stop(self) -> float:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for bus in self._buses:
            bus.close()
        return self.sup.stop()


def _state_dict(msg, presence) -> dict:
    import numpy as np

    return {"grid": {"x0": msg.x0, "y0": msg.y0, "dx": msg.dx, "nx": msg.nx, "ny": msg.ny}, "encoding": "list",
            "mean": np.asarray(msg.mean).reshape(msg.ny, msg.nx).tolist(),
            "var": np.asarray(msg.var).reshape(msg.ny, msg.nx).tolist(), "slides_done": msg.slides_done,
            "max_slides": msg.slides_budget, "outlines": [list(map(list, o)) for o in msg.outlines],
            "observations": msg.observations, "presence_points": [list(p) for p in presence]}


def run(args) -> int:
    from services.cli.main import CliError
    from services.explorer.bench import truth_shapes
    from services.sim.scene import load_scene
    from shared import topics as T
    from shared.bus import open_cli_bus
    from shared.messages import ExploreCommand

    try:
        scene = load_scene(args.scene)
    except FileNotFoundError as exc:
        raise CliError(str(exc)) from None
    if not scene.search_area:
        raise CliError(f"scene {scene.name!r} has no search_area")
    if args.slides < 1:
        raise CliError("--slides must be >= 1")
    graph = None
    creds = args.credentials
    if args.connect:
        ep = args.connect
    else:
        graph = _Graph(scene, args.speed, args.seed, args.log_dir, args.credentials)
        print(f"[explore] starting the sim graph on {graph.endpoint} (scene {scene.name}, speed {args.speed:g})",
              flush=True)
        graph.start()
        ep = graph.endpoint
        creds = graph.auth.get("rover", creds)
    timeout = args.timeout or 120.0 + args.slides * 150.0 / max(args.speed, 0.5)
    try:
        try:
            bus = open_cli_bus("grains_explore", ep, creds, retry_s=20.0)
        except ConnectionError as exc:
            raise CliError(f"no router at {ep}: {exc}") from None
        with bus:
            return _explore(args, bus, scene, timeout, T, ExploreCommand, truth_shapes, CliError, graph)
    finally:
        if graph is not None:
            took = graph.stop()
            print(f"[explore] stopped the graph in {took:.1f} s", flush=True)


def _explore(args, bus, scene, timeout, T, ExploreCommand, truth_shapes, CliError, graph) -> int:
    from services.explorer.plotting import plot_map

    heartbeats, maps, statuses, presence, paths = {}, [], [], [], {}
    explore_id = int(time.time() * 1000) % 2_000_000_000
    cond = threading.Condition()

    def note(store):
        def cb(msg, _key):
            with cond:
                store(msg)
                cond.notify_all()
        return cb

    bus.subscribe("heartbeat", note(lambda hb: heartbeats.__setitem__(hb.service, hb)))
    bus.subscribe("map", note(maps.append))
    bus.subscribe("explore_status", note(lambda s: statuses.append(s) if s.explore_id == explore_id else None))

    def on_obs(o, _key):
        if o.value > 0:
            presence.append((o.x, o.y))
        else:
            paths.setdefault(o.slide, []).append((o.x, o.y))
    bus.subscribe("observation", on_obs)

    def wait(pred, seconds, what):
        deadline = time.monotonic() + seconds
        with cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CliError(f"timed out waiting for {what}")
                cond.wait(min(left, 0.5))

    ready = lambda name: heartbeats.get(name) is not None and heartbeats[name].ready  # noqa: E731
    wait(lambda: ready("jamming_detector") and ready("explorer") and ready("arm_driver") and ready("ft_reader"),
         90.0, "an armed detector, the explorer, the arm driver and the F/T reader")
    sa = scene.search_area
    cmd = ExploreCommand(explore_id=explore_id, slides=args.slides,
                         bounds=(sa["x_min"], sa["x_max"], sa["y_min"], sa["y_max"]),
                         x_init=(sa["x_min"] + 0.01, sa["y_min"] + 0.01), seed=args.seed, mv=args.mv,
                         requester="grains explore")
    bus.publisher("explore_cmd").put(cmd)
    print(f"[explore] exploration {explore_id}: {args.slides} slides in {scene.name}", flush=True)
    shown = 0
    deadline = time.monotonic() + timeout
    final = None
    while final is None:
        with cond:
            cond.wait(0.5)
            news = maps[shown:]
            shown = len(maps)
            ended = [s for s in statuses if s.state in ("done", "failed", "refused")]
        for m in news:
            print(f"[explore] slide {m.slides_done}/{m.slides_budget}: {m.observations} observations, "
                  f"{len(presence)} alarms, {len(m.outlines)} outline(s)", flush=True)
        if ended:
            final = ended[0]
        elif time.monotonic() > deadline:
            raise CliError(f"exploration did not finish within {timeout:.0f} s")
    print(f"[explore] {final.state}: {final.reason}", flush=True)
    os.makedirs(args.out, exist_ok=True)
    if maps:
        state = _state_dict(maps[-1], presence)
        with open(os.path.join(args.out, "map.png"), "wb") as fh:
            fh.write(plot_map(state, truth_shapes(scene), [paths[k] for k in sorted(paths)],
                              title=f"{scene.name}"))
        with open(os.path.join(args.out, "map.json"), "w", encoding="utf-8") as fh:
            json.dump({"scene": scene.name, "status": final.state, "reason": final.reason, **state}, fh)
        print(f"[explore] wrote {args.out}/map.png and map.json", flush=True)
    return 0 if final.state == "done" else 1
