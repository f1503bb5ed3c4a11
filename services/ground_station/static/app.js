// GRAINS ground page: state over server-sent events, drawn with plain DOM and canvas (no build, no library).
"use strict";
const S = { datums: [], latest: [], alarms: [], commands: [], gaps: [], map: null, detection: null,
            offsetMs: 0, following: true, cursor: null, axis: "ert", meta: {} };
const $ = (id) => document.getElementById(id);

// ---- times --------------------------------------------------------------------------------------
const ROVER_EPOCH_NS = 1e17;   // rover stamps below this are a mission clock (sim time), above it UNIX time
function fmtRover(ns) {
  if (ns === null || ns === undefined) return "–";
  if (ns < ROVER_EPOCH_NS) return "t=" + (ns / 1e9).toFixed(2) + " s";
  return new Date(ns / 1e6).toISOString().substring(11, 23) + " UTC";
}
function fmtErt(ns) {
  if (ns === null || ns === undefined) return "–";
  return new Date(ns / 1e6).toISOString().substring(11, 23) + " UTC";
}
function timeOf(x, axis) {                        // a datum's time on the chosen axis (ns)
  const t = axis === "rover" ? x.rover_ns : x.ert_ns;
  return t === null || t === undefined ? x.ert_ns : t;
}
function groundNowNs() { return (Date.now() + S.offsetMs) * 1e6; }
function cursorNs() { return S.following || S.cursor === null ? Infinity : S.cursor; }
function visible(x) { return timeOf(x, S.axis) <= cursorNs(); }
// the ground time the page judges staleness at: now when following, the cursor on the ground axis
function judgeNowNs() { return (!S.following && S.axis === "ert" && S.cursor !== null) ? S.cursor : groundNowNs(); }

// ---- intake -------------------------------------------------------------------------------------
function apply(st, full) {
  S.offsetMs = st.now_ns / 1e6 - Date.now();
  S.datums = full ? st.datums : S.datums.concat(st.datums);
  if (S.datums.length > 5000) S.datums = S.datums.slice(-5000);
  Object.assign(S, { latest: st.latest, alarms: st.alarms, commands: st.commands, gaps: st.gaps,
                     map: st.map, detection: st.detection, meta: st });
  render();
}
function connect() {
  const es = new EventSource("api/events");
  es.addEventListener("state", (e) => apply(JSON.parse(e.data), true));
  es.addEventListener("update", (e) => apply(JSON.parse(e.data), false));
  es.onerror = () => { $("meta").textContent = "page lost the ground station; reconnecting ..."; };
}

// ---- time control -------------------------------------------------------------------------------
function range() {
  const ts = S.datums.map((d) => timeOf(d, S.axis));
  return ts.length ? [Math.min(...ts), Math.max(...ts)] : [0, 0];
}
$("live").onclick = () => { S.following = true; S.cursor = null; render(); };
$("pause").onclick = () => { if (S.following) { S.following = false; S.cursor = range()[1]; } render(); };
$("axis").onchange = (e) => { S.axis = e.target.value; S.cursor = S.following ? null : range()[1]; render(); };
$("scrub").oninput = (e) => {
  const [lo, hi] = range();
  S.following = false;
  S.cursor = lo + (hi - lo) * e.target.value / 1000;
  render();
};

// ---- tables -------------------------------------------------------------------------------------
function cell(text, cls) { const td = document.createElement("td"); td.textContent = text; if (cls) td.className = cls; return td; }
function fill(tbody, rows) { tbody.replaceChildren(...rows); }

function ack(id) {
  fetch("api/ack", { method: "POST", headers: { "Content-Type": "application/json" },
                     body: JSON.stringify({ alarm_id: id, operator: $("operator").value }) })
    .then((r) => r.json()).then((rec) => {
      const a = S.alarms.find((x) => x.id === id);
      if (a && rec.operator) { a.acked_by = rec.operator; a.acked_ert_ns = rec.acked_wall_ns; render(); }
    });
}

