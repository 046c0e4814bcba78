/* ehopt design page.
 *
 * The server keeps no per-tab state: every request carries the whole state
 * (gains, amplitudes, parameter overrides, operating point). A change builds a
 * candidate state from the last good one; if the server rejects it (422), the
 * message is shown beside the field and the last good state (and its plots) stays.
 * One request per kind is in flight; newer changes wait and only the newest is sent.
 * window.ehoptDesign exposes the latencies (input event -> redrawn step response)
 * and a few helpers for the browser tests.
 *
 * The servo family (cfg.family) names what is drawn: its position under its own name
 * (theta_load, x) in its display unit (rad, mm), the states it shows beside it (a
 * cylinder's chamber pressures, in bar); the step fields are in the position's unit.
 */
"use strict";

const S = {
  cfg: null,
  fields: {},          // key -> field spec
  good: null,          // last state the server accepted
  want: null,          // last state asked for (the base of the next change)
  inflight: {},        // kind -> true
  pending: {},         // kind -> {state, meta}
  latencies: [],       // ms, input event -> step response drawn
  drawn: 0,            // step responses drawn
  charts: {},
  land: null,
  linear: null,
  tunedHere: null,
  limitPolls: 0,
  lims: {locus: {x: [-1, 1], y: [-1, 1]}, land: {x: [1, 100], y: [0.5, 100]}},
};

const COLORS = ["#1f77b4", "#d62728", "#9467bd", "#8c564b"];
const $ = (id) => document.getElementById(id);

function fmt(v, digits = 4) {
  if (v === null || v === undefined || !isFinite(v)) return "–";
  const r = Number(Number(v).toPrecision(digits));
  return (r !== 0 && (Math.abs(r) >= 1e5 || Math.abs(r) < 1e-3)) ? r.toExponential() : String(r);
}
const ms = (s) => (s === null || s === undefined) ? "–" : fmt(1e3 * s) + " ms";
const pct = (p) => (p === null || p === undefined) ? "–" : fmt(p) + " %";

/* ---------------------------------------------------------------- state */
function stateValue(state, key) {
  if (key === "kp" || key === "kd" || key === "op") return state[key];
  if (key.startsWith("impl.")) return state.impl[key.slice(5)];
  if (key.startsWith("amp.")) return state.amplitudes[+key.slice(4)];
  if (key.startsWith("param.")) return state.params[key.slice(6)];
  return undefined;
}
function withValues(state, updates) {
  const s = JSON.parse(JSON.stringify(state));
  for (const [key, v] of Object.entries(updates)) {
    if (key === "kp" || key === "kd" || key === "op") s[key] = v;
    else if (key.startsWith("impl.")) s.impl[key.slice(5)] = v;
    else if (key.startsWith("amp.")) s.amplitudes[+key.slice(4)] = v;
    else if (key.startsWith("param.")) s.params[key.slice(6)] = v;
  }
  return s;
}

/* ---------------------------------------------------------------- requests */
async function post(path, body) {
  const r = await fetch(path, {method: "POST", headers: {"Content-Type": "application/json"},
                               body: JSON.stringify(body)});
  let data;
  try { data = await r.json(); } catch (e) { data = {error: `HTTP ${r.status}`}; }
  return {ok: r.ok, status: r.status, data};
}

function request(kind, state, meta = {}) {
  if (S.inflight[kind]) { S.pending[kind] = {state, meta}; return; }
  S.inflight[kind] = true;
  post(`/api/${kind}`, state).then((res) => {
    if (res.ok) {
      if (kind === "step") accept(state, meta);
      HANDLERS[kind](res.data, meta);
      if (meta.then) meta.then();
    } else {
      if (kind === "step") S.want = null;  // the rejected value goes; the last good stays
      showError(res.data, meta);
    }
  }).catch((e) => setStatus(`request failed: ${e}`, true)).finally(() => {
    S.inflight[kind] = false;
    const next = S.pending[kind];
    if (next) { delete S.pending[kind]; request(kind, next.state, next.meta); }
  });
}

function accept(state, meta) {
  S.good = state;
  for (const key of meta.keys || []) clearError(key);
  syncInputs(meta.keys || []);
  if (S.land) S.charts.land.redraw();  // the current-gains marker
}

