// voltsense live dashboard: one EventSource on /api/stream; every "update" message carries
// the state document (GET /api/state) and the chart points that are new. Read-only: this
// page sends nothing but GET requests.
"use strict";
(function () {
  const WINDOW_S = 3600;
  const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
    "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
  const volt = new Map();    // t [s] -> {bus: vm_pu}
  const cyc = new Map();     // t [s] -> {vEff, plants: {name: [p_kw, p_mpp_kw, q_kvar]}}
  let buses = [];
  let plants = [];
  let limits = null;
  let vChart = null;
  let vKey = "";
  const plantCharts = new Map();
  const debug = { updates: 0, resets: 0, state: null };
  window.voltsenseDashboard = debug;

  const $ = (id) => document.getElementById(id);
  const fmt = (v, digits) => (v === null || v === undefined) ? "—" :
    (typeof v === "number" ? v.toFixed(digits) : String(v));
  const int = (v) => (v === null || v === undefined) ? "—" : String(v);
  const sci = (v) => (v === null || v === undefined) ? "—" : v.toExponential(2);
  const utc = (iso) => iso ? iso.replace("T", " ").replace(/\.\d+Z$/, "") : "—";

  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function width(node) { return Math.max(300, node.clientWidth || 600); }
  const tzDate = (ts) => uPlot.tzDate(new Date(ts * 1e3), "Etc/UTC");

  // -- merging the streamed points ---------------------------------------------------------
  function merge(history, reset) {
    if (reset) { volt.clear(); cyc.clear(); }
    const v = history.voltages;
    for (const b of v.buses) if (!buses.includes(b)) buses.push(b);
    buses.sort();
    v.t.forEach((t, i) => {
      const row = volt.get(t) || {};
      for (const b of v.buses) {
        const x = v.vm_pu[b][i];
        if (x !== null) row[b] = x;
      }
      volt.set(t, row);
    });
    const c = history.cycles;
    for (const name of Object.keys(c.plants)) if (!plants.includes(name)) plants.push(name);
    c.t.forEach((t, i) => {
      const p = {};
      for (const [name, s] of Object.entries(c.plants)) p[name] = [s.p_kw[i], s.p_mpp_kw[i], s.q_kvar[i]];
      cyc.set(t, { vEff: c.v_max_effective_pu[i], plants: p });
    });
    trim(volt);
    trim(cyc);
  }

  function trim(map) {
    let newest = -Infinity;
    for (const t of map.keys()) if (t > newest) newest = t;
    for (const t of [...map.keys()]) if (t < newest - WINDOW_S) map.delete(t);
  }

  // The y range: the measured voltages and the upper limit; the lower limit only when the
  // voltages come near it (else it would squash the curves into a thin band).
  function yRange(u) {
    let lo = Infinity, hi = -Infinity;
    for (let i = 1; i <= buses.length; i++) {
      for (const v of u.data[i]) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    }
    if (!isFinite(lo)) return [0.95, 1.05];
    if (limits) {
      hi = Math.max(hi, limits.v_max_pu);
      if (lo - limits.v_min_pu < 0.01) lo = Math.min(lo, limits.v_min_pu);
    }
    const pad = Math.max((hi - lo) * 0.08, 0.001);
    return [lo - pad, hi + pad];
  }

  // -- voltage chart ---------------------------------------------------------------------
  function voltageChart() {
    const ts = [...volt.keys()].sort((a, b) => a - b);
    const cts = [...cyc.keys()].sort((a, b) => a - b);
    const series = buses.map((b) => ts.map((t) => {
      const x = volt.get(t)[b];
      return x === undefined ? null : x;
    }));
    const vmax = ts.map(() => (limits ? limits.v_max_pu : null));
    const vmin = ts.map(() => (limits ? limits.v_min_pu : null));
    let k = -1;
    const veff = ts.map((t) => {   // the tightened limit in force: the last cycle's
      while (k + 1 < cts.length && cts[k + 1] <= t) k += 1;
      return k >= 0 ? cyc.get(cts[k]).vEff : null;
    });
    const data = [ts, ...series, vmax, vmin, veff];
    const key = buses.join(",");
    const box = $("chart-voltage");
    if (!vChart || key !== vKey) {
      if (vChart) vChart.destroy();
      vKey = key;
      const opts = {
        width: width(box), height: 320, tzDate,
        scales: { x: { time: true }, y: { range: yRange } },
        cursor: { points: { show: false } },
        axes: [{}, { label: "|v| [pu]", size: 60, values: (u, vals) => vals.map((v) => v.toFixed(3)) }],
        series: [
          { label: "UTC" },
          ...buses.map((b, i) => ({ label: b, stroke: COLORS[i % COLORS.length], width: 1.5,
            points: { show: false }, value: (u, v) => fmt(v, 4) })),
          { label: "v max", stroke: "#c0262d", width: 2, points: { show: false }, value: (u, v) => fmt(v, 3) },
          { label: "v min", stroke: "#c0262d", width: 2, points: { show: false }, value: (u, v) => fmt(v, 3) },
          { label: "v max − margin", stroke: "#c0262d", width: 1, dash: [6, 4], points: { show: false },
            value: (u, v) => fmt(v, 4) },
        ],
      };
      vChart = new uPlot(opts, data, box);
    } else {
      vChart.setData(data);
    }
    box.dataset.points = String(ts.length);
  }

  // -- plant charts ----------------------------------------------------------------------
  function plantChartsDraw() {
    const cts = [...cyc.keys()].sort((a, b) => a - b);
    const holder = $("plant-charts");
    for (const name of plants) {
      const col = (j) => cts.map((t) => {
        const p = cyc.get(t).plants[name];
        return p ? p[j] : null;
      });
      const data = [cts, col(0), col(1), col(2)];
      let entry = plantCharts.get(name);
      if (!entry) {
        const box = el("div", { class: "chart", id: `chart-plant-${name}` });
        const fig = el("figure", { class: "plant" });
        fig.append(el("figcaption", {}, `${name}: P cap and MPP [kW], Q [kvar]`), box);
        holder.appendChild(fig);
        const opts = {
          width: width(box), height: 200, tzDate,
          axes: [{}, { label: "kW, kvar", size: 55 }],
          series: [
            { label: "UTC" },
            { label: "P cap", stroke: "#1f5fa8", width: 2, paths: uPlot.paths.stepped({ align: 1 }),
              value: (u, v) => (v === null ? "no cap" : fmt(v, 2)) },
            { label: "MPP", stroke: "#ff7f0e", width: 1.5, dash: [5, 3], value: (u, v) => fmt(v, 2) },
            { label: "Q", stroke: "#2ca02c", width: 1.5, paths: uPlot.paths.stepped({ align: 1 }),
              value: (u, v) => fmt(v, 2) },
          ],
        };
        entry = { chart: new uPlot(opts, data, box), box };
        plantCharts.set(name, entry);
      } else {
        entry.chart.setData(data);
      }
      entry.box.dataset.points = String(cts.length);
    }
  }

  // -- state -------------------------------------------------------------------------------
  function render(state) {
    debug.state = state;
    limits = state.limits;
    const level = state.status.level;
    $("level").textContent = level.replace("_", " ");
    $("level").dataset.level = level;
    $("meta").textContent = [state.scenario, state.controller].filter(Boolean).join(" · ");
    $("log-path").textContent = state.log;

    const banners = $("banners");
    banners.replaceChildren(...state.status.banners.map((b) =>
      el("div", { class: "banner", "data-kind": b.kind, id: `banner-${b.kind}`, role: "alert" }, b.message)));

    const c = state.cycle || {};
    $("cycle-cycle").textContent = int(c.cycle);
    $("cycle-timestamp").textContent = utc(c.timestamp);
    $("cycle-status").textContent = c.status ? (c.fallback ? `fallback (${c.reason})` : c.status) : "—";
    $("cycle-duration_ms").textContent = c.duration_ms == null ? "—" : `${fmt(c.duration_ms, 1)} ms`;
    $("cycle-solve_ms").textContent = c.solve_ms == null ? "—" : `${fmt(c.solve_ms, 1)} ms`;
    $("cycle-age_s").textContent = c.age_s == null ? "—" : `${fmt(c.age_s, 0)} s`;

    const k = state.counters || {};
    $("counters-source").textContent = k.source === "run" ? "(live, this run)" : "(from the log)";
    for (const name of ["frames_received", "frames_rejected", "cycles", "fallbacks",
      "triggered_cycles", "setpoints_sent", "setpoints_acked"]) {
      const node = $(`counter-${name}`);
      node.textContent = int(k[name]);
      node.dataset.value = k[name] == null ? "" : String(k[name]);
    }
    const reasons = Object.entries(k.fallback_reasons || {});
    $("counter-fallback_reasons").textContent = reasons.length ?
      reasons.map(([r, n]) => `${r}: ${n}`).join(", ") : "none";

    $("pmus").tBodies[0].replaceChildren(...state.pmus.map((p) => {
      const tr = el("tr", { "data-bus": p.bus });
      tr.append(el("td", {}, p.bus), el("td", {}, utc(p.last)), el("td", {}, fmt(p.age_s, 1)),
        el("td", { class: p.silent ? "silent" : "" }, p.silent ? "SILENT" : "ok"));
      return tr;
    }));

    $("setpoints").tBodies[0].replaceChildren(...state.setpoints.map((s) => {
      const tr = el("tr", { "data-plant": s.plant });
      tr.append(el("td", {}, s.plant), el("td", {}, s.capped ? fmt(s.p_kw, 2) : "no cap"),
        el("td", {}, fmt(s.p_mpp_kw, 2)), el("td", {}, fmt(s.q_kvar, 2)),
        el("td", {}, s.source), el("td", {}, s.status || "pending"), el("td", {}, utc(s.valid_until)));
      return tr;
    }));

    coefficients(state.coefficients);

    const lim = state.limits;
    const margins = Object.entries(state.margins_upper_pu || {});
    $("limits-note").textContent = (lim ? `limits ${lim.v_min_pu}–${lim.v_max_pu} pu (${lim.source})` :
      "limits unknown") + (margins.length ? "; learned upper margin: " +
      margins.map(([b, m]) => `${b} ${m === null ? "—" : (m * 1e4).toFixed(1) + "e-4"}`).join(", ") + " pu" : "");

    $("events").replaceChildren(...state.events.map((e) =>
      el("li", { "data-severity": e.severity }, `${utc(e.timestamp)} ${e.severity} ${e.source}: ${e.message}`)));
  }

  function coefficients(coef) {
    const box = $("coefficients");
    if (!coef) { box.replaceChildren(el("p", { class: "note" }, "no estimates yet")); return; }
    $("coef-time").textContent = `at ${utc(coef.timestamp)} UTC; ${coef.units.p}, ${coef.units.q}`;
    const span = {};
    for (const r of coef.rows) {
      if (r.coef === null) continue;
      const s = Math.abs(r.coef) + (r.half_width || 0);
      span[r.kind] = Math.max(span[r.kind] || 0, s);
    }
    box.replaceChildren(...coef.rows.map((r) => {
      const row = el("div", { class: "coef", "data-name": r.name });
      const s = span[r.kind] || 1;
      const pos = (x) => `${(50 + 50 * x / s).toFixed(2)}%`;
      const bar = el("div", { class: "bar" });
      const zero = el("span", { class: "zero" });
      zero.style.left = "50%";
      bar.append(zero);
      if (r.coef !== null) {
        const iv = el("span", { class: "iv" });
        const hw = r.half_width || 0;
        iv.style.left = pos(r.coef - hw);
        iv.style.width = `${(100 * hw / s).toFixed(2)}%`;
        const pt = el("span", { class: "pt" });
        pt.style.left = pos(r.coef);
        bar.append(iv, pt);
      }
      row.append(el("span", {}, r.name), bar,
        el("span", {}, `${sci(r.coef)} ± ${sci(r.half_width)}`));
      return row;
    }));
  }

  // -- the stream ----------------------------------------------------------------------------
  function connect() {
    const conn = $("connection");
    const es = new EventSource("/api/stream");
    es.onopen = () => { conn.dataset.state = "open"; conn.textContent = "live"; };
    es.onerror = () => { conn.dataset.state = "closed"; conn.textContent = "reconnecting…"; };
    es.addEventListener("update", (ev) => {
      const msg = JSON.parse(ev.data);
      debug.updates += 1;
      if (msg.reset) debug.resets += 1;
      render(msg.state);
      merge(msg.history, msg.reset);
      voltageChart();
      plantChartsDraw();
    });
  }

  window.addEventListener("resize", () => {
    if (vChart) vChart.setSize({ width: width($("chart-voltage")), height: 320 });
    for (const { chart, box } of plantCharts.values()) chart.setSize({ width: width(box), height: 200 });
  });
  document.addEventListener("DOMContentLoaded", connect);
})();
