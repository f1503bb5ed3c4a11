"""`grains sim-trace`: simulate one rake in a scene and write its force trace (CSV, optional plot)."""
from __future__ import annotations

from services.tools.cli.errors import CliError


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"expected X,Y in metres, got {text!r}") from None
    return x, y


def register(sub) -> None:
    p = sub.add_parser("sim-trace", help="simulate a rake in a scene; write the force trace as CSV")
    p.add_argument("--scene", required=True, help="scene name (services/sim/scenes) or path to a JSON file")
    p.add_argument("--rake", default=None, help="suggested rake of the scene to start from (default: its first)")
    p.add_argument("--trajectory", choices=["spiral", "linear"], default=None)
    p.add_argument("--cr", type=float, default=None, help="circular radius, m")
    p.add_argument("--av", type=float, default=None, help="advance per revolution, m")
    p.add_argument("--mv", type=float, default=None, help="motion velocity, 0..1")
    p.add_argument("--start", default=None, help="X,Y in metres (default: the scene's suggested rake)")
    p.add_argument("--goal", default=None, help="X,Y in metres (default: the scene's suggested rake)")
    p.add_argument("--depth", type=float, default=None, help="probe depth, m")
    p.add_argument("--planet", default="earth", help="earth, moon, mars or a gravity in m/s^2")
    p.add_argument("--packing", type=float, default=None, help="packing fraction (default: the scene's)")
    p.add_argument("--fs", type=float, default=62.5, help="F/T sampling rate, Hz")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--csv", required=True, help="output CSV path")
    p.add_argument("--plot", default=None, help="output PNG path: |F_xy| and gap over time")
    p.set_defaults(func=run)


def _plot(trace, path: str, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(11, 4.5))
    ax.plot(trace.t_s, trace.f_xy_N, lw=0.6, color="tab:blue", label="|F_xy| measured")
    ax.set_xlabel("time, s")
    ax.set_ylabel("|F_xy|, N")
    hit = np.nonzero(trace.contact)[0]
    if len(hit):
        ax.axvspan(trace.t_s[hit[0]], trace.t_s[hit[-1]], color="red", alpha=0.15, label="contact")
        ax.axvline(trace.t_s[hit[0]], color="red", lw=1)
    gap = trace.gap_m
    if np.isfinite(gap).any():
        ax2 = ax.twinx()
        ax2.plot(trace.t_s, np.where(np.isfinite(gap), gap * 100, np.nan), color="tab:green", lw=1, label="gap")
        ax2.set_ylabel("gap to nearest object, cm", color="tab:green")
    if trace.stopped_index is not None:
        ax.axvline(trace.t_s[trace.stopped_index], color="k", ls="--", lw=1, label="stopped")
    ax.legend(loc="upper left")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args) -> int:
    from services.sim import PenetrationError, load_scene, simulate_trace

    try:
        scene = load_scene(args.scene)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise CliError(str(exc)) from exc
    try:
        rake = scene.rake(args.rake) if (scene.rakes or args.rake) else None
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    try:
        start = _xy(args.start) if args.start else (rake.start if rake else None)
        goal = _xy(args.goal) if args.goal else (rake.goal if rake else None)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    if start is None or goal is None:
        raise CliError(f"scene {scene.name!r} has no suggested rake: give --start and --goal")

    def pick(value, attr, default):
        return value if value is not None else (getattr(rake, attr) if rake else default)

    kind = pick(args.trajectory, "kind", "spiral")
    mv, cr, av = pick(args.mv, "mv", 0.2), pick(args.cr, "cr", 0.02), pick(args.av, "av", 0.01)
    depth = pick(args.depth, "depth_m", 0.04)
    planet = args.planet
    try:
        planet = float(planet)
    except ValueError:
        pass
    try:
        trace = simulate_trace(scene, kind, start, goal, mv, cr=cr, av=av, depth_m=depth, seed=args.seed,
                               fs=args.fs, planet=planet, packing=args.packing)
    except PenetrationError as exc:
        raise CliError(str(exc)) from exc
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    trace.to_csv(args.csv)
    if args.plot:
        _plot(trace, args.plot, f"{scene.name}: {kind} MV {mv} CR {cr} AV {av}, depth {depth} m, "
                                f"{scene.material.name}, {args.planet}, seed {args.seed}")
    n_contact = int(trace.contact.sum())
    print(f"{len(trace)} samples ({trace.t_s[-1]:.1f} s) -> {args.csv}; mean |F_xy| "
          f"{trace.f_xy_N.mean():.2f} N, min gap {trace.gap_m.min() * 100:.2f} cm, contact samples {n_contact}")
    return 0