function showError(data, meta) {
  let key = data.field;
  if (!(key && $(`msg-${key}`))) key = (meta.keys && meta.keys[0]) || null;
  const text = data.error || "request failed";
  if (key && $(`msg-${key}`)) {
    $(`msg-${key}`).textContent = text;
    const input = document.querySelector(`[data-field="${key}"]`);
    if (input) input.classList.add("invalid");
    const f = S.fields[key];  // a slider goes back to the last good value
    if (f) $(`slider-${key}`).value = toSlider(f, Number(stateValue(S.good, key)));
  } else {
    setStatus(text, true);
  }
  document.body.dataset.errors = String(+(document.body.dataset.errors || 0) + 1);
}

function clearError(key) {
  const m = $(`msg-${key}`);
  if (m) m.textContent = "";
  const input = document.querySelector(`[data-field="${key}"]`);
  if (input) input.classList.remove("invalid");
}

function setStatus(text, bad = false) {
  const el = $("status");
  el.textContent = text;
  el.style.color = bad ? "#ffb4b4" : "";
}

/* A change of one or more fields: the step responses first; once they are drawn (and
 * so the state accepted), the slower views, so they never delay the step responses.
 * The linear views wait until the changes pause for LINEAR_AFTER_MS: while a slider is
 * dragged they would compete with the next step responses for the server's CPU. */
const LINEAR_AFTER_MS = 100;
function change(updates, meta = {}) {
  const state = withValues(S.want || S.good, updates);
  S.want = state;
  const keys = Object.keys(updates);
  for (const key of keys) clearError(key);  // judged anew by this request
  const landscape = meta.all || keys.some((k) => k.startsWith("amp.") || k.startsWith("param."));
  clearTimeout(S.linearTimer);
  const then = () => {
    clearTimeout(S.linearTimer);
    S.linearTimer = setTimeout(() => request("linear", S.good, {keys}), LINEAR_AFTER_MS);
    if (landscape) request("landscape", state, {keys});
  };
  request("step", state, {...meta, keys, then});
}

/* ---------------------------------------------------------------- fields */
const SLIDER_STEPS = 1000;
function toSlider(f, v) {
  if (f.choices.length) {  // the index of the nearest choice
    let best = 0;
    f.choices.forEach((c, k) => { if (Math.abs(c - v) < Math.abs(f.choices[best] - v)) best = k; });
    return best;
  }
  v = Math.min(Math.max(v, f.slider_lo), f.slider_hi);
  const x = f.scale === "log" ? Math.log(v / f.slider_lo) / Math.log(f.slider_hi / f.slider_lo)
    : (v - f.slider_lo) / (f.slider_hi - f.slider_lo);
  return Math.round(SLIDER_STEPS * x);
}
function fromSlider(f, pos) {
  if (f.choices.length) return f.choices[pos];
  const x = pos / SLIDER_STEPS;
  return f.scale === "log" ? f.slider_lo * Math.pow(f.slider_hi / f.slider_lo, x)
    : f.slider_lo + x * (f.slider_hi - f.slider_lo);
}

function buildField(f, parent) {
  const row = document.createElement("div");
  row.className = "field";
  row.title = f.help;
  row.innerHTML = `<label for="in-${f.key}">${f.label}</label>
    <input type="range" id="slider-${f.key}" min="0"
           max="${f.choices.length ? f.choices.length - 1 : SLIDER_STEPS}" step="1"
           aria-label="${f.label} slider">
    <input type="text" id="in-${f.key}" data-field="${f.key}" inputmode="decimal"
           aria-label="${f.label}">
    <span></span><span class="unit">${f.unit === "1" ? "" : f.unit}</span>`;
  parent.appendChild(row);
  const msg = document.createElement("div");
  msg.className = "msg";
  msg.id = `msg-${f.key}`;
  parent.appendChild(msg);
  const slider = row.querySelector("input[type=range]");
  const text = row.querySelector("input[type=text]");
  slider.addEventListener("input", () => {
    const t0 = performance.now();
    const v = fmt(fromSlider(f, +slider.value));
    text.value = v;
    change({[f.key]: v}, {t0});
  });
  const commit = () => {
    const t0 = performance.now();
    if (String(stateValue(S.good, f.key)) === text.value.trim()) return;
    change({[f.key]: text.value}, {t0});
  };
  text.addEventListener("change", commit);
  text.addEventListener("keydown", (e) => { if (e.key === "Enter") commit(); });
}