function renderAlarms() {
  const rows = S.alarms.filter(visible).slice().reverse().map((a) => {
    const tr = document.createElement("tr");
    tr.className = a.severity + (a.acked_by ? "" : " unacked");
    tr.dataset.kind = a.kind; tr.dataset.id = a.id; tr.dataset.acked = a.acked_by ? "yes" : "no";
    tr.append(cell(a.severity), cell(a.kind + ": " + a.text), cell(fmtRover(a.rover_ns), "t"), cell(fmtErt(a.ert_ns), "t"),
              cell(a.active ? "ACTIVE" : (a.cleared_ert_ns ? "cleared " + fmtErt(a.cleared_ert_ns) : "event")));
    const td = document.createElement("td");
    if (a.acked_by) td.textContent = "acknowledged by " + a.acked_by + " at " + fmtErt(a.acked_ert_ns);
    else { const b = document.createElement("button"); b.textContent = "acknowledge"; b.className = "ack"; b.onclick = () => ack(a.id); td.append(b); }
    tr.append(td);
    return tr;
  });
  fill($("alarms").tBodies[0], rows);
  const n = S.alarms.filter((a) => !a.acked_by).length;
  $("unacked").textContent = n + (n === 1 ? " alarm" : " alarms") + " to acknowledge";
  $("unacked").className = "pill" + (n ? " attention" : "");
}

function renderLatest() {
  // the latest value per key as of the cursor: from the datums when scrolled back, else the server's table
  let rows = S.latest;
  if (!S.following) {
    const byKey = {};
    for (const d of S.datums) if (visible(d)) byKey[d.key] = d;
    rows = S.latest.map((r) => byKey[r.key] ? { ...r, rover_ns: byKey[r.key].rover_ns, ert_ns: byKey[r.key].ert_ns,
                                                 text: summary(byKey[r.key]) } : null).filter(Boolean);
  }
  const now = judgeNowNs();
  fill($("latest").tBodies[0], rows.map((r) => {
    const tr = document.createElement("tr");
    tr.dataset.key = r.key;
    let fresh = "event (no rate)";
    let stale = false;
    if (r.stale_after_s !== null) {
      const age = (now - r.rover_wall_ns) / 1e9;
      stale = age > r.stale_after_s;
      fresh = (stale ? "STALE " : "fresh ") + age.toFixed(1) + " s (limit " + r.stale_after_s.toFixed(1) + " s)";
    }
    tr.dataset.stale = stale ? "yes" : "no";
    if (stale) tr.className = "stale";
    tr.append(cell(r.key), cell(r.text), cell(fmtRover(r.rover_ns), "t"), cell(fmtErt(r.ert_ns), "t"), cell(fresh, "fresh"));
    return tr;
  }));
}
function summary(d) {   // the row text for a datum when scrolled back (the server's text is for the newest)
  return Object.entries(d.body).filter(([, v]) => typeof v !== "object" || v === null).map(([k, v]) => k + "=" + v).join(", ").slice(0, 160);
}

function renderGap() {
  const g = S.gaps[S.gaps.length - 1];
  const div = $("gap");
  if (!g) return;
  const head = document.createElement("p");
  if (g.end_ert_ns === null) {       // still out: nothing to compare yet
    head.textContent = "LINK OUT since " + fmtErt(g.start_ert_ns) + ": the latest values are kept as they were, " +
      "to show what changed when summaries arrive again";
    div.replaceChildren(head);
    return;
  }
  head.textContent = "link out from " + fmtErt(g.start_ert_ns) + " to " + fmtErt(g.end_ert_ns) + ": " + g.changed.length + " key(s) changed";
  const t = document.createElement("table");
  t.id = "gaptable";
  t.innerHTML = "<thead><tr><th>key</th><th>before the outage</th><th>now</th><th>rover time</th></tr></thead>";
  const tb = document.createElement("tbody");
  for (const c of g.changed) {
    const tr = document.createElement("tr");
    tr.append(cell(c.key), cell(c.before), cell(c.after), cell(fmtRover(c.rover_ns), "t"));
    tb.append(tr);
  }
  t.append(tb);
  div.replaceChildren(head, t);
}

