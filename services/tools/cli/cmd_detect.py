"""`grains calibrate` (Table 2 from object-free rakes) and `grains detect` (offline jamming detection).

calibrate: CSV mode `--csv PATH:MV ...` (columns t_s, fx_N, fy_N); without --csv but with --material
the simulator's calibration is used (services.tools.worlds.sim_calibration:calibrate_in_sim).
detect: one trace (`--csv PATH`) against a calibration file; prints
{"alarm", "alarm_index", "alarm_t_s", "max_z", "threshold"} with --json.
detect --bag FILE [--rake-id N]: replays the live detector's rake from a flight recording on the
schedule it recorded (services/jamming_detector/replay.py: same config, same windows, predictions
installed at the same samples), so it makes the decisions made live; --json prints
{"alarm", "alarm_index", "alarm_t_s", "max_z", "threshold", "live_alarm_seq", "same_as_live"} and also
"rake_id", "alarm_seq", "alarm_z", "mismatches" (schedule differences, e.g. after a core change).
alarm_index counts the rake's samples from 0, alarm_t_s is from its first sample; --hyper recorded
uses the hyperparameters fitted live instead of re-optimising (machine-independent to ~1e-12).
With --calibration --cr --av --mv, the bag's wrench samples of --rake-id are run through the
synchronous detector instead, as a CSV is (for recordings without the detector's records;
live_alarm_seq from the recorded stop, same_as_live null).
Progress goes to stderr; results to stdout.
"""
from __future__ import annotations

import json
import math
import sys

from services.tools.cli.errors import CliError
from shared.messages import STOP_REASON_ALARM

ENGINE_CHOICES = ("fast", "sklearn")


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="offline calibration: MV*, T* and z threshold (paper Table 2)")
    p.add_argument("--csv", nargs="+", default=[], metavar="PATH:MV",
                   help="object-free rake CSV (t_s, fx_N, fy_N) and its motion velocity")
    p.add_argument("--material", default=None, help="material name (without --csv: calibrate in the simulator)")
    p.add_argument("--cr", type=float, default=None, help="circular radius of the calibration rakes, m")
    p.add_argument("--av", type=float, default=None, help="advance per revolution of the calibration rakes, m")
    _add_window_args(p, defaults=True)
    p.add_argument("--min-consecutive", type=int, default=None,
                   help="samples in a row above threshold for an alarm (default 2; 1 = paper)")
    p.add_argument("--two-sided", action="store_true", help="score |z| instead of z")
    p.add_argument("--no-trend", dest="trend", action="store_false",
                   help="the paper's periodic + white kernel, without the linear drift term")
    p.add_argument("--margin", type=float, default=0.0, help="added to the calibrated threshold (default 0)")
    p.add_argument("--threshold-rule", choices=("evt", "paper"), default="evt",
                   help="evt: (1-alpha) quantile of a rake's max score (default); paper: max z at MV* (Table 2)")
    p.add_argument("--mv-rule", choices=("tied_slowest", "paper"), default="tied_slowest",
                   help="tied_slowest: slowest MV within one SE of the min RMSE (default); paper: argmin RMSE")
    p.add_argument("--score-window", type=int, default=None,
                   help="score = median of the last m z (default 5; 1 = the paper's raw z); given alone, "
                        "m at every MV (no path rule)")
    p.add_argument("--score-path-mm", type=float, default=None,
                   help="where an MV's score tail is heavy, widen its median to cover this much probe path, "
                        "at most 17 samples (default 5 mm: 5 samples at MV 0.7, 17 at MV 0.2; 0: never)")
    p.add_argument("--score-path-xi", type=float, default=None,
                   help="heavy: the tail's xi above this (default 0.25)")
    p.add_argument("--score-path-every-mv", action="store_true", help="widen at every MV, heavy tail or not")
    p.add_argument("--alpha", type=float, default=None, help="evt rule: per-rake false-alarm rate (default 0.05)")
    p.add_argument("--period-windows", action="store_true",
                   help="window, horizon, refit cadence in periods of each MV's prior (the paper's 2000/1000/250 at "
                        "MV 0.2) and a data-driven start skip, instead of the paper's sample counts at every MV "
                        "(shorter blind stretch; see docs/blind_stretch.md)")
    p.add_argument("--warm-start", action="store_true",
                   help="rakes reuse each MV's fitted kernel, skip 2 revolutions, fit level and phase on the third "
                        "and score from the fourth on, 3 cm at AV 1 cm (threshold calibrated on that schedule; "
                        "docs/blind_stretch.md)")
    p.add_argument("--out", default=None,
                   help="calibration JSON to write (simulator: default deploy/calibration/MATERIAL.json)")
    p.add_argument("--planet", default="earth", help="simulator gravity preset (without --csv)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (without --csv)")
    p.add_argument("--fills", type=int, default=None,
                   help="without --csv: fresh fills of the sample container per MV (default 8)")
    p.add_argument("--json", action="store_true", help="print the calibration as JSON instead of the table")
    p.set_defaults(func=run_calibrate)

    d = sub.add_parser("detect", help="offline jamming detection on a recorded trace")
    d.add_argument("--csv", default=None, metavar="PATH", help="trace CSV (t_s, fx_N, fy_N)")
    d.add_argument("--bag", default=None, metavar="FILE",
                   help="MCAP recording: replay the live detector's rake exactly (no other option needed)")
    d.add_argument("--rake-id", type=int, default=None, help="with --bag: the rake (default: the only one)")
    d.add_argument("--hyper", choices=("refit", "recorded"), default="refit",
                   help="with --bag: re-optimise every window (default) or use the hyperparameters fitted live")
    d.add_argument("--calibration", default=None, help="calibration JSON from `grains calibrate` (required with --csv)")
    d.add_argument("--cr", type=float, default=None, help="circular radius of this rake, m (required with --csv)")
    d.add_argument("--av", type=float, default=None, help="advance per revolution of this rake, m (required with --csv)")
    d.add_argument("--mv", type=float, default=None, help="motion velocity of this rake, 0..1 (required with --csv)")
    _add_window_args(d, defaults=False)
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=run_detect)