/* Fields show the last good state, except one still holding a rejected entry and one
 * being typed into (unless it was just accepted). */
function syncInputs(accepted = []) {
  for (const f of Object.values(S.fields)) {
    const v = Number(stateValue(S.good, f.key));
    const text = $(`in-${f.key}`);
    const typing = document.activeElement === text && !accepted.includes(f.key);
    if (!text.classList.contains("invalid") && !typing) text.value = fmt(v, 10);
    $(`slider-${f.key}`).value = toSlider(f, v);
  }
  $("op").value = S.good.op;
}

/* ---------------------------------------------------------------- charts */
function width(el) { return Math.max(260, el.clientWidth - 4); }

function lineChart(el, title, xLabel, yLabel, series, {logx = false, height = 220, xRange} = {}) {
  const opts = {
    title, width: width(el), height,
    scales: {x: {time: false, distr: logx ? 3 : 1, ...(xRange ? {range: xRange} : {})}},
    axes: [{label: xLabel}, {label: yLabel, size: 56}],
    series: [{label: xLabel}, ...series],
    legend: {live: false},
    cursor: {drag: {x: false, y: false}},
    hooks: {draw: []},
  };
  const data = [[0, 1], ...series.map(() => [null, null])];
  return new uPlot(opts, data, el);
}

function buildCharts(cfg) {
  const box = $("step-charts");
  const pos = cfg.family.position;
  cfg.scenarios.forEach((sc, i) => {
    const el = document.createElement("div");
    el.className = "chart";
    el.id = `step-chart-${i}`;
    box.appendChild(el);
    S.charts[`step${i}`] = lineChart(el, `${sc.name}: ${pos.description}`, "t [s]",
                                     `${pos.name} [${pos.unit}]`, [
      {label: "exact", stroke: COLORS[i], width: 2},
      {label: "zero-overshoot bound", stroke: "#000", dash: [6, 4], width: 1},
      {label: "time-optimal", stroke: "#2ca02c", width: 1.5},
    ], {xRange: [0, sc.t_final]});
  });
  const uSeries = [];
  cfg.scenarios.forEach((sc, i) => {
    uSeries.push({label: `u ${sc.name}`, stroke: COLORS[i], width: 1.6});
    uSeries.push({label: `time-optimal ${sc.name}`, stroke: COLORS[i], dash: [3, 3], width: 1});
  });
  const tmax = Math.max(...cfg.scenarios.map((s) => s.t_final));
  S.charts.u = lineChart($("u-chart"), "amplifier output u(t) (after saturation)", "t [s]", "u [V]",
                         uSeries, {xRange: [0, tmax], height: 200});
  const states = cfg.family.states;  // the family's states shown beside the position
  if (states.length) {
    const el = document.createElement("div");
    el.className = "chart";
    el.id = "states-chart";
    $("u-chart").after(el);
    const series = [];
    cfg.scenarios.forEach((sc, i) => states.forEach((q, k) => series.push(
      {label: `${q.name} ${sc.name}`, stroke: COLORS[i], width: 1.4, dash: k ? [5, 3] : undefined})));
    const units = [...new Set(states.map((q) => q.unit))].join(", ");
    S.charts.states = lineChart(el, states.map((q) => `${q.name}: ${q.description}`).join("; "),
                                "t [s]", `${states.map((q) => q.name).join(", ")} [${units}]`,
                                series, {xRange: [0, tmax], height: 200});
  }
  S.charts.mag = lineChart($("bode-mag"), "|L(jω)|", "ω [rad/s]", "[dB]",
                           [{label: "|L|", stroke: "#1f77b4", width: 1.6}], {logx: true, height: 200});
  S.charts.phase = lineChart($("bode-phase"), "arg L(jω)", "ω [rad/s]", "[deg]",
                             [{label: "arg L", stroke: "#1f77b4", width: 1.6}], {logx: true, height: 200});
  S.charts.mag.hooks.draw = S.charts.mag.hooks.draw || [];
  S.charts.locus = canvasChart($("locus-chart"), "Re [1/s]", "Im [rad/s]", false, drawLocus, S.lims.locus);
  S.charts.land = canvasChart($("land-chart"), "Kp", "Kd", true, drawLandscapeCells, S.lims.land);
  S.charts.land.over.addEventListener("click", (e) => {
    const u = S.charts.land;
    const kp = u.posToVal(e.offsetX, "x"), kd = u.posToVal(e.offsetY, "y");
    if (!(kp > 0 && kd > 0)) return;
    change({kp: fmt(kp), kd: fmt(kd)}, {t0: performance.now(), click: true});
  });
  window.addEventListener("resize", () => {
    for (const [k, u] of Object.entries(S.charts)) {
      u.setSize({width: width(u.root.parentElement), height: u.height});
    }
  });
}