function renderCommands() {
  const rows = S.commands.filter((c) => c.ert_ns === null || timeOf(c, S.axis) <= cursorNs()).slice().reverse().map((c) => {
    const tr = document.createElement("tr");
    tr.dataset.kind = c.kind;
    const done = c.outcome_ert_ns !== null && (S.following || (S.axis === "rover" ? c.outcome_rover_ns : c.outcome_ert_ns) <= cursorNs());
    tr.append(cell(c.detail), cell(fmtRover(c.rover_ns), "t"), cell(fmtErt(c.ert_ns), "t"),
              cell(done || c.kind === "stop" ? c.outcome : "pending"),
              cell(done ? fmtRover(c.outcome_rover_ns) + " / " + fmtErt(c.outcome_ert_ns) : "", "t"));
    return tr;
  });
  fill($("commands").tBodies[0], rows);
}

// ---- pictures -----------------------------------------------------------------------------------
const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
function colour(v) {
  const x = Math.max(0, Math.min(1, v)) * (VIRIDIS.length - 1), i = Math.min(VIRIDIS.length - 2, Math.floor(x)), f = x - i;
  const c = VIRIDIS[i].map((a, k) => Math.round(a + (VIRIDIS[i + 1][k] - a) * f));
  return "rgb(" + c.join(",") + ")";
}
function frame(ctx, w, h, text) { ctx.clearRect(0, 0, w, h); ctx.fillStyle = "#888"; ctx.font = "13px sans-serif"; ctx.fillText(text, 10, 20); }

function drawMap() {
  const cv = $("map"), ctx = cv.getContext("2d"), W = cv.width, H = cv.height;
  const m = S.map && visible(S.map) ? S.map : null;
  if (!m) { frame(ctx, W, H, "no map summary yet"); cv.dataset.drawn = "no"; $("mapinfo").textContent = ""; return; }
  const pad = 30, w = m.nx * m.dx, h = m.ny * m.dx, s = Math.min((W - 2 * pad) / w, (H - 2 * pad) / h);
  const X = (x) => pad + (x - m.x0) * s, Y = (y) => H - pad - (y - m.y0) * s;
  ctx.clearRect(0, 0, W, H);
  for (let j = 0; j < m.ny; j++) for (let i = 0; i < m.nx; i++) {
    ctx.fillStyle = colour(Number(m.mean_q[j * m.nx + i]) / 9);
    ctx.fillRect(X(m.x0 + i * m.dx), Y(m.y0 + (j + 1) * m.dx), m.dx * s + 0.5, m.dx * s + 0.5);
  }
  ctx.strokeStyle = "#e22"; ctx.lineWidth = 2;
  for (const o of m.outlines || []) {
    if (!o.length) continue;
    ctx.beginPath(); ctx.moveTo(X(o[0][0]), Y(o[0][1]));
    for (const p of o) ctx.lineTo(X(p[0]), Y(p[1]));
    ctx.closePath(); ctx.stroke();
  }
  // the rakes so far: commanded start -> goal, and where each one stopped
  const inside = (p) => p[0] >= m.x0 && p[0] <= m.x0 + w && p[1] >= m.y0 && p[1] <= m.y0 + h;
  ctx.lineWidth = 1;
  let rakes = 0;
  for (const d of S.datums) {
    if (!visible(d)) continue;
    if (d.kind === "rake_cmd" && d.body.start && d.body.goal && inside(d.body.start)) {
      ctx.strokeStyle = "rgba(255,255,255,0.8)"; ctx.beginPath();
      ctx.moveTo(X(d.body.start[0]), Y(d.body.start[1])); ctx.lineTo(X(d.body.goal[0]), Y(d.body.goal[1])); ctx.stroke();
      rakes++;
    } else if ((d.kind === "rake_result" || d.kind === "fault") && d.body.stop_xy && inside(d.body.stop_xy)) {
      const x = X(d.body.stop_xy[0]), y = Y(d.body.stop_xy[1]);
      for (const [c, lw] of [["#000", 4], [d.body.outcome === "stopped_by_detector" ? "#f33" : "#fff", 2]]) {
        ctx.strokeStyle = c; ctx.lineWidth = lw;
        ctx.beginPath(); ctx.moveTo(x - 6, y - 6); ctx.lineTo(x + 6, y + 6); ctx.moveTo(x + 6, y - 6); ctx.lineTo(x - 6, y + 6); ctx.stroke();
      }
      ctx.lineWidth = 1;
    }
  }
  ctx.fillStyle = "#333"; ctx.font = "11px sans-serif";
  ctx.fillText("x " + m.x0.toFixed(2) + " .. " + (m.x0 + w).toFixed(2) + " m", pad, H - 8);
  ctx.save(); ctx.translate(12, H - pad); ctx.rotate(-Math.PI / 2); ctx.fillText("y " + m.y0.toFixed(2) + " .. " + (m.y0 + h).toFixed(2) + " m", 0, 0); ctx.restore();
  cv.dataset.drawn = "yes";
  $("mapinfo").textContent = "slides " + m.slides_done + "/" + m.slides_budget + ", " + m.observations + " observations, " +
    (m.outlines || []).length + " outline(s) (red), " + rakes + " rake(s) (white: start to goal; × where it stopped, red = the detector); rover " + fmtRover(m.rover_ns) + ", ground " + fmtErt(m.ert_ns);
}

