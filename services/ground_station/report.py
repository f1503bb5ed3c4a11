"""`grains ground --report OUT`: a self-contained HTML digest of the ground archive.

Reads every MCAP file of the ground station's archive directory (a file whose writer is still
running or died is salvaged first with shared/bag.recover), keeps each (link_epoch, summary_seq)
once, and writes one HTML file with inline PNG plots (matplotlib, base64): the presence map if a
map arrived, force statistics per window over rover time, the alarm / stop / fault list, the
latest health of every service, and the downlink bookkeeping (summaries, dropped items).
"""
from __future__ import annotations

import base64
import html
import io
import tempfile
from pathlib import Path

from shared import bag
from shared import topics as T
from shared.messages import DownlinkSummary
from services.ground_station.core import NS, GroundView, decode_map_grid


def load_archive(archive_dir: str | Path) -> list[DownlinkSummary]:
    """Every archived summary once, in (epoch of first appearance, summary_seq) order."""
    key = T.topic("ground_summary").key()
    seen: dict[tuple[str, int], DownlinkSummary] = {}
    files = sorted(Path(archive_dir).glob("*.mcap"))
    with tempfile.TemporaryDirectory(prefix="grains-report-") as tmp:
        for path in files:
            try:
                records = list(bag.iter_raw(path, [key]))
            except bag.BagError:           # unfinished (running or crashed): salvage its complete chunks
                fixed = Path(tmp) / path.name
                bag.recover(path, fixed)
                records = list(bag.iter_raw(fixed, [key]))
            for _key, _log_ns, _pub_ns, payload in records:
                s = DownlinkSummary.model_validate_json(payload)
                seen.setdefault((s.link_epoch, s.summary_seq), s)
    epochs: list[str] = []
    for epoch, _seq in seen:
        if epoch not in epochs:
            epochs.append(epoch)
    return sorted(seen.values(), key=lambda s: (epochs.index(s.link_epoch), s.summary_seq))


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return f'<img alt="plot" src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}">'


def _table(rows: list[dict], columns: list[str]) -> str:
    if not rows:
        return "<p><em>none</em></p>"
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(r.get(c, '')))}</td>" for c in columns) + "</tr>"
                   for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def render_html(summaries: list[DownlinkSummary], title: str = "GRAINS ground report") -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    view = GroundView()
    force_t, force_mean, force_max, force_sd = [], [], [], []
    for s in summaries:
        view.on_summary(s, s.header.wall_ns)
        for it in s.items:
            if it.kind == "force_stats":
                force_t.append(s.window_end_ns / NS)
                force_mean.append(it.body["mean"])
                force_max.append(it.body["max"])
                force_sd.append(it.body["sd"])
    parts = [f"<h1>{html.escape(title)}</h1>"]
    if summaries:
        parts.append(f"<p>{len(summaries)} summaries, link epochs {sorted({s.link_epoch for s in summaries})}, "
                     f"rover time {summaries[0].window_start_ns / NS:.1f}&ndash;{summaries[-1].window_end_ns / NS:.1f} s, "
                     f"items dropped over budget: {view.dropped_items}</p>")
    else:
        parts.append("<p>The archive holds no summaries.</p>")

    parts.append("<h2>Presence map</h2>")
    if view.map:
        m = view.map
        nx, ny, vals = decode_map_grid(m)
        import numpy as np
        lo, hi = m.get("mean_lo", 0.0), m.get("mean_hi", 1.0)
        grid = lo + np.array(vals).reshape(ny, nx) * (hi - lo)
        fig, ax = plt.subplots(figsize=(5, 4))
        extent = [m["x0"], m["x0"] + nx * m["dx"], m["y0"], m["y0"] + ny * m["dx"]]
        im = ax.imshow(grid, origin="lower", extent=extent, cmap="viridis")
        for outline in m.get("outlines", []):
            if outline:
                xs, ys = zip(*outline)
                ax.plot(xs, ys, "r-", lw=1)
        fig.colorbar(im, ax=ax, label="presence mean")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"slides {m.get('slides_done')}/{m.get('slides_budget')}, {m.get('observations')} observations")
        parts.append(_png(fig))
    else:
        parts.append("<p><em>no map summary arrived</em></p>")

    parts.append("<h2>Force statistics per window (f_xy)</h2>")
    if force_t:
        import numpy as np
        fig, ax = plt.subplots(figsize=(7, 3))
        t, mean, sd = np.array(force_t), np.array(force_mean), np.array(force_sd)
        ax.fill_between(t, mean - sd, mean + sd, alpha=0.3, label="mean ± SD")
        ax.plot(t, mean, label="mean")
        ax.plot(t, force_max, "--", label="max")
        ax.set_xlabel("rover time (s)")
        ax.set_ylabel("f_xy (N)")
        ax.legend()
        parts.append(_png(fig))
    else:
        parts.append("<p><em>no force statistics</em></p>")

    parts.append("<h2>Alarms, stops and faults</h2>")
    alarm_rows = [{**a, "rover_t_s": round(a["rover_ns"] / NS, 2)} for a in view.alarms]
    columns = ["kind", "rover_t_s"] + sorted({k for a in view.alarms for k in a} - {"kind", "rover_ns"})
    parts.append(_table(alarm_rows, columns))
    parts.append("<h2>Rake results</h2>")
    parts.append(_table(view.rake_results, ["rake_id", "outcome", "reason", "stop_xy", "path_s_m", "duration_s"]))
    parts.append("<h2>Health (latest per service)</h2>")
    parts.append(_table(list(view.health.values()), ["service", "ready", "detail", "uptime_s", "rejected", "pid"]))
    style = ("body{font-family:sans-serif;max-width:60em;margin:2em auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:2px 6px;font-size:90%}")
    return f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>" \
           f"<style>{style}</style></head><body>{''.join(parts)}</body></html>"


def write_report(archive_dir: str | Path, out: str | Path) -> int:
    """Write the HTML digest; returns the number of summaries it covers."""
    summaries = load_archive(archive_dir)
    Path(out).write_text(render_html(summaries), encoding="utf-8")
    return len(summaries)