/* A uPlot frame (axes, grid) whose contents are drawn by `draw(u, ctx)`. */
function canvasChart(el, xLabel, yLabel, log, draw, lims) {
  const opts = {
    width: width(el), height: 300,
    scales: {x: {time: false, distr: log ? 3 : 1, auto: false, range: () => lims.x},
             y: {distr: log ? 3 : 1, auto: false, range: () => lims.y}},
    axes: [{label: xLabel}, {label: yLabel, size: 56}],
    series: [{}, {label: "", stroke: "transparent", points: {show: false}}],
    legend: {show: false},
    cursor: {drag: {x: false, y: false}, points: {show: false}},
    hooks: {draw: [(u) => {
      const ctx = u.ctx;
      ctx.save();
      ctx.beginPath();
      ctx.rect(u.bbox.left, u.bbox.top, u.bbox.width, u.bbox.height);
      ctx.clip();
      draw(u, ctx);
      ctx.restore();
    }]},
  };
  return new uPlot(opts, [[1, 10], [null, null]], el);
}

const px = (u, v, axis) => u.valToPos(v, axis, true);

function marker(ctx, x, y, shape, size, fill, stroke = "#000") {
  const d = size * devicePixelRatio;
  ctx.beginPath();
  if (shape === "x") {
    ctx.moveTo(x - d, y - d); ctx.lineTo(x + d, y + d); ctx.moveTo(x + d, y - d); ctx.lineTo(x - d, y + d);
    ctx.strokeStyle = stroke; ctx.lineWidth = 1.5 * devicePixelRatio; ctx.stroke(); return;
  }
  if (shape === "star") {
    for (let k = 0; k < 10; k++) {
      const r = k % 2 ? d * 0.45 : d, a = -Math.PI / 2 + k * Math.PI / 5;
      ctx.lineTo(x + r * Math.cos(a), y + r * Math.sin(a));
    }
    ctx.closePath();
  } else if (shape === "diamond") {
    ctx.moveTo(x, y - d); ctx.lineTo(x + d, y); ctx.lineTo(x, y + d); ctx.lineTo(x - d, y); ctx.closePath();
  } else if (shape === "square") {
    ctx.rect(x - d * 0.7, y - d * 0.7, 1.4 * d, 1.4 * d);
  } else if (shape === "triangle") {
    ctx.moveTo(x, y - d); ctx.lineTo(x + d, y + d * 0.8); ctx.lineTo(x - d, y + d * 0.8); ctx.closePath();
  } else {
    ctx.arc(x, y, d * 0.7, 0, 2 * Math.PI);
  }
  if (fill) { ctx.fillStyle = fill; ctx.fill(); }
  ctx.strokeStyle = stroke; ctx.lineWidth = 1.2 * devicePixelRatio; ctx.stroke();
}

/* ---------------------------------------------------------------- step view */
/* base64 little-endian float32 (views.packed) -> Float32Array */
function unpack(text) {
  const bin = atob(text), bytes = new Uint8Array(bin.length);
  for (let k = 0; k < bin.length; k++) bytes[k] = bin.charCodeAt(k);
  return new Float32Array(bytes.buffer);
}

