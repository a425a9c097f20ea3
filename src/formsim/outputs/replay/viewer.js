/* formsim replay page (src/formsim/outputs/replay/viewer.js).
 *
 * Reads the JSON of <script id="formsim-data"> (written by formsim/outputs/replay/page.py:
 * payload.py says what each field holds) and draws one run, or several on one timeline
 * (compare.html), on a 2-D canvas. No library, no request: the page works from file://.
 * window.formsim is the test hook (docs/outputs.md, "The replay page").
 */
(function () {
  "use strict";

  const errors = [];
  const hook = { ready: false, errors: errors, frames: 0, frame: 0, time: 0, layers: {} };
  window.formsim = hook;
  window.addEventListener("error", (e) => errors.push(String(e.message || e.error || e)));
  window.addEventListener("unhandledrejection", (e) => errors.push("unhandled rejection: " + String(e.reason)));

  // ---- palettes: Okabe & Ito (2008) for up to 8 agents, viridis beyond; Tol's bright for runs
  const OKABE_ITO = ["#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000"];
  const VIRIDIS = [[68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142],
    [31, 158, 137], [53, 183, 121], [109, 205, 89], [180, 222, 44], [253, 231, 37]];
  const TOL_BRIGHT = ["#4477AA", "#EE6677", "#228833", "#CCBB44", "#66CCEE", "#AA3377", "#BBBBBB"];
  const EVENT_STYLE = {
    "zone-on": { color: "#009E73", label: "obstacle term on" },
    "zone-off": { color: "#7f7f7f", label: "obstacle term off" },
    obstacle: { color: "#D55E00", label: "collision with an obstacle" },
    agents: { color: "#D55E00", label: "collision between agents" },
    nonfinite: { color: "#D55E00", label: "diverged" },
    graph: { color: "#CC79A7", label: "graph change" },
  };
  const TRAPPED_FILL = "rgba(230,159,0,0.22)";

  function viridis(s) {
    const p = Math.min(Math.max(s, 0), 1) * (VIRIDIS.length - 1);
    const k = Math.min(Math.floor(p), VIRIDIS.length - 2);
    const f = p - k, a = VIRIDIS[k], b = VIRIDIS[k + 1];
    const c = [0, 1, 2].map((j) => Math.round(a[j] + f * (b[j] - a[j])));
    return "rgb(" + c.join(",") + ")";
  }
  function agentColor(i, n) {
    return n <= OKABE_ITO.length ? OKABE_ITO[i] : viridis(n > 1 ? i / (n - 1) : 0);
  }

  // ---- decoding
  function bytes(b64) {
    const s = atob(b64), out = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
    return out.buffer;
  }
  const f32 = (b64) => (b64 == null ? null : new Float32Array(bytes(b64)));
  const f64 = (b64) => (b64 == null ? null : new Float64Array(bytes(b64)));
  const i32 = (b64) => (b64 == null ? null : new Int32Array(bytes(b64)));

  function decodeRun(r, k) {
    const run = Object.assign({}, r);
    run.index = k;
    run.t = f64(r.t);
    run.x = f32(r.x);
    run.v = f32(r.v);
    run.terms = {};
    for (const name of Object.keys(r.terms || {})) run.terms[name] = f32(r.terms[name]);
    run.termNames = Object.keys(run.terms);
    run.u = r.u != null ? f32(r.u) : sumTerms(run);
    run.series = {};
    for (const name of Object.keys(r.series || {})) run.series[name] = f32(r.series[name]);
    run.obstacles = (r.obstacles || []).map((o) => Object.assign({}, o, { track: f32(o.track || null) }));
    if (r.graph && r.graph.edges && r.graph.edges.length) {
      run.graph = { times: r.graph.times, offsets: r.graph.offsets, edges: i32(r.graph.edges) };
    } else run.graph = null;
    if (r.formation) {
      run.formation = { edges: i32(r.formation.edges), shape: null };
      const s = r.formation.shape;
      if (s) run.formation.shape = { q: f32(s.points), R: f32(s.R), c: f32(s.c) };
    } else run.formation = null;
    run.D = Math.min(run.dim, 3);
    run.color = TOL_BRIGHT[k % TOL_BRIGHT.length];
    // the arrows' scales: the 95th percentile of |v| and |u| over the kept frames (a
    // spike of the input would shrink every other arrow to nothing under the maximum)
    run.vref = refNorm(run.v, run.dim);
    run.uref = refNorm(run.u, run.dim);
    return run;
  }
  function sumTerms(run) {
    const names = run.termNames;
    if (!names.length) return new Float32Array(run.x.length);
    const out = new Float32Array(run.terms[names[0]].length);
    for (const name of names) {
      const a = run.terms[name];
      for (let i = 0; i < a.length; i++) out[i] += a[i];
    }
    return out;
  }
  function refNorm(a, d) {
    const count = a.length / d, step = Math.max(1, Math.floor(count / 20000)), norms = [];
    for (let j = 0; j < count; j += step) {
      let s = 0;
      for (let k = 0; k < d; k++) s += a[j * d + k] * a[j * d + k];
      norms.push(Math.sqrt(s));
    }
    norms.sort((x, y) => x - y);
    return norms.length ? norms[Math.floor(0.95 * (norms.length - 1))] : 0;
  }

  // ---- formatting
  function fmt(v, digits) {
    if (v == null || !isFinite(v)) return "n/a";
    const a = Math.abs(v);
    if (a !== 0 && (a >= 1e5 || a < 1e-3)) return v.toExponential((digits || 4) - 1);
    return Number(v.toPrecision(digits || 4)).toString();
  }
  function el(tag, attrs, ...kids) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "class") e.className = v;
      else if (k === "text") e.textContent = v;
      else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
      else e.setAttribute(k, v);
    }
    for (const kid of kids) if (kid != null) e.append(kid);
    return e;
  }

  // ---- the app
  const LAYERS = [
    ["obstacles", "obstacles (radius r, detection radius R dashed)", true],
    ["graph", "communication graph (j → i: i hears j)", true],
    ["formation", "formation edges", true],
    ["shape", "desired shape (fitted to the agents)", true],
    ["trails", "trails", true],
    ["agents", "agents", true],
    ["velocity", "velocity v_i", false],
    ["input", "input u_i", false],
  ];

  function main() {
    const node = document.getElementById("formsim-data");
    const data = JSON.parse(node.textContent);
    const runs = data.runs.map(decodeRun);
    const app = new App(data, runs);
    app.start();
  }

  class App {
    constructor(data, runs) {
      this.data = data;
      this.runs = runs;
      this.compare = runs.length > 1;
      this.overlay = false;
      this.layers = {};
      for (const [name, , on] of LAYERS) this.layers[name] = on;
      if (runs.every((r) => !r.obstacles.length)) delete this.layers.obstacles;
      if (runs.every((r) => !r.graph)) delete this.layers.graph;
      if (runs.every((r) => !r.formation)) delete this.layers.formation;
      if (runs.every((r) => !r.formation || !r.formation.shape)) delete this.layers.shape;
      if (runs.some((r) => r.n > 200)) this.layers.trails = false;
      // the master timeline: the frames of the run that ends last
      this.master = runs.reduce((a, b) => (b.t[b.t.length - 1] > a.t[a.t.length - 1] ? b : a));
      this.frame = 0;
      this.time = this.master.t[0];
      this.playing = false;
      this.D = Math.max(...runs.map((r) => r.D));
      const tEnd = this.master.t[this.master.t.length - 1] - this.master.t[0];
      this.rate = niceRate(tEnd / 20); // the whole run in about 20 s
      this.camera = { yaw: -0.6, pitch: 0.5, zoom: 1, pan: [0, 0] };
      this.pinned = null;
      this.hover = null;
      // one arrow scale for every run of the page
      this.vref = Math.max(...runs.map((r) => r.vref));
      this.uref = Math.max(...runs.map((r) => r.uref));
    }

    start() {
      this.fitCamera();
      this.build();
      this.installHook();
      this.resize();
      window.addEventListener("resize", () => this.resize());
      this.setFrame(0);
      hook.ready = true;
    }

    // ---- the page's parts
    build() {
      const app = document.getElementById("app");
      app.textContent = "";
      const head = el("header");
      const title = this.compare ? "formsim compare: " + this.data.title : "formsim replay: " + this.runs[0].name;
      head.append(el("h1", { text: title }));
      const badges = el("span", { class: "badges" });
      for (const r of this.runs) {
        const cls = r.outcome.replace(/\s+/g, "");
        const tag = (this.compare ? r.label + ": " : "") + r.outcome + " (" + r.status + ")";
        badges.append(el("span", { class: "badge " + cls, title: r.message, text: tag }));
      }
      head.append(badges);
      if (!this.compare) {
        const r = this.runs[0];
        if (r.description) head.append(el("div", { class: "desc", text: r.description }));
        head.append(el("div", { class: "metrics", text: metricsLine(r) }));
      } else {
        head.append(el("div", { class: "metrics", text: "one timeline: every run at the same simulated time" }));
      }
      app.append(head);

      this.stage = el("div", { id: "stage" });
      app.append(this.stage);
      this.buildPanels();

      const side = el("aside");
      side.append(el("h2", { text: "Layers" }));
      this.layerBoxes = {};
      for (const [name, label] of LAYERS) {
        if (!(name in this.layers)) continue;
        const box = el("input", { type: "checkbox", "data-layer": name });
        box.checked = this.layers[name];
        let text = label;
        if (name === "velocity" && this.vref > 0) text += " (arrow: 1 m/s = " + fmt(this.arrowScale(this.vref), 3) + " m)";
        if (name === "input" && this.uref > 0) text += " (arrow: 1 m/s² = " + fmt(this.arrowScale(this.uref), 3) + " m)";
        box.addEventListener("change", () => { this.setLayer(name, box.checked); box.blur(); });
        this.layerBoxes[name] = box;
        side.append(el("label", { class: "layer" }, box, legendSwatch(name), el("span", { text })));
      }
      side.append(this.agentKey());
      side.append(el("h2", { text: "Time series" }));
      this.series = [];
      const defs = [
        ["formation_error", "formation error max|‖x_i−x_j‖−h_ij|", "m"],
        ["clearance", "least clearance δ−r", "m"],
        ["lyapunov", "V (eq. 17)", "m²/s²"],
        ["max_control", "largest ‖u_i‖", "m/s²"],
      ];
      for (const [key, label, unit] of defs) {
        if (!this.runs.some((r) => r.series[key])) continue;
        const c = el("canvas");
        const box = el("div", { class: "series" }, c);
        side.append(box);
        const s = { key, label, unit, canvas: c };
        this.series.push(s);
        const seek = (e) => {
          const rect = c.getBoundingClientRect();
          const t = s.t0 + ((e.clientX - rect.left - s.left) / s.width) * (s.t1 - s.t0);
          this.pause();
          this.setTime(t);
        };
        c.addEventListener("pointerdown", (e) => { seek(e); c.setPointerCapture(e.pointerId); });
        c.addEventListener("pointermove", (e) => { if (e.buttons) seek(e); });
      }
      side.append(this.eventKey());
      if (this.compare) {
        side.append(el("h2", { text: "Runs" }));
        for (const r of this.runs) {
          side.append(el("div", {}, el("span", { class: "sw", style: "background:" + r.color }), " " + r.label +
            ": " + r.outcome + " — " + r.message));
        }
      }
      const notes = [];
      for (const r of this.runs) {
        const pre = this.compare ? r.label + ": " : "";
        notes.push(pre + thinningNote(r));
        for (const n of r.notes || []) notes.push(pre + n + " not shown");
        if (r.dim > 3) notes.push(pre + "the first three of " + r.dim + " coordinates are drawn");
        if (r.n > 100) notes.push(pre + "input by term not embedded above 100 agents: hover shows the applied input");
      }
      side.append(el("h2", { text: "About this page" }));
      for (const n of notes) side.append(el("div", { class: "note", text: n }));
      side.append(el("div", { class: "note" }, "Keys: ", el("kbd", { text: "space" }), " play/pause, ",
        el("kbd", { text: "←" }), el("kbd", { text: "→" }), " step (shift: 10), ", el("kbd", { text: "+" }),
        el("kbd", { text: "−" }), " speed, ", el("kbd", { text: "Home" }), el("kbd", { text: "End" }),
        this.D === 3 ? "; drag to orbit, wheel to zoom, shift-drag to pan." : "; drag to pan, wheel to zoom.",
        " Hover or click an agent for its speed and input by term."));
      app.append(side);

      const tl = el("div", { id: "timeline" });
      // a button gives the focus back after a click, so that the keys (space above all)
      // keep driving the replay rather than pressing the button again
      const btn = (label, title, fn) =>
        el("button", { type: "button", title, text: label, onclick: (e) => { fn(); e.currentTarget.blur(); } });
      this.playButton = btn("▶", "play / pause (space)", () => (this.playing ? this.pause() : this.play()));
      tl.append(btn("|◀◀", "first frame (Home)", () => { this.pause(); this.setFrame(0); }));
      tl.append(btn("◀", "step back (←)", () => this.step(-1)));
      tl.append(this.playButton);
      tl.append(btn("▶|", "step forward (→)", () => this.step(1)));
      tl.append(btn("−", "slower (−)", () => this.setRate(this.rate / 2)));
      this.rateLabel = el("span", { id: "rate" });
      tl.append(this.rateLabel);
      tl.append(btn("+", "faster (+)", () => this.setRate(this.rate * 2)));
      this.scrub = el("input", { type: "range", min: "0", max: String(this.master.t.length - 1), step: "1", value: "0",
        "aria-label": "frame" });
      this.scrub.addEventListener("input", () => { this.pause(); this.setFrame(Number(this.scrub.value)); });
      tl.append(this.scrub);
      if (this.compare) {
        this.overlayButton = btn("overlay", "draw every run in one panel, or side by side", () => {
          this.overlay = !this.overlay;
          this.overlayButton.textContent = this.overlay ? "side by side" : "overlay";
          this.buildPanels();
          this.resize();
        });
        tl.append(this.overlayButton);
      }
      this.clock = el("span", { id: "clock" });
      tl.append(this.clock);
      app.append(tl);
      this.tip = el("div", { id: "tip" });
      document.body.append(this.tip);
      document.addEventListener("keydown", (e) => this.key(e));
      this.setRate(this.rate);
    }

    buildPanels() {
      this.stage.textContent = "";
      const groups = this.overlay ? [this.runs] : this.runs.map((r) => [r]);
      const cols = Math.ceil(Math.sqrt(groups.length));
      this.stage.style.gridTemplateColumns = "repeat(" + cols + ", minmax(0, 1fr))";
      this.panels = groups.map((runs) => {
        const canvas = el("canvas");
        const title = this.compare ? el("div", { class: "title" }) : null;
        if (title) {
          for (const r of runs) {
            title.append(el("span", { class: "sw", style: "background:" + r.color }), " " + r.label + ": " + r.outcome + "  ");
          }
        }
        const div = el("div", { class: "panel" }, canvas, title);
        this.stage.append(div);
        const panel = { canvas, runs, div };
        this.attachView(panel);
        return panel;
      });
    }

    agentKey() {
      const n = Math.max(...this.runs.map((r) => r.n));
      const box = el("div");
      box.append(el("h2", { text: "Agents" }));
      if (this.compare && this.overlay) box.append(el("div", { class: "note", text: "overlaid: colour = run" }));
      if (n <= OKABE_ITO.length) {
        const key = el("div", { class: "agents-key" });
        for (let i = 0; i < n; i++) {
          key.append(el("span", {}, el("span", { class: "sw", style: "background:" + agentColor(i, n) }), "agent " + i));
        }
        box.append(key);
      } else {
        const bar = el("canvas", { width: "200", height: "10" });
        const g = bar.getContext("2d");
        for (let k = 0; k < 200; k++) { g.fillStyle = viridis(k / 199); g.fillRect(k, 0, 1, 10); }
        box.append(el("div", { class: "note" }, bar, el("br"), "colour: agent 0 (left) to agent " + (n - 1) + " (viridis)"));
      }
      box.append(el("div", { class: "note", text: "Okabe–Ito and viridis: readable with the common colour-vision deficiencies." }));
      return box;
    }

    eventKey() {
      const box = el("div", { class: "note" });
      const seen = new Set();
      for (const r of this.runs) for (const e of r.events) seen.add(e.kind);
      const parts = [];
      for (const kind of seen) {
        const st = EVENT_STYLE[kind] || { color: "#000", label: kind };
        parts.push(el("span", { style: "color:" + st.color, text: "┃ " + st.label + "  " }));
      }
      if (this.runs.some((r) => r.trapped.length)) {
        parts.push(el("span", { style: "background:" + TRAPPED_FILL, text: " trapped " }));
      }
      for (const p of parts) box.append(p);
      return box;
    }

    // ---- time
    setFrame(i) {
      const f = Math.max(0, Math.min(this.master.t.length - 1, Math.round(Number(i) || 0)));
      this.frame = f;
      this.time = this.master.t[f];
      this.redraw();
    }
    setTime(t) {
      this.setFrame(frameAt(this.master.t, t));
    }
    step(k) {
      this.pause();
      this.setFrame(this.frame + k);
    }
    setRate(r) {
      this.rate = Math.min(Math.max(r, 1e-3), 1e6);
      this.rateLabel.textContent = "speed " + fmt(this.rate, 3) + " s/s";
    }
    play() {
      if (this.playing) return;
      if (this.frame >= this.master.t.length - 1) this.setFrame(0);
      this.playing = true;
      this.playButton.textContent = "⏸";
      let last = null;
      let tNow = this.time;
      const tick = (now) => {
        if (!this.playing) return;
        if (last != null) {
          tNow += ((now - last) / 1000) * this.rate;
          const T = this.master.t;
          if (tNow >= T[T.length - 1]) {
            this.setFrame(T.length - 1);
            this.pause();
            return;
          }
          this.setFrame(frameAt(T, tNow));
        }
        last = now;
        this.raf = requestAnimationFrame(tick);
      };
      this.raf = requestAnimationFrame(tick);
    }
    pause() {
      this.playing = false;
      if (this.raf) cancelAnimationFrame(this.raf);
      this.raf = null;
      if (this.playButton) this.playButton.textContent = "▶";
    }
    key(e) {
      if (e.target && e.target.tagName === "INPUT" && e.target.type !== "range" && e.key !== " ") return;
      const big = e.shiftKey ? 10 : 1;
      if (e.key === " " || e.code === "Space") this.playing ? this.pause() : this.play();
      else if (e.key === "ArrowRight") this.step(big);
      else if (e.key === "ArrowLeft") this.step(-big);
      else if (e.key === "+" || e.key === "=") this.setRate(this.rate * 2);
      else if (e.key === "-" || e.key === "_") this.setRate(this.rate / 2);
      else if (e.key === "Home") { this.pause(); this.setFrame(0); }
      else if (e.key === "End") { this.pause(); this.setFrame(this.master.t.length - 1); }
      else return;
      e.preventDefault();
    }

    setLayer(name, on) {
      if (!(name in this.layers)) throw new Error("no layer " + JSON.stringify(name) + "; layers: " + Object.keys(this.layers).join(", "));
      this.layers[name] = !!on;
      if (this.layerBoxes[name]) this.layerBoxes[name].checked = !!on;
      this.redraw();
    }

    installHook() {
      hook.frames = this.master.t.length;
      hook.layers = this.layers;
      hook.runs = this.runs.map((r) => ({ label: r.label, n: r.n, dim: r.dim, frames: r.t.length, outcome: r.outcome, status: r.status }));
      hook.setFrame = (i) => { this.pause(); this.setFrame(i); return this.frame; };
      hook.setTime = (t) => { this.pause(); this.setTime(t); return this.frame; };
      hook.setLayer = (name, on) => this.setLayer(name, on);
      hook.play = () => this.play();
      hook.pause = () => this.pause();
      hook.playing = () => this.playing;
      hook.camera = this.camera;
      hook.rate = () => this.rate;
      hook.setRate = (r) => this.setRate(r);
      // where a point of the world is drawn, in the page's CSS pixels (panel 0 by default)
      hook.toScreen = (p, panel) => {
        const P = this.panels[panel || 0];
        const rect = P.canvas.getBoundingClientRect();
        const s = this.project(P, padPoint(p));
        return [rect.left + s[0], rect.top + s[1]];
      };
      hook.agentColor = (i, n) => agentColor(i, n);
      hook.overlay = (on) => {
        if (this.compare && !!on !== this.overlay) this.overlayButton.click();
        return this.overlay;
      };
      Object.defineProperty(hook, "frame", { get: () => this.frame, configurable: true });
      Object.defineProperty(hook, "time", { get: () => this.time, configurable: true });
    }

    // ---- the view: 2-D pan and zoom; 3-D orbit (orthographic), zoom and pan
    fitCamera() {
      const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
      const grow = (p, r) => {
        for (let k = 0; k < 3; k++) {
          const v = k < p.length ? p[k] : 0;
          lo[k] = Math.min(lo[k], v - (k < p.length ? r : 0));
          hi[k] = Math.max(hi[k], v + (k < p.length ? r : 0));
        }
      };
      for (const r of this.runs) {
        const d = r.dim;
        for (let i = 0; i < r.x.length; i += d) grow(Array.from(r.x.subarray(i, i + Math.min(d, 3))), 0);
        for (const o of r.obstacles) {
          if (o.center) grow(o.center.slice(0, 3), o.R);
          if (o.track) for (let i = 0; i < o.track.length; i += d) grow(Array.from(o.track.subarray(i, i + Math.min(d, 3))), o.R);
        }
      }
      this.center = [0, 1, 2].map((k) => (isFinite(lo[k]) ? (lo[k] + hi[k]) / 2 : 0));
      this.extent = Math.max(...[0, 1, 2].map((k) => (isFinite(lo[k]) ? hi[k] - lo[k] : 0)), 1e-9);
      this.half = [0, 1].map((k) => (isFinite(lo[k]) ? (hi[k] - lo[k]) / 2 : 0));
    }

    project(panel, p) {
      // world point (3 numbers) -> canvas CSS pixels
      const W = panel.w, H = panel.h, cam = this.camera;
      let a, b;
      const q = [p[0] - this.center[0], p[1] - this.center[1], p[2] - this.center[2]];
      if (this.D === 3) {
        const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw), cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
        const x1 = cy * q[0] - sy * q[1];
        const y1 = sy * q[0] + cy * q[1];
        a = x1;
        b = cp * q[2] - sp * y1; // screen up: z tilted towards the viewer by the pitch
      } else {
        a = q[0];
        b = q[1];
      }
      const s = this.scale(panel);
      return [W / 2 + (a * s + cam.pan[0]), H / 2 - (b * s - cam.pan[1])];
    }
    scale(panel) {
      const pad = 24;
      let base;
      if (this.D === 3) base = Math.min(panel.w, panel.h) / (this.extent * 1.25);
      else {
        const sx = (panel.w - 2 * pad) / Math.max(2 * this.half[0], 1e-9);
        const sy = (panel.h - 2 * pad) / Math.max(2 * this.half[1], 1e-9);
        base = Math.min(sx, sy);
        if (!isFinite(base) || base <= 0) base = Math.min(panel.w, panel.h) / this.extent;
      }
      return base * this.camera.zoom;
    }

    attachView(panel) {
      const c = panel.canvas;
      let drag = null;
      c.addEventListener("pointerdown", (e) => {
        drag = { x: e.clientX, y: e.clientY, moved: false, pan: e.shiftKey || this.D < 3 };
        c.setPointerCapture(e.pointerId);
      });
      c.addEventListener("pointermove", (e) => {
        if (drag && e.buttons) {
          const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
          if (Math.abs(dx) + Math.abs(dy) > 0) drag.moved = true;
          drag.x = e.clientX;
          drag.y = e.clientY;
          if (drag.pan) {
            this.camera.pan[0] += dx;
            this.camera.pan[1] += dy;
          } else {
            this.camera.yaw += dx * 0.01;
            this.camera.pitch = Math.max(-1.55, Math.min(1.55, this.camera.pitch + dy * 0.01));
          }
          this.redraw();
        } else this.hoverAt(panel, e);
      });
      c.addEventListener("pointerup", (e) => {
        if (drag && !drag.moved) {
          const hit = this.pick(panel, e);
          this.pinned = hit;
          this.hover = hit;
          this.showTip(e);
          this.redraw();
        }
        drag = null;
      });
      c.addEventListener("pointerleave", () => { if (!this.pinned) { this.hover = null; this.tip.style.display = "none"; this.redraw(); } });
      c.addEventListener("wheel", (e) => {
        e.preventDefault();
        const f = Math.exp(-e.deltaY * 0.0015);
        const rect = c.getBoundingClientRect();
        const mx = e.clientX - rect.left - panel.w / 2, my = e.clientY - rect.top - panel.h / 2;
        // zoom about the pointer
        this.camera.pan[0] = mx - (mx - this.camera.pan[0]) * f;
        this.camera.pan[1] = my - (my - this.camera.pan[1]) * f;
        this.camera.zoom *= f;
        this.redraw();
      }, { passive: false });
    }

    resize() {
      // each panel and plot: its canvas's size in CSS pixels, its backing store in device ones
      for (const p of [...this.panels, ...this.series]) {
        const rect = p.canvas.getBoundingClientRect();
        const dpr = window.devicePixelRatio || 1;
        p.w = Math.max(rect.width, 10);
        p.h = Math.max(rect.height, 10);
        p.canvas.width = Math.round(p.w * dpr);
        p.canvas.height = Math.round(p.h * dpr);
        p.dpr = dpr;
      }
      this.redraw();
    }

    redraw() {
      if (!this.panels) return;
      try {
        for (const p of this.panels) this.drawPanel(p);
        for (const s of this.series) this.drawSeries(s);
        this.scrub.value = String(this.frame);
        const T = this.master.t;
        this.clock.textContent = "t = " + this.time.toFixed(3) + " s of " + fmt(T[T.length - 1], 5) + " s · frame " +
          (this.frame + 1) + " / " + T.length;
        if (this.hover) this.updateTip();
      } catch (err) {
        // kept for window.formsim.errors; the page stays usable for the next frame
        errors.push(String(err && err.stack ? err.stack : err));
      }
    }

    runFrame(run) {
      return frameAt(run.t, this.time);
    }

    point(run, arr, f, i) {
      const d = run.dim, o = (f * run.n + i) * d;
      return [arr[o], d > 1 ? arr[o + 1] : 0, d > 2 ? arr[o + 2] : 0];
    }

    obstacleCenter(run, o, f) {
      if (o.track) {
        const d = run.dim, k = f * d;
        return [o.track[k], d > 1 ? o.track[k + 1] : 0, d > 2 ? o.track[k + 2] : 0];
      }
      return padPoint(o.center);
    }

    drawPanel(panel) {
      const g = panel.canvas.getContext("2d");
      g.setTransform(panel.dpr, 0, 0, panel.dpr, 0, 0);
      g.clearRect(0, 0, panel.w, panel.h);
      g.fillStyle = "#ffffff";
      g.fillRect(0, 0, panel.w, panel.h);
      if (this.D === 3) this.drawAxes3d(g, panel);
      const s = this.scale(panel);
      for (const run of panel.runs) {
        const f = this.runFrame(run);
        const tint = this.overlay && this.compare ? run.color : null;
        if (this.layers.obstacles) this.drawObstacles(g, panel, run, f, s);
        if (this.layers.graph && run.graph) this.drawGraph(g, panel, run, f);
        if (this.layers.formation && run.formation) this.drawFormation(g, panel, run, f);
        if (this.layers.shape && run.formation && run.formation.shape) this.drawShape(g, panel, run, f);
        if (this.layers.trails) this.drawTrails(g, panel, run, f, tint);
        if (this.layers.velocity) this.drawVectors(g, panel, run, f, run.v, this.vref, false, tint);
        if (this.layers.input) this.drawVectors(g, panel, run, f, run.u, this.uref, true, tint);
        if (this.layers.agents) this.drawAgents(g, panel, run, f, tint);
        this.drawEvent(g, panel, run);
      }
      if (this.D < 3) this.drawScaleBar(g, panel, s);
    }

    drawAxes3d(g, panel) {
      const L = this.extent * 0.15;
      const o = this.center.map((c, k) => c - [this.extent * 0.5, this.extent * 0.5, this.extent * 0.5][k]);
      const names = ["x", "y", "z"];
      g.lineWidth = 1;
      g.font = "11px sans-serif";
      for (let k = 0; k < 3; k++) {
        const e = o.slice();
        e[k] += L;
        const a = this.project(panel, o), b = this.project(panel, e);
        g.strokeStyle = "#9a9a9a";
        g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke();
        g.fillStyle = "#6a6a6a";
        g.fillText(names[k], b[0] + 2, b[1] - 2);
      }
    }

    drawScaleBar(g, panel, s) {
      // a bar of a round length near 80 px
      const target = 80 / s;
      const p = Math.pow(10, Math.floor(Math.log10(target)));
      const len = [1, 2, 5, 10].map((m) => m * p).find((v) => v >= target) || target;
      const x0 = 12, y0 = panel.h - 12;
      g.strokeStyle = "#333"; g.lineWidth = 2;
      g.beginPath(); g.moveTo(x0, y0); g.lineTo(x0 + len * s, y0); g.stroke();
      g.fillStyle = "#333"; g.font = "11px sans-serif";
      g.fillText(fmt(len, 3) + " m", x0, y0 - 4);
    }

    drawObstacles(g, panel, run, f, s) {
      for (const o of run.obstacles) {
        const c = this.obstacleCenter(run, o, f);
        if (o.outline) {
          const [inner, outer] = o.outline;
          polygon(g, outer.map((q) => this.project(panel, [c[0] + q[0], c[1] + q[1], 0])));
          g.setLineDash([5, 4]); g.strokeStyle = "#7f7f7f"; g.lineWidth = 1; g.stroke(); g.setLineDash([]);
          polygon(g, inner.map((q) => this.project(panel, [c[0] + q[0], c[1] + q[1], 0])));
          g.fillStyle = "rgba(90,90,90,0.45)"; g.fill();
          g.strokeStyle = "#444"; g.stroke();
          continue;
        }
        if (o.vertices) {
          const pts = convexHull(o.vertices.map((q) => this.project(panel, [c[0] + q[0], c[1] + q[1], c[2] + q[2]])));
          polygon(g, pts);
          g.fillStyle = "rgba(90,90,90,0.45)"; g.fill();
          g.strokeStyle = "#444"; g.lineWidth = 1; g.stroke();
          continue;
        }
        const p = this.project(panel, c);
        g.beginPath(); g.arc(p[0], p[1], o.R * s, 0, 2 * Math.PI);
        g.setLineDash([5, 4]); g.strokeStyle = "#7f7f7f"; g.lineWidth = 1; g.stroke(); g.setLineDash([]);
        g.beginPath(); g.arc(p[0], p[1], Math.max(o.r * s, 0.5), 0, 2 * Math.PI);
        g.fillStyle = "rgba(90,90,90,0.45)"; g.fill();
        g.strokeStyle = "#444"; g.stroke();
      }
    }

    graphEdges(run) {
      const G = run.graph;
      let k = 0;
      while (k + 1 < G.times.length && G.times[k + 1] <= this.time) k++;
      return G.edges.subarray(2 * G.offsets[k], 2 * G.offsets[k + 1]);
    }

    drawGraph(g, panel, run, f) {
      const E = this.graphEdges(run);
      const many = E.length / 2 > 2000;
      g.strokeStyle = many ? "rgba(120,120,120,0.35)" : "rgba(110,110,110,0.8)";
      g.fillStyle = g.strokeStyle;
      g.lineWidth = 1;
      for (let e = 0; e < E.length; e += 2) {
        const i = E[e], j = E[e + 1]; // i receives from j: the arrow points from j to i
        const a = this.project(panel, this.point(run, run.x, f, j));
        const b = this.project(panel, this.point(run, run.x, f, i));
        if (many) { g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke(); continue; }
        arrow(g, a, b, 9, 7, true);
      }
    }

    drawFormation(g, panel, run, f) {
      const E = run.formation.edges;
      g.strokeStyle = "rgba(0,0,0,0.55)";
      g.lineWidth = 1.2;
      g.setLineDash([2, 3]);
      g.beginPath();
      for (let e = 0; e < E.length; e += 2) {
        const a = this.project(panel, this.point(run, run.x, f, E[e]));
        const b = this.project(panel, this.point(run, run.x, f, E[e + 1]));
        g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]);
      }
      g.stroke();
      g.setLineDash([]);
    }

    shapePoints(run, f) {
      const S = run.formation.shape, d = run.dim, n = run.n, out = [];
      for (let i = 0; i < n; i++) {
        const p = [0, 0, 0];
        for (let b = 0; b < Math.min(d, 3); b++) {
          let v = S.c[f * d + b];
          for (let a = 0; a < d; a++) v += S.q[i * d + a] * S.R[f * d * d + a * d + b];
          p[b] = v;
        }
        out.push(p);
      }
      return out;
    }

    drawShape(g, panel, run, f) {
      const P = this.shapePoints(run, f).map((p) => this.project(panel, p));
      const E = run.formation.edges;
      g.strokeStyle = "rgba(0,114,178,0.35)";
      g.lineWidth = 3;
      g.beginPath();
      for (let e = 0; e < E.length; e += 2) {
        g.moveTo(P[E[e]][0], P[E[e]][1]); g.lineTo(P[E[e + 1]][0], P[E[e + 1]][1]);
      }
      g.stroke();
      g.lineWidth = 1.5;
      for (const p of P) { g.beginPath(); g.arc(p[0], p[1], 6, 0, 2 * Math.PI); g.stroke(); }
    }

    drawTrails(g, panel, run, f, tint) {
      const n = run.n;
      g.lineWidth = n > 100 ? 0.6 : 1.4;
      for (let i = 0; i < n; i++) {
        g.strokeStyle = tint || agentColor(i, n);
        g.globalAlpha = n > 100 ? 0.35 : 0.8;
        g.beginPath();
        for (let k = 0; k <= f; k++) {
          const p = this.project(panel, this.point(run, run.x, k, i));
          if (k === 0) g.moveTo(p[0], p[1]); else g.lineTo(p[0], p[1]);
        }
        g.stroke();
      }
      g.globalAlpha = 1;
    }

    arrowScale(ref) {
      // metres of arrow per unit of the vector: ref is drawn 6 % of the scene's extent long
      return ref > 0 ? (0.06 * this.extent) / ref : 0;
    }

    drawVectors(g, panel, run, f, arr, ref, dashed, tint) {
      const s = this.arrowScale(ref);
      g.lineWidth = 1.5;
      for (let i = 0; i < run.n; i++) {
        const p = this.point(run, run.x, f, i), w = this.point(run, arr, f, i);
        const a = this.project(panel, p), b = this.project(panel, [p[0] + s * w[0], p[1] + s * w[1], p[2] + s * w[2]]);
        g.strokeStyle = tint || agentColor(i, run.n);
        g.fillStyle = g.strokeStyle;
        g.setLineDash(dashed ? [4, 3] : []);
        arrow(g, a, b, 7, 5, !dashed);
      }
      g.setLineDash([]);
    }

    agentRadius(run) {
      return run.n > 100 ? 2.5 : 5;
    }

    drawAgents(g, panel, run, f, tint) {
      const r = this.agentRadius(run);
      for (let i = 0; i < run.n; i++) {
        const p = this.project(panel, this.point(run, run.x, f, i));
        g.beginPath(); g.arc(p[0], p[1], r, 0, 2 * Math.PI);
        g.fillStyle = tint || agentColor(i, run.n);
        g.fill();
        if (run.n <= 100) { g.lineWidth = 1; g.strokeStyle = "#222"; g.stroke(); }
      }
      const sel = this.hover;
      if (sel && sel.run === run) {
        const p = this.project(panel, this.point(run, run.x, f, sel.agent));
        g.beginPath(); g.arc(p[0], p[1], r + 4, 0, 2 * Math.PI);
        g.lineWidth = 2; g.strokeStyle = "#000"; g.stroke();
      }
    }

    drawEvent(g, panel, run) {
      const ev = run.event;
      if (!ev || this.time < run.t[run.t.length - 1]) return;
      // the run has ended at its event: mark where
      g.strokeStyle = EVENT_STYLE[ev.kind] ? EVENT_STYLE[ev.kind].color : "#D55E00";
      g.lineWidth = 2.5;
      const f = run.t.length - 1;
      for (const i of ev.agents || []) {
        const p = this.project(panel, this.point(run, run.x, f, i));
        g.beginPath();
        g.moveTo(p[0] - 8, p[1] - 8); g.lineTo(p[0] + 8, p[1] + 8);
        g.moveTo(p[0] + 8, p[1] - 8); g.lineTo(p[0] - 8, p[1] + 8);
        g.stroke();
      }
    }

    // ---- series
    drawSeries(s) {
      const g = s.canvas.getContext("2d");
      g.setTransform(s.dpr, 0, 0, s.dpr, 0, 0);
      g.clearRect(0, 0, s.w, s.h);
      const left = 46, right = 6, top = 14, bottom = 14;
      s.left = left;
      s.width = s.w - left - right;
      s.t0 = Math.min(...this.runs.map((r) => r.t[0]));
      s.t1 = Math.max(...this.runs.map((r) => r.t_end));
      let lo = Infinity, hi = -Infinity;
      for (const r of this.runs) {
        const a = r.series[s.key];
        if (!a) continue;
        for (let k = 0; k < a.length; k++) if (isFinite(a[k])) { lo = Math.min(lo, a[k]); hi = Math.max(hi, a[k]); }
      }
      if (!isFinite(lo)) { lo = 0; hi = 1; }
      const [vlo, vhi] = [lo, hi]; // the range of the data, labelled on the axis
      if (hi === lo) { hi = lo + (Math.abs(lo) || 1) * 0.5; lo = lo - (hi - lo); }
      const pad = (hi - lo) * 0.06;
      lo -= pad; hi += pad;
      const X = (t) => left + ((t - s.t0) / (s.t1 - s.t0 || 1)) * s.width;
      const Y = (v) => top + (1 - (v - lo) / (hi - lo)) * (s.h - top - bottom);
      g.fillStyle = "#fff"; g.fillRect(0, 0, s.w, s.h);
      for (const r of this.runs) {
        for (const [a, b] of r.trapped) { g.fillStyle = TRAPPED_FILL; g.fillRect(X(a), top, X(b) - X(a), s.h - top - bottom); }
      }
      g.strokeStyle = "#ccc"; g.lineWidth = 1;
      g.strokeRect(left, top, s.width, s.h - top - bottom);
      if (lo < 0 && hi > 0) { g.beginPath(); g.moveTo(left, Y(0)); g.lineTo(left + s.width, Y(0)); g.stroke(); }
      for (const r of this.runs) {
        for (const e of r.events) {
          const st = EVENT_STYLE[e.kind] || { color: "#000" };
          g.strokeStyle = st.color; g.lineWidth = e.kind.startsWith("zone") ? 1 : 1.5;
          g.beginPath();
          const x = X(e.t);
          if (e.kind.startsWith("zone") || e.kind === "graph") { g.moveTo(x, top); g.lineTo(x, top + 7); }
          else { g.moveTo(x, top); g.lineTo(x, s.h - bottom); }
          g.stroke();
        }
      }
      for (const r of this.runs) {
        const a = r.series[s.key];
        if (!a) continue;
        g.strokeStyle = this.compare ? r.color : "#0072B2";
        g.lineWidth = 1.3;
        g.beginPath();
        let pen = false;
        for (let k = 0; k < a.length; k++) {
          if (!isFinite(a[k])) { pen = false; continue; }
          const x = X(r.t[k]), y = Y(a[k]);
          if (!pen) { g.moveTo(x, y); pen = true; } else g.lineTo(x, y);
        }
        g.stroke();
      }
      g.strokeStyle = "#000"; g.lineWidth = 1;
      const xc = X(this.time);
      g.beginPath(); g.moveTo(xc, top - 2); g.lineTo(xc, s.h - bottom + 2); g.stroke();
      g.fillStyle = "#333"; g.font = "11px sans-serif";
      g.fillText(s.label + " [" + s.unit + "]", left, 10);
      g.textAlign = "right";
      // an end of the range within 1e-9 of the other's size is drawn as 0 (float noise)
      const tiny = (v, w) => (Math.abs(v) < 1e-9 * Math.abs(w) ? 0 : v);
      g.fillText(fmt(tiny(vhi, vlo), 3), left - 3, top + 8);
      g.fillText(fmt(tiny(vlo, vhi), 3), left - 3, s.h - bottom);
      const r0 = this.runs[0], a0 = r0.series[s.key];
      if (a0) {
        const v = a0[this.runFrame(r0)];
        g.fillText((this.compare ? r0.label + ": " : "") + fmt(v, 4), left + s.width, 10);
      }
      g.textAlign = "left";
      g.fillStyle = "#666";
      g.fillText(fmt(s.t0, 3) + " s", left, s.h - 2);
      g.textAlign = "right";
      g.fillText(fmt(s.t1, 4) + " s", left + s.width, s.h - 2);
      g.textAlign = "left";
    }

    // ---- hover and pick
    pick(panel, e) {
      const rect = panel.canvas.getBoundingClientRect();
      const mx = e.clientX - rect.left, my = e.clientY - rect.top;
      let best = null, bd = 12 * 12;
      for (const run of panel.runs) {
        const f = this.runFrame(run);
        for (let i = 0; i < run.n; i++) {
          const p = this.project(panel, this.point(run, run.x, f, i));
          const d2 = (p[0] - mx) ** 2 + (p[1] - my) ** 2;
          if (d2 < bd) { bd = d2; best = { run, agent: i }; }
        }
      }
      return best;
    }
    hoverAt(panel, e) {
      if (this.pinned) return;
      const hit = this.pick(panel, e);
      const changed = (hit && hit.agent) !== (this.hover && this.hover.agent) || (hit && hit.run) !== (this.hover && this.hover.run);
      this.hover = hit;
      this.showTip(e);
      if (changed) this.redraw();
    }
    showTip(e) {
      if (!this.hover) { this.tip.style.display = "none"; return; }
      this.tip.style.left = e.clientX + 14 + "px";
      this.tip.style.top = e.clientY + 10 + "px";
      this.tip.style.display = "block";
      this.updateTip();
    }
    updateTip() {
      const { run, agent } = this.hover;
      const f = this.runFrame(run), d = run.dim;
      const vec = (arr) => {
        const p = this.point(run, arr, f, agent).slice(0, Math.min(d, 3));
        return [Math.hypot(...p), p];
      };
      const rows = [];
      const [sp] = vec(run.v);
      rows.push(["speed ‖v‖", fmt(sp, 4) + " m/s", ""]);
      const [un, uv] = vec(run.u);
      rows.push(["input ‖u‖", fmt(un, 4) + " m/s²", "(" + uv.map((c) => fmt(c, 3)).join(", ") + ")"]);
      for (const name of run.termNames) {
        const [tn, tv] = vec(run.terms[name]);
        rows.push(["  " + name, fmt(tn, 4) + " m/s²", "(" + tv.map((c) => fmt(c, 3)).join(", ") + ")"]);
      }
      const table = el("table");
      for (const r of rows) table.append(el("tr", {}, ...r.map((c) => el("td", { text: c }))));
      this.tip.textContent = "";
      this.tip.append(el("b", { text: (this.compare ? run.label + " · " : "") + "agent " + agent + " at t = " + run.t[f].toFixed(3) + " s" }));
      this.tip.append(table);
      if (this.pinned) this.tip.append(el("div", { class: "note", text: "click elsewhere to release" }));
    }
  }

  // ---- helpers
  function frameAt(T, t) {
    // the last frame at or before t
    let lo = 0, hi = T.length - 1;
    if (t <= T[0]) return 0;
    if (t >= T[hi]) return hi;
    while (hi - lo > 1) {
      const mid = (lo + hi) >> 1;
      if (T[mid] <= t) lo = mid; else hi = mid;
    }
    return lo;
  }
  function niceRate(r) {
    if (!(r > 0)) return 1;
    const p = Math.pow(2, Math.round(Math.log2(r)));
    return p;
  }
  function padPoint(p) {
    return [p[0], p.length > 1 ? p[1] : 0, p.length > 2 ? p[2] : 0];
  }
  function polygon(g, pts) {
    g.beginPath();
    pts.forEach((p, k) => (k ? g.lineTo(p[0], p[1]) : g.moveTo(p[0], p[1])));
    g.closePath();
  }
  function arrow(g, a, b, head, width, filled) {
    const dx = b[0] - a[0], dy = b[1] - a[1], L = Math.hypot(dx, dy);
    g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke();
    if (L < 1) return;
    const ux = dx / L, uy = dy / L, h = Math.min(head, L * 0.5), w = Math.min(width, L * 0.4) / 2;
    const bx = b[0] - ux * h, by = b[1] - uy * h;
    g.beginPath();
    g.moveTo(b[0], b[1]); g.lineTo(bx - uy * w, by + ux * w); g.lineTo(bx + uy * w, by - ux * w); g.closePath();
    if (filled) g.fill(); else { g.setLineDash([]); g.stroke(); }
  }
  function convexHull(pts) {
    const p = pts.slice().sort((a, b) => a[0] - b[0] || a[1] - b[1]);
    if (p.length < 3) return p;
    const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    const lower = [], upper = [];
    for (const q of p) { while (lower.length >= 2 && cross(lower[lower.length - 2], lower[lower.length - 1], q) <= 0) lower.pop(); lower.push(q); }
    for (const q of p.reverse()) { while (upper.length >= 2 && cross(upper[upper.length - 2], upper[upper.length - 1], q) <= 0) upper.pop(); upper.push(q); }
    return lower.slice(0, -1).concat(upper.slice(0, -1));
  }
  function metricsLine(r) {
    const m = r.metrics || {}, parts = [];
    const put = (k, label, unit) => { if (k in m) parts.push(label + " " + (m[k] == null ? "never" : fmt(m[k], 4) + (unit ? " " + unit : ""))); };
    if ("convergence_time" in m) parts.push(m.convergence_time == null ? "never converged" : "converged at " + fmt(m.convergence_time, 4) + " s");
    put("formation_error", "final formation error", "m");
    put("min_agent_distance", "closest agents", "m");
    put("min_obstacle_clearance", "least clearance", "m");
    put("control_effort", "effort", "m²/s³");
    put("max_control", "peak ‖u‖", "m/s²");
    parts.push(r.n + " agents, " + r.dim + "-D" + (r.protocol ? ", protocol " + r.protocol : ""));
    return parts.join(" · ") + " · " + r.message;
  }
  function thinningNote(r) {
    if (r.frames === r.samples) return "every one of the " + r.samples.toLocaleString("en") + " stored samples is a frame";
    return r.frames.toLocaleString("en") + " frames of " + r.samples.toLocaleString("en") + " stored samples: every " +
      ordinal(r.stride) + " and the last (docs/outputs.md, the thinning rule)";
  }
  function ordinal(k) {
    const s = ["th", "st", "nd", "rd"], v = k % 100;
    return k + (s[(v - 20) % 10] || s[v] || s[0]);
  }
  function legendSwatch(name) {
    const c = el("canvas", { width: "28", height: "14" });
    const g = c.getContext("2d");
    g.lineWidth = 1.5;
    if (name === "obstacles") {
      g.fillStyle = "rgba(90,90,90,0.45)"; g.beginPath(); g.arc(14, 7, 4, 0, 7); g.fill();
      g.setLineDash([3, 2]); g.strokeStyle = "#7f7f7f"; g.beginPath(); g.arc(14, 7, 6.5, 0, 7); g.stroke();
    } else if (name === "graph") {
      g.strokeStyle = g.fillStyle = "#6e6e6e"; arrow(g, [2, 7], [26, 7], 7, 6, true);
    } else if (name === "formation") {
      g.setLineDash([2, 3]); g.strokeStyle = "#555"; g.beginPath(); g.moveTo(2, 7); g.lineTo(26, 7); g.stroke();
    } else if (name === "shape") {
      g.strokeStyle = "rgba(0,114,178,0.5)"; g.lineWidth = 3; g.beginPath(); g.moveTo(2, 7); g.lineTo(26, 7); g.stroke();
    } else if (name === "trails") {
      g.strokeStyle = OKABE_ITO[0]; g.beginPath(); g.moveTo(2, 11); g.quadraticCurveTo(14, 0, 26, 8); g.stroke();
    } else if (name === "agents") {
      g.fillStyle = OKABE_ITO[0]; g.beginPath(); g.arc(14, 7, 5, 0, 7); g.fill(); g.strokeStyle = "#222"; g.lineWidth = 1; g.stroke();
    } else if (name === "velocity") {
      g.strokeStyle = g.fillStyle = OKABE_ITO[0]; arrow(g, [2, 7], [26, 7], 7, 5, true);
    } else if (name === "input") {
      g.strokeStyle = g.fillStyle = OKABE_ITO[0]; g.setLineDash([4, 3]); arrow(g, [2, 7], [26, 7], 7, 5, false);
    }
    return c;
  }

  try {
    main();
  } catch (err) {
    errors.push(String(err && err.stack ? err.stack : err));
    const app = document.getElementById("app");
    if (app) app.append(el("div", { class: "err", text: "This replay could not be drawn: " + String(err) }));
  }
})();