def _add_window_args(p, defaults: bool) -> None:
    src = "" if defaults else " (default: from the calibration file)"
    p.add_argument("--fs", type=float, default=62.5 if defaults else None, help=f"F/T sampling rate, Hz{src}")
    p.add_argument("--train-window", type=int, default=None,
                   help=f"GP training window, samples{src or ' (default 2000)'}")
    p.add_argument("--horizon", type=int, default=None,
                   help=f"prediction horizon, samples{src or ' (default 1000)'}")
    p.add_argument("--refit-every", type=int, default=None,
                   help=f"samples between refits{src or ' (default min(250, horizon))'}")
    p.add_argument("--engine", choices=ENGINE_CHOICES, default="fast" if defaults else None,
                   help=f"GP engine{src or ' (default fast)'}")


def _progress(msg: str) -> None:
    print(f"[calibrate] {msg}", file=sys.stderr, flush=True)


def _parse_run_spec(spec: str) -> tuple[str, float]:

    path, sep, mv_text = spec.rpartition(":")
    if not sep or not path:
        raise CliError(f"--csv {spec!r}: expected PATH:MV, e.g. rake_mv02.csv:0.2")
    try:
        mv = float(mv_text)
    except ValueError:
        raise CliError(f"--csv {spec!r}: MV {mv_text!r} is not a number") from None
    if not 0.0 < mv <= 1.0:
        raise CliError(f"--csv {spec!r}: MV must be in (0, 1], got {mv:g}")
    return path, mv


def _read_csv(path: str):
    from services.jamming_detector.csvio import ForceCsvError, read_force_csv

    try:
        return read_force_csv(path)
    except ForceCsvError as exc:
        raise CliError(str(exc)) from None