function drawStep(data, meta) {
  const body = document.querySelector("#metrics tbody");
  body.innerHTML = "";
  let pendingLimit = false;
  const longest = data.scenarios.reduce((a, b) => (b.n > a.n ? b : a));
  const nMax = longest.n;
  const pad = (a) => {  // a shorter scenario's series on the longest grid (same dt)
    if (a.length === nMax) return a;
    const out = new Array(nMax).fill(null);
    for (let k = 0; k < a.length; k++) out[k] = a[k];
    return out;
  };
  const uData = [unpack(longest.t)];
  const stateData = [unpack(longest.t)];
  const pos = S.cfg.family.position;
  data.scenarios.forEach((sc, i) => {
    const n = sc.n;
    const lim = sc.limit || {status: "off"};
    if (lim.status === "pending") pendingLimit = true;
    const nulls = new Array(n).fill(null);
    const limTheta = lim.status === "ready" ? unpack(lim[pos.name]) : nulls;
    S.charts[`step${i}`].setData([unpack(sc.t), unpack(sc[pos.name]),
                                  new Float32Array(n).fill(sc.bound), limTheta]);
    uData.push(pad(unpack(sc.u)), pad(lim.status === "ready" ? unpack(lim.u) : nulls));
    for (const q of S.cfg.family.states) stateData.push(pad(unpack(sc.states[q.name])));
    const m = sc.metrics, tol = S.cfg.tolerances;
    const limText = lim.status === "ready" ? ms(lim.rise_time_s)
      : lim.status === "pending" ? "computing…" : lim.status === "failed" ? "failed" : "–";
    const row = document.createElement("tr");
    row.id = `metrics-${i}`;
    const cells = [
      ["name", sc.name, null],
      ["amp", `${fmt(pos.factor * sc.amplitude)} ${pos.unit}`, sc.amplitude],
      ["rise", m.rose ? ms(m.rise_time_s) : "no rise", m.rise_time_s],
      ["overshoot", pct(m.overshoot_pct), m.overshoot_pct, m.overshoot_pct > tol.overshoot_pct],
      ["final_error", pct(m.final_error_pct), m.final_error_pct,
       Math.abs(m.final_error_pct) > tol.final_error_pct],
      ["settling", m.settled ? ms(m.settling_time_s) : "not settled", m.settling_time_s],
      ["limit", limText, lim.rise_time_s ?? null],
      ["ratio", sc.ratio_to_limit ? fmt(sc.ratio_to_limit) : "–", sc.ratio_to_limit ?? null],
    ];
    for (const [key, text, value, bad] of cells) {
      const td = document.createElement("td");
      td.id = `m-${i}-${key}`;
      td.textContent = text;
      if (value !== null && value !== undefined) td.dataset.value = String(value);
      if (bad) td.className = "bad";
      if (key === "limit" && lim.status === "failed") td.title = lim.message || "";
      row.appendChild(td);
    }
    body.appendChild(row);
  });
  S.charts.u.setData(uData);
  if (S.charts.states) S.charts.states.setData(stateData);
  const st = data.state;
  const table = $("metrics");
  table.dataset.kp = String(st.kp);
  table.dataset.kd = String(st.kd);
  setStatus(`Kp ${fmt(st.kp)}, Kd ${fmt(st.kd)}, ${data.implementation}: exact simulation `
            + `${data.simulate_ms.toFixed(1)} ms`
            + (S.latencies.length ? `, last redraw ${S.latencies[S.latencies.length - 1].toFixed(0)} ms` : ""));
  requestAnimationFrame(() => {
    S.drawn += 1;
    if (meta.t0 !== undefined) S.latencies.push(performance.now() - meta.t0);
    document.body.dataset.drawn = String(S.drawn);
  });
  if (pendingLimit && S.limitPolls < 120) {
    S.limitPolls += 1;
    setTimeout(() => request("step", S.good, {poll: true}), 1000);
  }
}

