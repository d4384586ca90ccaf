"""The supervisor's live page (GET /): one self-contained HTML document, no external scripts or
styles (it must work with no internet).

Every POLL_MS it reads v1/sessions, then v1/sessions/<id> for each live episode (at most
MAX_PLOTS plots, the rest are listed in the table), v1/stats and v1/policy, and redraws with
hand-written SVG: q_local and q_global over control steps (grey bands where recovery steps ran:
they have no quality sample), decisions as markers coloured by mode (recovery decisions also as a
vertical line across the plot). URLs are relative so the page also works behind a path prefix.
Text from the server goes in through textContent, never innerHTML.

Elements the tests look for: #empty ("no running episodes"), #sessions > .episode[data-episode-id]
with svg.plot, polyline.q-local, polyline.q-global, circle.decision[data-mode], line.recovery,
rect.rollback, .q-local-value, .q-global-value; #stats span.stat[data-stat]; #policy; #status.
"""

LIVE_PAGE = r"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>agentic-exec supervisor</title>
<style>
  :root { --execute: #2e7d32; --retry: #ef8f00; --repair: #8e24aa; --reset: #c62828;
          --ql: #1565c0; --qg: #d84315; --fg: #222; --muted: #666; --line: #ddd; }
  body { font: 14px/1.4 system-ui, sans-serif; color: var(--fg); margin: 0; background: #fafafa; }
  header { display: flex; gap: 1.5em; align-items: baseline; padding: .6em 1em; background: #fff;
           border-bottom: 1px solid var(--line); flex-wrap: wrap; }
  header h1 { font-size: 1.15em; margin: 0; }
  #status { margin-left: auto; color: var(--muted); }
  #status.error { color: var(--reset); font-weight: 600; }
  main { padding: .8em 1em; }
  #stats { display: flex; gap: 1.2em; flex-wrap: wrap; margin-bottom: .6em; }
  #stats .stat b { font-variant-numeric: tabular-nums; }
  .legend { display: flex; gap: 1em; flex-wrap: wrap; color: var(--muted); margin-bottom: .8em; }
  .swatch { display: inline-block; width: 1.6em; height: .25em; vertical-align: middle; margin-right: .3em; }
  .dot { display: inline-block; width: .7em; height: .7em; border-radius: 50%; vertical-align: middle;
         margin-right: .3em; }
  #empty { color: var(--muted); font-size: 1.2em; padding: 2em 0; text-align: center; }
  table { border-collapse: collapse; margin-bottom: 1em; background: #fff; }
  th, td { border: 1px solid var(--line); padding: .2em .6em; text-align: left; font-variant-numeric: tabular-nums; }
  th { background: #f0f0f0; font-weight: 600; }
  #sessions { display: grid; grid-template-columns: repeat(auto-fill, minmax(520px, 1fr)); gap: .8em; }
  .episode { background: #fff; border: 1px solid var(--line); border-radius: 6px; padding: .5em .7em; }
  .episode h2 { font-size: 1em; margin: 0 0 .2em; word-break: break-all; }
  .episode .meta { color: var(--muted); display: flex; gap: 1em; flex-wrap: wrap; }
  .mode { font-weight: 600; }
  .mode-EXECUTE { color: var(--execute); } .mode-RETRY { color: var(--retry); }
  .mode-REPAIR { color: var(--repair); } .mode-RESET { color: var(--reset); }
  svg.plot { width: 100%; height: auto; display: block; }
  svg .axis { stroke: #999; stroke-width: 1; }
  svg .grid { stroke: #eee; stroke-width: 1; }
  svg text { font-size: 10px; fill: var(--muted); }
  svg polyline { fill: none; stroke-width: 1.8; }
  svg polyline.q-local { stroke: var(--ql); }
  svg polyline.q-global { stroke: var(--qg); }
  svg rect.rollback { fill: #000; opacity: .06; }
</style>
</head>
<body>
<header>
  <h1>agentic-exec supervisor</h1>
  <span id="policy">policy: &ndash;</span>
  <span id="status">connecting&hellip;</span>
</header>
<main>
  <div id="stats"></div>
  <div class="legend">
    <span><span class="swatch" style="background: var(--ql)"></span>q_local</span>
    <span><span class="swatch" style="background: var(--qg)"></span>q_global</span>
    <span><span class="dot" style="background: var(--execute)"></span>EXECUTE</span>
    <span><span class="dot" style="background: var(--retry)"></span>RETRY</span>
    <span><span class="dot" style="background: var(--repair)"></span>REPAIR</span>
    <span><span class="dot" style="background: var(--reset)"></span>RESET</span>
    <span><span class="swatch" style="background: #ddd; height: .8em"></span>recovery steps</span>
  </div>
  <p id="empty">no running episodes</p>
  <table id="table" hidden>
    <thead><tr><th>episode</th><th>task</th><th>low-level policy</th><th>steps</th><th>nominal</th>
      <th>q_local</th><th>q_global</th><th>last mode</th><th>retry / repair / reset</th></tr></thead>
    <tbody></tbody>
  </table>
  <div id="sessions"></div>
</main>
<script>
"use strict";
const POLL_MS = 1000;
const MAX_PLOTS = 16;
const MODE_COLOURS = { EXECUTE: "#2e7d32", RETRY: "#ef8f00", REPAIR: "#8e24aa", RESET: "#c62828" };
const SVG_NS = "http://www.w3.org/2000/svg";
// Plot geometry in SVG user units; the SVG scales to its card's width.
const W = 600, H = 220, M = { left: 40, right: 12, top: 10, bottom: 34 };
const PW = W - M.left - M.right, PH = H - M.top - M.bottom;
const STRIP_Y = M.top + PH + 16;  // the row of decision markers under the plot
const cards = new Map();  // episode_id -> card element

function fmt(q) { return (q === null || q === undefined || Number.isNaN(q)) ? "\u2013" : q.toFixed(3); }

function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

function svg(tag, attrs, parent) {
  const e = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

// 1, 2 or 5 times a power of ten, at least `raw`: round numbers on the step axis.
function niceStep(raw) {
  const p = Math.pow(10, Math.floor(Math.log10(Math.max(raw, 1))));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function sessionUrl(id) {
  // Episode ids contain "/": keep the separators, encode each part.
  return "v1/sessions/" + id.split("/").map(encodeURIComponent).join("/");
}

async function getJson(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (!r.ok) throw new Error(url + ": HTTP " + r.status);
  return r.json();
}

function makeCard(id) {
  const card = el("section", { class: "episode", "data-episode-id": id });
  card.appendChild(el("h2", {}, id));
  const meta = el("div", { class: "meta" });
  for (const name of ["task", "steps", "q-local-value", "q-global-value", "last-mode", "recoveries"])
    meta.appendChild(el("span", { class: name }));
  card.appendChild(meta);
  card.appendChild(svg("svg", { class: "plot", viewBox: `0 0 ${W} ${H}`, role: "img",
                                "aria-label": "quality of " + id }));
  return card;
}

function drawPlot(plot, detail) {
  plot.replaceChildren();
  const quality = detail.quality || [], decisions = detail.decisions || [];
  // x is the control step: recovery steps take room on the axis (grey bands) but have no sample.
  let xmax = Math.max(1, (detail.steps || 0) - 1);
  for (const p of quality) xmax = Math.max(xmax, p.step);
  for (const d of decisions) xmax = Math.max(xmax, d.step);
  const x = s => M.left + PW * s / xmax;
  const y = q => M.top + PH * (1 - Math.min(1, Math.max(0, q)));

  for (const q of [0, 0.25, 0.5, 0.75, 1]) {
    svg("line", { class: q === 0 ? "axis" : "grid", x1: M.left, x2: M.left + PW, y1: y(q), y2: y(q) }, plot);
    svg("text", { x: M.left - 4, y: y(q) + 3, "text-anchor": "end" }, plot).textContent = q.toFixed(2);
  }
  svg("line", { class: "axis", x1: M.left, x2: M.left, y1: M.top, y2: M.top + PH }, plot);
  const tick = niceStep(xmax / 5);
  for (let s = 0; s <= xmax; s += tick)
    svg("text", { x: x(s), y: H - 2, "text-anchor": "middle" }, plot).textContent = String(s);
  svg("text", { x: M.left - 10, y: H - 2, "text-anchor": "end" }, plot).textContent = "step";
  svg("text", { x: M.left - 6, y: STRIP_Y + 3, "text-anchor": "end" }, plot).textContent = "mode";

  // Rollback bands and recovery decisions first, so the quality lines stay on top of them.
  for (let i = 1; i < quality.length; i++) {
    const a = quality[i - 1].step, b = quality[i].step;
    if (b - a > 1) svg("rect", { class: "rollback", x: x(a), y: M.top, width: x(b) - x(a), height: PH }, plot);
  }
  for (const d of decisions) {
    if (d.mode === "EXECUTE") continue;
    svg("line", { class: "recovery", "data-mode": d.mode, x1: x(d.step), x2: x(d.step),
                  y1: M.top, y2: M.top + PH, stroke: MODE_COLOURS[d.mode] || "#000",
                  "stroke-dasharray": "4 3", "stroke-width": 1.2 }, plot);
  }
  const line = (cls, key) => svg("polyline", { class: cls,
    points: quality.map(p => `${x(p.step).toFixed(1)},${y(p[key]).toFixed(1)}`).join(" ") }, plot);
  line("q-local", "q_local");
  line("q-global", "q_global");

  for (const d of decisions) {
    const c = svg("circle", { class: "decision", "data-mode": d.mode, cx: x(d.step), cy: STRIP_Y,
                              r: d.mode === "EXECUTE" ? 2.5 : 4.5, fill: MODE_COLOURS[d.mode] || "#000" }, plot);
    const when = d.time ? new Date(d.time * 1000).toLocaleTimeString() + " " : "";
    svg("title", {}, c).textContent = `${when}step ${d.step} (nominal ${d.nominal_step}): ${d.mode} ` +
      `(q_local ${fmt(d.q_local)}, q_global ${fmt(d.q_global)}, policy v${d.policy_version})`;
  }
}

function recoveriesText(r) {
  r = r || {};
  return `${r.RETRY || 0} / ${r.REPAIR || 0} / ${r.RESET || 0}`;
}

function updateCard(card, s, detail) {
  const set = (cls, text) => { card.querySelector("." + cls).textContent = text; };
  set("task", `${s.task_id} \u00b7 ${s.low_level_policy}`);
  set("steps", `step ${s.steps} (nominal ${s.nominal_steps})`);
  set("q-local-value", "q_local " + fmt(s.q_local));
  set("q-global-value", "q_global " + fmt(s.q_global));
  const mode = card.querySelector(".last-mode");
  mode.textContent = s.last_mode || "no decision yet";
  mode.className = "last-mode mode" + (s.last_mode ? " mode-" + s.last_mode : "");
  set("recoveries", "retry/repair/reset " + recoveriesText(s.recoveries));
  if (detail) drawPlot(card.querySelector("svg.plot"), detail);
}

function renderTable(sessions) {
  const table = document.getElementById("table");
  const body = table.querySelector("tbody");
  body.replaceChildren();
  for (const s of sessions) {
    const tr = el("tr", { "data-episode-id": s.episode_id });
    for (const v of [s.episode_id, s.task_id, s.low_level_policy, s.steps, s.nominal_steps, fmt(s.q_local),
                     fmt(s.q_global)]) tr.appendChild(el("td", {}, String(v)));
    tr.appendChild(el("td", { class: "mode" + (s.last_mode ? " mode-" + s.last_mode : "") }, s.last_mode || "\u2013"));
    tr.appendChild(el("td", {}, recoveriesText(s.recoveries)));
    body.appendChild(tr);
  }
  table.hidden = sessions.length === 0;
}

function renderStats(st) {
  const box = document.getElementById("stats");
  box.replaceChildren();
  const n = st.sessions, lat = st.decision_latency_ms;
  const items = [
    ["live", n.live], ["started", n.total], ["finished", n.finished], ["cancelled", n.cancelled], ["errors", n.error],
    ["successes", st.successes], ["failures", st.failures],
  ];
  for (const [m, count] of Object.entries(st.decisions)) items.push([m, count]);
  items.push(["decision p50 ms", fmt(lat.p50)], ["p99 ms", fmt(lat.p99)]);
  for (const [k, v] of items) {
    const s = el("span", { class: "stat", "data-stat": k }, k + " ");
    s.appendChild(el("b", {}, String(v)));
    box.appendChild(s);
  }
}

async function refresh() {
  const status = document.getElementById("status");
  try {
    const [list, stats, policy] = await Promise.all([getJson("v1/sessions"), getJson("v1/stats"),
                                                     getJson("v1/policy")]);
    const sessions = list.sessions;
    const plotted = sessions.slice(0, MAX_PLOTS);
    // An episode may end between the two requests: its detail is then simply skipped.
    const details = await Promise.all(plotted.map(s => getJson(sessionUrl(s.episode_id)).catch(() => null)));

    document.getElementById("policy").textContent = `policy: ${policy.name} v${policy.version}`;
    renderStats(stats);
    renderTable(sessions);
    document.getElementById("empty").hidden = sessions.length > 0;

    const container = document.getElementById("sessions");
    const live = new Set(plotted.map(s => s.episode_id));
    for (const [id, card] of cards) if (!live.has(id)) { card.remove(); cards.delete(id); }
    plotted.forEach((s, i) => {
      let card = cards.get(s.episode_id);
      if (!card) { card = makeCard(s.episode_id); cards.set(s.episode_id, card); }
      if (container.children[i] !== card) container.insertBefore(card, container.children[i] || null);
      updateCard(card, s, details[i]);
    });
    status.textContent = "updated " + new Date().toLocaleTimeString() +
      (sessions.length > MAX_PLOTS ? ` (plots for the first ${MAX_PLOTS} of ${sessions.length})` : "");
    status.className = "";
  } catch (e) {
    status.textContent = "supervisor unreachable: " + e.message;
    status.className = "error";
  }
  setTimeout(refresh, POLL_MS);  // chained, not setInterval: a slow answer never piles requests up
}

refresh();
</script>
</body>
</html>
"""
