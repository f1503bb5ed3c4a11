"""The demo's run folder and report.html (self-contained: PNGs inline as base64).

    run folder/
      bag/*.mcap                 the flight recording (every logged key)
      calibration/<m>.json       the calibration the detector used, table.txt its Table 2
      detection.png              force, prediction band, z and threshold around the stop
      map.png, map.json          the exploration map (mean | variance, true outline dashed)
      ground_report.html         the ground station's digest of what came down the space link
      ground_page.png            the ground station's live page at the end (linked from report.html)
      figures.json               every measured figure and timing
      report.html                all of the above on one page
      graph/                     process logs, the link's queue, the ground archive
"""
from __future__ import annotations

import base64
import html
import json
import logging
import math
from pathlib import Path

import numpy as np

from services.tools.truth import NEAR_OBJECT_M, alarm_summary, alarm_truth, scene_from_truth

log = logging.getLogger("grains.demo")


def _b64(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode()


def detection_plot(rake_id: int | None, bag_dir: Path) -> tuple[bytes | None, dict]:
    """Replay the recorded proximity rake through the detector (the live decisions, reproduced) and
    plot the force, the prediction band, z and the threshold around the stop."""
    from matplotlib.figure import Figure

    from services.jamming_detector.replay import load_rake, replay_rake

    bags = sorted(bag_dir.glob("*.mcap"))
    if not bags:
        return None, {"error": "no bag recorded"}
    live = None
    for bag in bags:
        try:
            live = load_rake(bag, rake_id)
            break
        except Exception as exc:   # the rake is in another file of a rotated recording
            last_error = exc
    if live is None:
        return None, {"error": f"rake {rake_id} not found in the bag: {last_error}"}
    res = replay_rake(live, trace=True)
    tr = res.trace
    t = np.asarray(tr["t_s"])
    x, mu, sd, z, score = (np.asarray(tr[k], dtype=float) for k in ("x", "mu", "sigma", "z", "score"))
    stop_i = res.alarm_index if res.alarm_index is not None else len(t) - 1
    lo = max(0, stop_i - 1500)
    sl = slice(lo, min(len(t), stop_i + 60))
    fig = Figure(figsize=(10, 6.2), dpi=100)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(t[sl], x[sl], lw=0.8, color="tab:blue", label="|F_xy| measured")
    ok = np.isfinite(mu[sl])
    ax1.plot(t[sl][ok], mu[sl][ok], "--", lw=1.0, color="tab:orange", label="GP mean")
    ax1.fill_between(t[sl][ok], (mu - 2.576 * sd)[sl][ok], (mu + 2.576 * sd)[sl][ok], color="tab:orange",
                     alpha=0.25, label="99 % band")
    ax1.set_ylabel("N")
    ax1.legend(loc="upper left", fontsize=8)
    ax2.plot(t[sl], z[sl], lw=0.6, color="tab:green", alpha=0.6, label="z (per sample)")
    if np.isfinite(score[sl]).any() and not np.allclose(score[sl], z[sl], equal_nan=True):
        ax2.plot(t[sl], score[sl], lw=1.0, color="tab:purple", label="detection statistic")
    ax2.axhline(res.threshold, color="tab:red", ls="--", label=f"threshold {res.threshold:.2f}")
    if res.alarm_index is not None:
        for ax in (ax1, ax2):
            ax.axvline(t[stop_i], color="tab:red", lw=1.0)
    ax2.set_ylabel("z")
    ax2.set_xlabel("t (s) since the start of raking")
    ax2.legend(loc="upper left", fontsize=8)
    ax1.set_title(f"proximity rake {res.rake_id}: {'stop at sample %d' % stop_i if res.alarm_index is not None else 'no alarm'}"
                  f"  (offline replay {'= live' if res.same_as_live else 'DIFFERS from live'})")
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue(), {"same_as_live": res.same_as_live, "replay_alarm_seq": res.alarm_seq,
                            "live_alarm_seq": res.live_alarm_seq, "max_z": None if not math.isfinite(res.max_z) else res.max_z,
                            "mismatches": res.mismatches}


def mission_alarm_truth(session) -> dict:
    """Every JammingAlarm the session saw: where it fired, the nearest object's gap, per scene."""
    rows = []
    for alarm, scene_msg in (session.alarm_log if session is not None else []):
        if scene_msg is None:
            continue
        scene = scene_from_truth(scene_msg)
        row = alarm_truth([(alarm.x, alarm.y)], scene)[0]
        rows.append({"scene": scene.name.split("[")[0], "rake_id": alarm.rake_id, **row,
                     "z": round(alarm.z_score, 2), "score": round(alarm.score, 2),
                     "threshold": round(alarm.threshold, 2)})
    scenes = sorted({r["scene"] for r in rows})
    return {"rows": rows, "per_scene": {sc: alarm_summary([r for r in rows if r["scene"] == sc]) for sc in scenes},
            "near_m": NEAR_OBJECT_M}


def _cm(v) -> str:
    return "-" if v is None else f"{100 * v:.1f} cm"


def _alarm_truth_html(at: dict) -> str:
    if "error" in at:
        return f"<p>not available: {html.escape(at['error'])}</p>"
    if not at["rows"]:
        return "<p>no alarm was raised.</p>"
    near = at["near_m"]
    out = ["<p>Gap from the rod's surface to the nearest object footprint where each alarm fired (the "
           f"scene's truth; an alarm more than {100 * near:.0f} cm from every object is marked "
           "<b>far</b>: a false alarm or a wall).</p>",
           "<table><tr><th>scene</th><th>rake</th><th>x, y (m)</th><th>nearest</th><th>gap to object</th>"
           "<th>gap to wall</th><th>score / threshold</th><th></th></tr>"]
    for r in at["rows"]:
        far = r["gap_to_object_m"] is None or r["gap_to_object_m"] > near
        out.append(f"<tr><td>{html.escape(r['scene'])}</td><td>{r['rake_id']}</td><td>{r['x']:.3f}, {r['y']:.3f}</td>"
                   f"<td>{html.escape(str(r['nearest_object']))}</td><td>{_cm(r['gap_to_object_m'])}</td>"
                   f"<td>{_cm(r['gap_to_wall_m'])}</td><td>{r['score']:.2f} / {r['threshold']:.2f}</td>"
                   f"<td>{'<b>far</b>' if far else 'near'}</td></tr>")
    out.append("</table>")
    for sc, sm in at["per_scene"].items():
        out.append(f"<p>{html.escape(sc)}: {sm['alarms']} alarm(s), {sm['near_object']} within {100 * near:.0f} cm "
                   f"of an object, {sm['far_from_objects']} far; median gap {_cm(sm['gap_median_m'])}.</p>")
    return "".join(out)


def _outline_truth_html(ot: dict | None) -> str:
    if not ot:
        return ""
    verdict = "overlaps the object" if ot["outline_overlaps_object"] else \
        ("<b>overlaps no object</b>" if ot["outlines"] else "none drawn")
    rows = "".join(f"<li>{o['cells']} cells, {o['overlap_cells']} on an object; centroid {o['centroid']}, "
                   f"{_cm(o['centroid_gap_to_object_m'])} from {html.escape(str(o['centroid_nearest_object']))}</li>"
                   for o in ot["per_outline"])
    return (f"<p>Against the scene: IoU of the object mask {ot['iou']:.3f}, of the drawn outline(s) "
            f"{ot['outline_iou']:.3f} ({ot['overlap_cells']} of {ot['outline_cells']} outline cells on the "
            f"{ot['truth_cells']} object cells); the outline {verdict}.</p><ul>{rows}</ul>")


def write_report(mission) -> Path:
    from services.tools.bench.explore import truth_shapes
    from services.tools.truth import outline_truth
    from services.tools.plotting import plot_map
    from services.ground_station.report import write_report as ground_report
    from services.jamming_detector.calibration import format_table
    from services.sim.scene import load_scene

    r = mission.result
    run = r.run_dir
    figs = r.figures
    sections = []
    # calibration
    if mission.calibration is not None:
        table = format_table(mission.calibration)
        sections.append(("Calibration in the sample container (paper Table 2)", f"<pre>{html.escape(table)}</pre>"))
    # detection
    prox = figs.get("proximity")
    if prox:
        try:
            png, replay = detection_plot(prox.get("rake_id"), run / "bag")
        except Exception as exc:   # the report must still be written
            log.exception("detection plot failed")
            png, replay = None, {"error": str(exc)}
        prox["replay"] = replay
        body = "<table>" + "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
                                   for k, v in prox.items() if k != "replay") + "</table>"
        if png:
            (run / "detection.png").write_bytes(png)
            body += f'<img src="{_b64(png)}" alt="detection plot">'
        body += f"<p>offline replay: {html.escape(json.dumps(replay))}</p>"
        sections.append(("Online proximity sensing toward the buried cylinders (paper Fig. 4)", body))
    # exploration
    state = getattr(mission, "map_state", None)
    expl = figs.get("exploration")
    if state is not None:
        if expl is None:            # interrupted while exploring: the map so far
            expl = figs["exploration"] = {"state": "interrupted"}
        scene = load_scene("sandbox_square")
        paths = [mission.session.paths[k] for k in sorted(mission.session.paths)] if mission.session else []
        png = plot_map(state, truth_shapes(scene), paths, title="sandbox_square")
        (run / "map.png").write_bytes(png)
        (run / "map.json").write_text(json.dumps(state), encoding="utf-8")
        try:        # the map against the scene: IoU of the mask and of the drawn outlines, overlap
            ot = outline_truth(state, scene)
            expl.update({k: ot[k] for k in ("iou", "outline_iou", "outline_overlaps_object")})
            expl["outline_truth"] = ot
        except Exception as exc:
            log.warning("outline truth not computed: %s", exc)
        body = "<table>" + "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
                                   for k, v in (expl or {}).items() if k not in ("outline_truth", "alarm_truth"))
        body += "</table>" + _outline_truth_html(expl.get("outline_truth"))
        body += f'<img src="{_b64(png)}" alt="exploration map">'
        sections.append(("Exploration of the sandbox (paper Fig. 5)", body))
    # every alarm against the truth (the scene the sim ran when it fired)
    try:
        figs["alarm_truth"] = mission_alarm_truth(mission.session)
    except Exception as exc:      # the report must still be written
        log.exception("alarm truth failed")
        figs["alarm_truth"] = {"error": str(exc)}
    if expl is not None and "per_scene" in figs["alarm_truth"]:
        expl["alarm_truth"] = figs["alarm_truth"]["per_scene"].get("sandbox_square", alarm_summary([]))
    sections.append(("Every alarm against the ground truth", _alarm_truth_html(figs["alarm_truth"])))
    # ground
    ground_dir = run / "graph" / "ground"
    try:
        n = ground_report(ground_dir, run / "ground_report.html")
        figs["ground_summaries"] = n
        shot = ('<p>The live ground page at the end of the mission: <a href="ground_page.png">ground_page.png</a></p>'
                '<a href="ground_page.png"><img src="ground_page.png" alt="ground page" style="max-width:100%"></a>'
                if (run / "ground_page.png").is_file() else "<p>no screenshot of the live ground page</p>")
        sections.append(("The ground station's digest",
                         f'<p>{n} summaries arrived on the ground through the space link: '
                         f'<a href="ground_report.html">ground_report.html</a></p>' + shot))
    except Exception as exc:
        log.warning("ground report failed: %s", exc)
        figs["ground_summaries"] = 0
        sections.append(("The ground station's digest", f"<p>not available: {html.escape(str(exc))}</p>"))
    bags = sorted((run / "bag").glob("*.mcap"))
    figs["bag_files"] = [b.name for b in bags]
    figs["bag_bytes"] = sum(b.stat().st_size for b in bags)
    timings = r.timings_s
    interrupted = getattr(r, "interrupted", None)
    (run / "figures.json").write_text(json.dumps({"figures": figs, "timings_s": timings, "interrupted": interrupted},
                                                 indent=1, default=str), encoding="utf-8")
    o = mission.opts
    phases = figs.get("phases", {})
    head = (f"<p class='interrupted'><b>INTERRUPTED</b> during {html.escape(interrupted)}: this report holds "
            "what was done until then.</p>" if interrupted else "")
    head += (f"<p>material <b>{html.escape(o.material)}</b>, planet <b>{html.escape(o.planet)}</b>, "
            f"sim speed {'max' if o.speed == 0 else f'{o.speed:g}x'}, seed {o.seed}; "
            f"sim time {figs.get('sim_time_s', 0):.0f} s in {timings.get('total', 0):.0f} s wall.</p>"
            "<table><tr><th>phase</th><th>wall</th><th>sim</th><th>sim/wall</th></tr>"
            + "".join(f"<tr><th>{html.escape(k)}</th><td>{v:.1f} s</td>"
                      f"<td>{phases.get(k, {}).get('sim_s', '')}</td><td>{phases.get(k, {}).get('sim_per_wall') or ''}</td></tr>"
                      for k, v in timings.items()) + "</table>"
            f"<p>bag: {', '.join(html.escape(b) for b in figs['bag_files'])} ({figs['bag_bytes'] / 1e6:.1f} MB)</p>")
    page = ["<!doctype html><html><head><meta charset='utf-8'><title>GRAINS demo report</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}th{text-align:left;padding-right:1em}"
            "img{max-width:100%}pre{background:#f4f4f4;padding:.5em}.interrupted{background:#fdd;padding:.5em}"
            "</style></head><body>",
            "<h1>GRAINS demo report</h1>", head]
    for title, body in sections:
        page += [f"<h2>{html.escape(title)}</h2>", body]
    page.append("</body></html>")
    (run / "report.html").write_text("\n".join(page), encoding="utf-8")
    return run / "report.html"