/* ---------------------------------------------------------------- linear views */
function drawLinear(data) {
  S.linear = data;
  const m = data.margins;
  $("margins").textContent = data.loop_open ? "loop open at this point: no small-signal path"
    : `GM ${fmt(m.gain_margin_db, 3)} dB @ ${fmt(m.phase_crossover_rad_s, 3)} rad/s, `
      + `PM ${fmt(m.phase_margin_deg, 3)}° @ ${fmt(m.gain_crossover_rad_s, 3)} rad/s, `
      + (m.stable ? "stable" : "UNSTABLE");
  $("margins").dataset.pm = String(m.phase_margin_deg);
  $("margins").dataset.gm = String(m.gain_margin_db);
  $("op-note").textContent = `${data.regime}` + (data.notes.length ? `; ${data.notes.join("; ")}` : "");
  $("locus-note").textContent = `Kd = ${fmt(data.locus.kd)}` + (data.view.far.length
    ? `; off scale: poles at ${data.view.far.join(", ")} rad/s` : "");
  setLims(S.charts.locus, S.lims.locus, data.view.x, data.view.y);
  const b = data.bode;
  if (b) {
    S.charts.mag.setData([b.w, b.mag_db]);
    S.charts.phase.setData([b.w, b.phase_deg]);
  } else {
    S.charts.mag.setData([[1, 10], [null, null]]);
    S.charts.phase.setData([[1, 10], [null, null]]);
  }
}

function drawLocus(u, ctx) {
  const d = S.linear;
  if (!d) return;
  ctx.lineWidth = 1.4 * devicePixelRatio;
  ctx.strokeStyle = "#1f77b4";
  for (const [re, im] of d.locus.branches) {
    ctx.beginPath();
    let started = false;
    for (let k = 0; k < re.length; k++) {
      if (re[k] === null || im[k] === null) { started = false; continue; }
      const x = px(u, re[k], "x"), y = px(u, im[k], "y");
      if (started) ctx.lineTo(x, y); else { ctx.moveTo(x, y); started = true; }
    }
    ctx.stroke();
  }
  const [pr, pi] = d.locus.open_loop_poles;
  pr.forEach((r, k) => marker(ctx, px(u, r, "x"), px(u, pi[k], "y"), "x", 5, null));
  const [zr, zi] = d.locus.zeros;
  zr.forEach((r, k) => marker(ctx, px(u, r, "x"), px(u, zi[k], "y"), "circle", 5, null));
  const [cr, ci] = d.poles;
  cr.forEach((r, k) => marker(ctx, px(u, r, "x"), px(u, ci[k], "y"), "square", 5, "#ff7f0e"));
  ctx.strokeStyle = "#999";
  ctx.lineWidth = devicePixelRatio;
  ctx.beginPath();
  ctx.moveTo(px(u, 0, "x"), u.bbox.top);
  ctx.lineTo(px(u, 0, "x"), u.bbox.top + u.bbox.height);
  ctx.stroke();
}

function marginHooks() {
  const vline = (u, w, label, color) => {
    if (!S.linear || !S.linear.bode || w === null || w === undefined) return;
    const ctx = u.ctx, x = px(u, w, "x");
    ctx.save();
    ctx.strokeStyle = color; ctx.setLineDash([4, 3]); ctx.lineWidth = devicePixelRatio;
    ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke();
    ctx.fillStyle = color; ctx.font = `${11 * devicePixelRatio}px sans-serif`;
    ctx.fillText(label, x + 4 * devicePixelRatio, u.bbox.top + 14 * devicePixelRatio);
    ctx.restore();
  };
  const hline = (u, y, color) => {
    const ctx = u.ctx, yy = px(u, y, "y");
    if (!(yy >= u.bbox.top && yy <= u.bbox.top + u.bbox.height)) return;
    ctx.save(); ctx.strokeStyle = color; ctx.lineWidth = devicePixelRatio;
    ctx.beginPath(); ctx.moveTo(u.bbox.left, yy); ctx.lineTo(u.bbox.left + u.bbox.width, yy); ctx.stroke();
    ctx.restore();
  };
  S.charts.mag.hooks.draw.push((u) => {
    hline(u, 0, "#888");
    const m = S.linear && S.linear.margins;
    if (m) vline(u, m.phase_crossover_rad_s, `GM ${fmt(m.gain_margin_db, 3)} dB`, "#d62728");
  });
  S.charts.phase.hooks.draw.push((u) => {
    hline(u, -180, "#888");
    const m = S.linear && S.linear.margins;
    if (m) vline(u, m.gain_crossover_rad_s, `PM ${fmt(m.phase_margin_deg, 3)}°`, "#d62728");
  });
}