def run_calibrate(args) -> int:

    if not args.csv:
        if not args.material:
            raise CliError("give --csv PATH:MV ... (recorded rakes) or --material NAME (simulator)")
        try:
            from services.tools.worlds.sim_calibration import CALIBRATION_FILLS, calibrate_in_sim
        except ImportError:
            raise CliError("sim calibration not available (services.tools.worlds.sim_calibration missing); "
                           "use --csv PATH:MV") from None
        if args.fills is not None and args.fills < 1:
            raise CliError("--fills must be >= 1")
        try:
            cal = calibrate_in_sim(args.material, planet=args.planet, seed=args.seed, train_window=args.train_window,
                                   horizon=args.horizon, refit_every=args.refit_every,
                                   min_consecutive=args.min_consecutive or 2, two_sided=args.two_sided,
                                   threshold_margin=args.margin, trend=args.trend, engine=args.engine,
                                   fs=args.fs, progress=_progress,
                                   fills=CALIBRATION_FILLS if args.fills is None else args.fills, **_rule_kwargs(args))
        except ValueError as exc:
            raise CliError(str(exc)) from None
        args.out = args.out or f"deploy/calibration/{args.material}.json"
    else:
        cal = _calibrate_csv(args)
    if args.out:
        try:
            cal.save(args.out)
        except OSError as exc:
            raise CliError(f"{args.out}: cannot write ({exc.strerror or exc})") from None
        _progress(f"wrote {args.out}")
    if args.json:
        print(json.dumps(cal.to_dict()))
    else:
        from services.jamming_detector.calibration import format_table
        print(format_table(cal))
    return 0


def _rule_kwargs(args) -> dict:
    """The calibration rules the user chose (paper's Table 2: --threshold-rule paper --mv-rule paper
    --score-window 1 --min-consecutive 1 --no-trend)."""

    kw = {"threshold_rule": args.threshold_rule, "mv_rule": args.mv_rule}
    if args.score_window is not None:
        if args.score_window < 1:
            raise CliError("--score-window must be >= 1")
        kw["score_window"] = args.score_window
    path_mm = getattr(args, "score_path_mm", None)
    if path_mm is not None and path_mm < 0:
        raise CliError("--score-path-mm must be >= 0")
    if path_mm == 0 or (path_mm is None and args.score_window is not None):
        kw["score_path_mm"], kw["score_path_xi"] = None, None     # m samples at every MV
    else:
        if path_mm is not None:
            kw["score_path_mm"] = path_mm
        if getattr(args, "score_path_every_mv", False):
            kw["score_path_xi"] = None
        elif getattr(args, "score_path_xi", None) is not None:
            kw["score_path_xi"] = args.score_path_xi
    if args.alpha is not None:
        if not 0.0 < args.alpha < 1.0:
            raise CliError("--alpha must be in (0, 1)")
        kw["alpha"] = args.alpha
    if args.period_windows:
        if args.train_window or args.horizon or args.refit_every:
            raise CliError("--period-windows sizes the window itself: drop --train-window/--horizon/--refit-every")
        from services.jamming_detector.calibration import DEFAULT_SIZING
        kw["sizing"] = DEFAULT_SIZING
    if getattr(args, "warm_start", False):
        if args.period_windows:
            raise CliError("--warm-start and --period-windows exclude each other")
        from services.jamming_detector.calibration import DEFAULT_WARM_START
        kw["warm_start"] = DEFAULT_WARM_START
    return kw


def _calibrate_csv(args):
    from services.jamming_detector.calibration import CalibrationRun, calibrate
    from services.jamming_detector.core import DEFAULT_MIN_CONSECUTIVE

    if args.cr is None or args.av is None:
        raise CliError("--cr and --av (of the calibration rakes) are required with --csv")
    if not args.out:
        raise CliError("--out PATH (calibration JSON) is required with --csv")
    runs = []
    for spec in args.csv:
        path, mv = _parse_run_spec(spec)
        trace = _read_csv(path)
        runs.append(CalibrationRun(mv=mv, t_s=trace.t_s, f_xy=trace.f_xy, source=path))
    try:
        return calibrate(runs, args.cr, args.av, fs=args.fs, train_window=args.train_window, horizon=args.horizon,
                         refit_every=args.refit_every,
                         min_consecutive=args.min_consecutive or DEFAULT_MIN_CONSECUTIVE,
                         two_sided=args.two_sided, threshold_margin=args.margin, trend=args.trend,
                         material=args.material or "unknown", engine=args.engine, progress=_progress,
                         **_rule_kwargs(args))
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _load_trace(args):
    """The trace to run the synchronous detector on: a CSV, or a bag's wrench samples of --rake-id."""

    if args.csv:
        return _read_csv(args.csv)
    if args.bag:
        from services.jamming_detector.csvio import ForceTrace
        from shared.bag import BagError, wrench_trace

        try:
            tr = wrench_trace(args.bag, args.rake_id)
        except (BagError, OSError) as exc:
            raise CliError(str(exc)) from None
        return ForceTrace(tr["t_s"], tr["f_xy"], args.bag)
    raise CliError("give --csv PATH (a trace with columns t_s, fx_N, fy_N) or --bag FILE (a flight recording)")