function plot(ctx, box, xs, series, opts) {   // series: [{ys, colour, label, dash}]; box: [x, y, w, h]
  const [bx, by, bw, bh] = box;
  const all = series.flatMap((s) => s.ys).concat(opts.hlines ? opts.hlines.map((l) => l.y) : []).filter(Number.isFinite);
  if (!xs.length || !all.length) return;
  let lo = Math.min(...all), hi = Math.max(...all); if (hi === lo) { hi += 1; lo -= 1; }
  const [x0, x1] = opts.xrange || [Math.min(...xs), Math.max(...xs) === Math.min(...xs) ? Math.min(...xs) + 1 : Math.max(...xs)];
  const X = (x) => bx + (x - x0) / (x1 - x0) * bw, Y = (y) => by + bh - (y - lo) / (hi - lo) * bh;
  ctx.strokeStyle = "#ccc"; ctx.strokeRect(bx, by, bw, bh);
  ctx.fillStyle = "#333"; ctx.font = "10px sans-serif";
  ctx.fillText(hi.toFixed(2), bx + 2, by + 10); ctx.fillText(lo.toFixed(2), bx + 2, by + bh - 2);
  ctx.fillText(opts.ylabel || "", bx + bw - 40, by + 10);
  for (const l of opts.hlines || []) {
    ctx.strokeStyle = l.colour; ctx.setLineDash([5, 3]); ctx.beginPath(); ctx.moveTo(bx, Y(l.y)); ctx.lineTo(bx + bw, Y(l.y)); ctx.stroke(); ctx.setLineDash([]);
  }
  if (opts.xticks) {
    ctx.fillStyle = "#333";
    for (let t = Math.ceil(x0 / opts.xticks) * opts.xticks; t <= x1 + 1e-9; t += opts.xticks) {
      ctx.fillText(t.toFixed(0) + " s", X(t) - 8, by + bh + 10);
      ctx.strokeStyle = "#eee"; ctx.beginPath(); ctx.moveTo(X(t), by); ctx.lineTo(X(t), by + bh); ctx.stroke();
    }
  }
  for (const v of opts.vlines || []) { ctx.strokeStyle = "#e22"; ctx.beginPath(); ctx.moveTo(X(v), by); ctx.lineTo(X(v), by + bh); ctx.stroke(); }
  let ly = by + 12;
  for (const s of series) {
    const sx = s.xs || xs;
    ctx.strokeStyle = s.colour; ctx.lineWidth = 1.2; ctx.setLineDash(s.dash || []); ctx.beginPath();
    let pen = false;
    s.ys.forEach((y, i) => { if (!Number.isFinite(y)) { pen = false; return; } if (pen) ctx.lineTo(X(sx[i]), Y(y)); else ctx.moveTo(X(sx[i]), Y(y)); pen = true; });
    ctx.stroke(); ctx.setLineDash([]);
    ctx.fillStyle = s.colour;
    if (s.dots) s.ys.forEach((y, i) => { if (Number.isFinite(y)) { ctx.beginPath(); ctx.arc(X(sx[i]), Y(y), 3, 0, 2 * Math.PI); ctx.fill(); } });
    ctx.fillText(s.label, bx + 60, ly); ly += 12;
  }
  return { X, Y };
}