/* ---------------------------------------------------------------- landscape */
function viridis(x) {
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const t = Math.min(Math.max(x, 0), 1) * (stops.length - 1), k = Math.min(Math.floor(t), stops.length - 2);
  const f = t - k, a = stops[k], b = stops[k + 1];
  return `rgb(${a.map((v, i) => Math.round(v + f * (b[i] - v))).join(",")})`;
}
const edges = (g) => g.map((v, i) => i === 0 ? v / Math.sqrt(g[1] / g[0])
  : Math.sqrt(g[i - 1] * v)).concat([g[g.length - 1] * Math.sqrt(g[g.length - 1] / g[g.length - 2])]);

function drawLandscape(data) {
  if (data) S.land = data;
  const d = S.land;
  if (!d || d.status !== "ready") return;
  const ex = edges(d.kp), ey = edges(d.kd);
  setLims(S.charts.land, S.lims.land, [ex[0], ex[ex.length - 1]], [ey[0], ey[ey.length - 1]]);
}

function setLims(u, lims, x, y) {
  lims.x = x;
  lims.y = y;
  u.setScale("x", {min: x[0], max: x[1]});
  u.setScale("y", {min: y[0], max: y[1]});
  u.redraw();
}

function landscapeLegend(lo, hi) {
  const mk = S.cfg.markers;  // only the markers there are
  const marks = [["circle", "#fff", "current gains"],
                 ...(mk.nlp ? [["star", "#e53935", "NLP optimum"]] : []),
                 ...(mk.deployable ? [["diamond", "#d81b60", "deployable design"]] : []),
                 ["triangle", "#ff9800", "tuned here"]];
  $("land-legend").innerHTML =
    `<span><i style="background:linear-gradient(90deg,${viridis(0)},${viridis(0.5)},${viridis(1)})"></i>`
    + `${fmt(1e3 * lo)} … ${fmt(1e3 * hi)} ms</span><span><i style="background:#d9d9d9"></i>overshoot `
    + `&gt; ${S.cfg.tolerances.overshoot_pct} % or no rise</span>`
    + marks.map(([, c, t]) => `<span><i style="background:${c};border:1px solid #000"></i>${t}</span>`).join("")
    + `<span>click to move the gains there</span>`;
}

function drawLandscapeCells(u, ctx) {
  const d = S.land;
  if (!d || d.status !== "ready") return;
  const ex = edges(d.kp), ey = edges(d.kd);
  const vals = d.rise_ok_s.flat().filter((v) => v !== null);
  const lo = Math.min(...vals), hi = Math.max(...vals);
  for (let i = 0; i < d.kd.length; i++) {
    for (let j = 0; j < d.kp.length; j++) {
      const v = d.rise_ok_s[i][j];
      const x0 = px(u, ex[j], "x"), x1 = px(u, ex[j + 1], "x");
      const y0 = px(u, ey[i], "y"), y1 = px(u, ey[i + 1], "y");
      ctx.fillStyle = v === null ? "#d9d9d9" : viridis(hi > lo ? Math.log(v / lo) / Math.log(hi / lo) : 0);
      ctx.fillRect(Math.min(x0, x1), Math.min(y0, y1), Math.abs(x1 - x0) + 1, Math.abs(y1 - y0) + 1);
    }
  }
  if (!$("land-legend").dataset.done && vals.length) { landscapeLegend(lo, hi); $("land-legend").dataset.done = 1; }
  const mk = S.cfg.markers;
  // Kd = 0 (P-control) sits on the lower edge of the log axis
  const at = (p, shape, fill) => p && marker(ctx, px(u, p.kp, "x"),
                                             px(u, Math.max(p.kd, S.lims.land.y[0]), "y"), shape, 7, fill);
  at(mk.nlp, "star", "#e53935");
  at(mk.deployable, "diamond", "#d81b60");
  at(S.tunedHere, "triangle", "#ff9800");
  if (S.good) at({kp: +S.good.kp, kd: +S.good.kd}, "circle", "#fff");
}

function landscapeHandler(data) {
  $("land-status").textContent = data.status === "ready" ? `(${data.source})` : "(computing…)";
  $("land-chart").dataset.status = data.status;
  if (data.status === "ready") drawLandscape(data);
  else setTimeout(() => request("landscape", S.good, {poll: true}), 1500);
}