def _bag_live_stop_seq(args) -> int | None:
    """The alarm stop the live detector sent in --rake-id (for a bag without its replay records)."""
    from shared.bag import iter_messages

    seqs = [m.trigger_seq for _k, _t, m in iter_messages(args.bag, ["stop"])
            if m.reason == STOP_REASON_ALARM and (args.rake_id is None or m.rake_id == args.rake_id)]
    return seqs[0] if seqs else None


def _replay_bag(args) -> int:
    from services.jamming_detector.replay import ReplayError, load_rake, replay_rake
    from shared.bag import BagError

    try:
        res = replay_rake(load_rake(args.bag, args.rake_id), args.hyper)
    except (ReplayError, BagError) as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{args.bag}: cannot read ({exc.strerror or exc})") from None
    out = res.as_json()
    if args.json:
        print(json.dumps(out))
        return 0
    live = (f"live alarm at sensor_seq {res.live_alarm_seq}" if res.live_alarm_seq is not None else "no live alarm")
    same = "same as live" if res.same_as_live else "DIFFERENT from live"
    if res.alarm_index is not None:
        print(f"rake {res.rake_id}: ALARM at sample {res.alarm_index} (sensor_seq {res.alarm_seq}, "
              f"t = {res.alarm_t_s:.3f} s, z {res.alarm_z:.3f}); max z {res.max_z:.2f}, threshold {res.threshold:.2f}; "
              f"{live}: {same}")
    else:
        print(f"rake {res.rake_id}: no alarm; max z {res.max_z:.2f}, threshold {res.threshold:.2f}; {live}: {same}")
    for note in res.mismatches:
        print(f"  mismatch: {note}")
    return 0


def run_detect(args) -> int:
    from services.jamming_detector.calibration import Calibration
    from services.jamming_detector.core import run_trace

    if args.bag and args.csv:
        raise CliError("give --csv or --bag, not both")
    if args.bag and args.calibration is None:
        return _replay_bag(args)
    missing = [f"--{n}" for n in ("calibration", "cr", "av", "mv") if getattr(args, n) is None]
    if missing:
        raise CliError(f"{', '.join(missing)} required (a CSV trace carries no calibration or rake settings)")
    try:
        cal = Calibration.load(args.calibration)
    except OSError as exc:
        raise CliError(f"{args.calibration}: cannot read ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise CliError(f"{args.calibration}: not a calibration file ({exc})") from None
    try:
        cfg = cal.detector_config(args.cr, args.av, args.mv, fs=args.fs, train_window=args.train_window,
                                  horizon=args.horizon, refit_every=args.refit_every, engine=args.engine)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    trace = _load_trace(args)
    if trace.n_valid < cfg.min_samples:
        raise CliError(f"{trace.path}: {trace.n_valid} valid samples, need at least {cfg.min_samples} "
                       f"(start skip {cfg.skip} + first fit {cfg.first_fit} + 1); see --train-window")
    res = run_trace(trace.t_s, trace.f_xy, cfg)
    if res.n_scored == 0:
        raise CliError(f"{trace.path}: no sample could be scored (timestamps not increasing?)")
    out = {"alarm": res.alarm_index is not None, "alarm_index": res.alarm_index,
           "alarm_t_s": res.alarm_t_s, "max_z": res.max_stat, "threshold": cfg.threshold}
    if args.bag:
        out.update(live_alarm_seq=_bag_live_stop_seq(args), same_as_live=None)
    if args.json:
        print(json.dumps(out))
    elif out["alarm"]:
        print(f"ALARM at sample {res.alarm_index} (t = {res.alarm_t_s:.3f} s); max z {res.max_stat:.2f}, "
              f"threshold {cfg.threshold:.2f}")
    else:
        print(f"no alarm; max z {res.max_stat:.2f}, threshold {cfg.threshold:.2f}"
              f"{'' if math.isfinite(res.max_stat) else ' (nothing scored)'}")
    return 0