function drawDetection() {
  const cv = $("detection"), ctx = cv.getContext("2d"), W = cv.width, H = cv.height;
  const d = S.detection && visible(S.detection) ? S.detection : null;
  if (!d) { frame(ctx, W, H, "no stopped rake yet"); cv.dataset.drawn = "no"; $("detinfo").textContent = ""; return; }
  ctx.clearRect(0, 0, W, H);
  const ft = d.f.map((_, i) => d.f_t0_s + i * d.f_dt_s);
  // both panels on one time axis: seconds to the stop (0, the red line)
  const xrange = [Math.min(...ft, ...d.z_t, 0) - d.f_dt_s / 2, Math.max(...ft, ...d.z_t, 0) + d.f_dt_s / 2];
  plot(ctx, [10, 8, W - 20, H / 2 - 26], ft, [{ ys: d.f, colour: "#27c", label: "|F_xy| (N), max per " + d.f_dt_s + " s bin" }],
       { ylabel: "N", vlines: [d.stop_t_s], xrange, xticks: 2 });
  plot(ctx, [10, H / 2 + 2, W - 20, H / 2 - 30], d.z_t.length ? d.z_t : ft, [{ xs: d.z_t, ys: d.z, colour: "#2a4", dots: true, label: "z score (at each refit, the stop's last)" }],
       { ylabel: "z", hlines: [{ y: d.threshold, colour: "#e22" }], vlines: [d.stop_t_s], xrange, xticks: 2 });
  ctx.fillStyle = "#333"; ctx.font = "11px sans-serif";
  ctx.fillText("time to the stop (red line); dashed: threshold " + d.threshold, 12, H - 4);
  cv.dataset.drawn = "yes";
  $("detinfo").textContent = "rake " + d.rake_id + ": stop z " + d.stop_z + ", threshold " + d.threshold +
    "; rover " + fmtRover(d.rover_ns) + ", ground " + fmtErt(d.ert_ns);
}

function drawForce() {
  const cv = $("force"), ctx = cv.getContext("2d"), W = cv.width, H = cv.height;
  const ds = S.datums.filter((d) => d.kind === "force_stats" && visible(d));
  if (!ds.length) { frame(ctx, W, H, "no force statistics yet"); return; }
  ctx.clearRect(0, 0, W, H);
  const t0 = timeOf(ds[0], S.axis);
  const xs = ds.map((d) => (timeOf(d, S.axis) - t0) / 1e9);
  plot(ctx, [10, 8, W - 20, H - 30], xs, [{ ys: ds.map((d) => d.body.mean), colour: "#27c", label: "mean f_xy" },
                                          { ys: ds.map((d) => d.body.max), colour: "#c72", label: "max f_xy", dash: [4, 2] }], { ylabel: "N" });
  ctx.fillStyle = "#333"; ctx.font = "11px sans-serif";
  ctx.fillText((S.axis === "rover" ? "rover time" : "ground time") + " (s) from " + (S.axis === "rover" ? fmtRover(t0) : fmtErt(t0)), 12, H - 6);
}

// ---- the whole page -----------------------------------------------------------------------------
function render() {
  const m = S.meta;
  const link = $("link");
  if (m.received === undefined || !m.received) { link.textContent = "no downlink yet"; link.className = "pill"; }
  else if (m.link_down) { link.textContent = "LINK OUT: last summary " + fmtErt(m.last_ert_ns); link.className = "pill down"; }
  else { link.textContent = "link up"; link.className = "pill"; }
  $("meta").textContent = (m.received || 0) + " summaries, window " + (m.window_s || 0).toFixed(1) + " s, light delay " +
    (m.light_delay_s || 0).toFixed(1) + " s; ground time " + fmtErt(groundNowNs());
  $("live").className = S.following ? "on" : ""; $("pause").className = S.following ? "" : "on";
  const [lo, hi] = range();
  if (S.following) $("scrub").value = 1000; else if (hi > lo) $("scrub").value = Math.round(1000 * (S.cursor - lo) / (hi - lo));
  $("cursor").textContent = S.following ? "following the latest data" :
    "showing up to " + (S.axis === "rover" ? "rover " + fmtRover(S.cursor) : "ground " + fmtErt(S.cursor));
  renderAlarms(); renderLatest(); renderGap(); renderCommands();
  drawMap(); drawDetection(); drawForce();
}
setInterval(() => { if (S.meta.now_ns) { renderLatest(); $("meta").textContent = $("meta").textContent.replace(/ground time .*/, "ground time " + fmtErt(groundNowNs())); } }, 500);
connect();