const HANDLERS = {step: drawStep, linear: drawLinear, landscape: landscapeHandler};

/* ---------------------------------------------------------------- tune, save */
async function tune() {
  clearError("tune");
  const res = await post("/api/tune", S.good);
  if (!res.ok) { $("msg-tune").textContent = res.data.error; return; }
  $("tune").disabled = true;
  const id = res.data.id;
  const poll = async () => {
    const r = await fetch(`/api/tune/${id}`);
    const job = await r.json();
    $("tune-log").textContent = job.lines.join("\n");
    $("tune-log").scrollTop = 1e9;
    $("tune").dataset.status = job.status;
    if (job.status === "running") { setTimeout(poll, 400); return; }
    $("tune").disabled = false;
    const out = $("msg-tune");
    out.textContent = job.message;
    out.className = job.status === "done" && job.result.certified ? "msg ok" : "msg";
    if (job.status === "done") {
      S.tunedHere = {kp: job.result.kp, kd: job.result.kd};
      change({kp: fmt(job.result.kp, 6), kd: fmt(job.result.kd, 6)}, {t0: performance.now()});
    }
  };
  poll();
}

async function save() {
  clearError("folder");
  $("save-note").textContent = "saving…";
  $("save").disabled = true;
  const res = await post("/api/save", {state: S.good, folder: $("folder").value});
  $("save").disabled = false;
  if (res.ok) {
    $("save-note").textContent = `wrote ${res.data.folder}: ${res.data.files.join(", ")}`;
    $("save-note").dataset.folder = res.data.folder;
  } else {
    $("save-note").textContent = "";
    showError(res.data, {keys: ["folder"]});
  }
}

/* ---------------------------------------------------------------- start */
async function start() {
  const cfg = await (await fetch("/api/config")).json();
  S.cfg = cfg;
  $("study-name").textContent = `study ${cfg.study.name} (${cfg.study.source})`
    + (cfg.quick ? " — quick mode" : "");
  $("study-name").title = cfg.family.title;
  $("save-root").textContent = `relative to ${cfg.save_root}`;
  $("folder").title = `a folder relative to the save root ${cfg.save_root} (no absolute paths)`;
  for (const f of cfg.fields) {
    S.fields[f.key] = f;
    const parent = f.key.startsWith("amp.") ? "fields-steps" : f.key.startsWith("param.")
      ? "fields-params" : f.key.startsWith("impl.") ? "fields-impl" : "fields-gains";
    buildField(f, $(parent));
  }
  const sel = $("op");
  for (const op of cfg.operating_points) {
    const o = document.createElement("option");
    o.value = op.name; o.textContent = op.name; o.title = op.description;
    sel.appendChild(o);
  }
  const init = cfg.state;
  // the steps as their fields show them (the position's display unit; the state is SI)
  const amps = cfg.fields.filter((f) => f.key.startsWith("amp.")).map((f) => String(f.value));
  S.good = {kp: String(init.kp), kd: String(init.kd), amplitudes: amps,
            params: Object.fromEntries(cfg.fields.filter((f) => f.key.startsWith("param."))
              .map((f) => [f.key.slice(6), String(f.value)])), op: init.op,
            impl: {ts: String(init.impl.ts), delay: String(init.impl.delay)}};
  syncInputs();
  buildCharts(cfg);
  marginHooks();
  sel.addEventListener("change", () => change({op: sel.value}));
  $("reset-params").addEventListener("click", () => change(Object.fromEntries(
    cfg.fields.filter((f) => f.key.startsWith("param.")).map((f) => [f.key, String(f.value)]))));
  $("tune").addEventListener("click", tune);
  $("save").addEventListener("click", save);
  change({}, {all: true});
  document.body.dataset.ready = "1";
}

window.ehoptDesign = {
  S,
  latencies: () => S.latencies.slice(),
  drawn: () => S.drawn,
  /* client coordinates of a (Kp, Kd) point of the landscape, for tests */
  landscapePoint(kp, kd) {
    const u = S.charts.land, r = u.over.getBoundingClientRect();
    return {x: r.left + u.valToPos(kp, "x"), y: r.top + u.valToPos(kd, "y")};
  },
};
start();
