// servotune workbench page: uPlot scope fed by /ws frames, controls through the JSON API.
// Every request carries the session token; the page uses nothing but the documented API.
"use strict";
(function () {
  const token = new URLSearchParams(location.search).get("token") || "";
  const $ = (id) => document.getElementById(id);
  const DEFAULT_FPS = 25;
  const KEEP_S = 130;             // seconds of decimated data kept for the largest window
  const wb = window.__wb = {frames: 0, redraws: 0, latencies: [], latOldest: [], lost: 0,
                            state: null,
                            lastError: ""};

  // ---------------------------------------------------------------- API
  async function api(path, body) {
    const opt = {headers: {"Authorization": "Bearer " + token}};
    if (body !== undefined) {
      opt.method = "POST";
      opt.headers["Content-Type"] = "application/json";
      opt.body = JSON.stringify(body);
    }
    let resp, data;
    try {
      resp = await fetch(path, opt);
      data = await resp.json();
    } catch (e) {
      showError("no answer from the workbench (" + e + ")");
      return null;
    }
    if (!resp.ok || data.ok === false) {
      showError(data && data.error ? data.error : ("HTTP " + resp.status));
      return null;
    }
    return data;
  }
  function showError(text) { wb.lastError = text; $("msg").textContent = text; }
  function clearError() { $("msg").textContent = ""; }
  async function command(name, body) {
    const r = await api("/api/" + name, body || {});
    if (r) { clearError(); refreshState(); }
    return r;
  }

  // ---------------------------------------------------------------- data
  // two points per bucket: (t, min) and (t + half a bucket, max): the line spans the
  // bucket's whole range, so a one-tick spike is drawn at every zoom level
  const X = [], CH = {r: [], y: [], u: [], e: [], vel: [], v: []};
  const TRIM_S = 5;               // seconds beyond KEEP_S before the buffers are trimmed
  function firstAtOrAfter(t) {    // index of the first X >= t (X is sorted)
    let lo = 0, hi = X.length;
    while (lo < hi) { const mid = (lo + hi) >> 1; if (X[mid] < t) lo = mid + 1; else hi = mid; }
    return lo;
  }
  let rate = 1000, lastR = null, hasVel = false, dirty = false;
  function addFrame(f) {
    const half = f.bucket / rate / 2;
    for (let i = 0; i < f.t.length; i++) {
      X.push(f.t[i], f.t[i] + half);
      for (const c in CH) { CH[c].push(f.min[c][i], f.max[c][i]); }
      if (f.min.vel[i] !== null) hasVel = true;
      checkTrigger(f.t[i], f.min.r[i], f.max.r[i]);
    }
    // drop what is older than KEEP_S, a few seconds at a time: a splice moves the whole
    // buffer, so doing it every frame cost the page (and the loop's machine) CPU for nothing
    const tmax = X.length ? X[X.length - 1] : 0;
    if (X.length && X[0] < tmax - KEEP_S - TRIM_S) {
      const cut = firstAtOrAfter(tmax - KEEP_S);
      X.splice(0, cut);
      for (const c in CH) CH[c].splice(0, cut);
    }
    wb.frames++;
    wb.lost += f.lost;
    wb.lastFrame = {last_k: f.last_k, last_t: f.last_t, mode: f.mode};
    // sample-to-page latency of the newest and of the oldest sample in the frame
    const now = Date.now() / 1000;
    wb.latencies.push(now - f.wall);
    wb.latOldest.push(now - f.wall_first);
    if (wb.latencies.length > 5000) { wb.latencies.splice(0, 1000); wb.latOldest.splice(0, 1000); }
    dirty = true;
    requestDraw();
  }

  // ---------------------------------------------------------------- plots
  const sync = uPlot.sync("wb");
  let paused = false, trigger = null, cursorA = null;
  function plotOpts(title, series, unit) {
    return {
      title: title, width: plotWidth(), height: 170,
      scales: {x: {time: false}},
      series: [{label: "t (s)", value: (u, v) => v == null ? "-" : v.toFixed(3)}].concat(
        series.map(([label, stroke, dash]) => ({label: label, stroke: stroke, width: dash ? 1.5 : 1,
                                                dash: dash, value: (u, v) => v == null ? "-" :
                                                  v.toFixed(4)}))),
      axes: [{}, {label: unit, size: 60}],
      cursor: {sync: {key: sync.key}, drag: {x: true, y: false}},
      hooks: {setSelect: [(u) => { if (u.select.width > 0) setPaused(true); }],
              setCursor: [showCursor]},
    };
  }
  function plotWidth() { return Math.max(400, $("plot-pos").parentElement.clientWidth - 10); }
  const plots = [
    [new uPlot(plotOpts("position", [["r", "#e65100", [6, 4]], ["y", "#1565c0"]], "cm"), [[], [], []],
               $("plot-pos")), ["r", "y"]],
    [new uPlot(plotOpts("error e = r - y", [["e", "#c62828"]], "cm"), [[], []], $("plot-err")),
     ["e"]],
    [new uPlot(plotOpts("command", [["u (deviation)", "#2e7d32"]], "V"), [[], []],
               $("plot-u")), ["u"]],
    [new uPlot(plotOpts("velocity", [["velocity", "#6a1b9a"]], "cm/s"), [[], []],
               $("plot-vel")), ["vel"]],
  ];
  function windowS() {
    const w = parseFloat($("window").value);
    return isFinite(w) && w > 0 ? Math.min(w, 120) : 10;
  }
  // redraws per second at most (?fps=N, 1-60): each one costs the machine that shows the
  // page a few milliseconds of painting; a frame that comes sooner is drawn with the next
  const FPS = Math.min(60, Math.max(1, Number(new URLSearchParams(location.search).get("fps"))
                                      || DEFAULT_FPS));
  wb.fps = FPS;
  let drawPending = false, lastDraw = -1e9;
  function requestDraw() {        // one animation frame per change, none while idle
    if (drawPending) return;
    drawPending = true;
    const wait = lastDraw + 1000 / FPS - 2 - performance.now();
    if (wait > 0) setTimeout(() => requestAnimationFrame(redraw), wait);
    else requestAnimationFrame(redraw);
  }
  function redraw() {
    drawPending = false;
    if (!dirty || paused || X.length === 0) return;
    lastDraw = performance.now();
    dirty = false;
    const W = windowS(), tmax = X[X.length - 1];
    let lo = tmax - W;
    if (trigger && trigger.t !== null) {
      lo = trigger.t - 0.2 * W;
      if (tmax >= trigger.t + 0.8 * W) { $("trigstate").textContent =
        "triggered at t = " + trigger.t.toFixed(3) + " s"; trigger = null; setPaused(true); }
    }
    $("plot-vel").style.display = hasVel ? "" : "none";
    // only the window goes to the plots (one point before it, so the line enters from
    // the left edge): uPlot's cost grows with the points it is given, not the ones shown
    const i0 = Math.max(0, firstAtOrAfter(lo) - 1);
    const xs = X.slice(i0);
    for (const [p, chans] of plots) {
      p.setData([xs].concat(chans.map((c) => CH[c].slice(i0))), false);
      p.setScale("x", {min: lo, max: lo + W});
    }
    wb.xrange = [lo, lo + W];
    wb.redraws++;
  }
  wb.plots = plots.map((p) => p[0]);
  wb.paused = false;
  function setPaused(on) {
    paused = wb.paused = on;
    $("pause").textContent = on ? "Resume" : "Pause";
    if (!on) { dirty = true; requestDraw(); }
  }
  function checkTrigger(t, rmin, rmax) {
    if (trigger && trigger.t === null && trigger.armedAt !== undefined && lastR !== null &&
        rmin !== null &&
        (Math.abs(rmax - rmin) > 1e-9 || Math.abs(rmin - lastR) > 1e-9)) {
      trigger.t = t;
      $("trigstate").textContent = "trigger: reference changed at " + t.toFixed(3) + " s";
    }
    if (rmax !== null) lastR = rmax;
  }
  function showCursor(u) {
    const i = u.cursor.idx;
    if (i == null || X[i] === undefined) return;
    let text = "t " + X[i].toFixed(3) + " s  y " + fmt(CH.y[i]) + "  u " + fmt(CH.u[i]);
    if (cursorA) text += "   A\u2192cursor: \u0394t " + (X[i] - cursorA.t).toFixed(4) +
      " s  \u0394y " + fmt(CH.y[i] - cursorA.y);
    $("cursors").textContent = text;
  }
  function fmt(v) { return v === null || v === undefined || !isFinite(v) ? "-" : v.toFixed(4); }
  for (const [p] of plots) {
    p.over.addEventListener("click", () => {   // click: set cursor A at the pointer
      const i = p.cursor.idx;
      if (i != null && X[i] !== undefined) cursorA = {t: X[i], y: CH.y[i]};
    });
  }
  window.addEventListener("resize", () => {
    for (const [p] of plots) p.setSize({width: plotWidth(), height: 170});
    sendBucket();
  });
  $("pause").onclick = () => setPaused(!paused);
  $("live").onclick = () => { trigger = null; $("trigstate").textContent = ""; setPaused(false); };
  $("trigger").onclick = () => {
    trigger = {t: null, armedAt: X.length ? X[X.length - 1] : 0}; setPaused(false);
    $("trigstate").textContent = "armed: waiting for a reference change";
  };
  $("window").onchange = () => { dirty = true; requestDraw(); sendBucket(); };

  // ---------------------------------------------------------------- frames
  let ws = null;
  function bucketSeconds() { return windowS() / plotWidth(); }
  function sendBucket() {
    if (ws && ws.readyState === 1) ws.send(JSON.stringify({bucket: bucketSeconds()}));
  }
  function connect() {
    const proto = location.protocol === "https:" ? "wss://" : "ws://";
    ws = new WebSocket(proto + location.host + "/ws?token=" + encodeURIComponent(token) +
                       "&bucket=" + bucketSeconds());
    ws.onmessage = (ev) => {
      const f = JSON.parse(ev.data);
      if (f.type === "hello") {
        rate = f.rate_hz;
        if (f.mode === "scope") document.body.classList.add("scope-only");
      } else if (f.type === "frame") addFrame(f);
    };
    ws.onclose = () => { wb.connected = false; setTimeout(connect, 1000); };
    ws.onopen = () => { wb.connected = true; };
  }
  connect();

  // ---------------------------------------------------------------- state
  let gainsShown = null;
  async function refreshState() {
    const s = await api("/api/state");
    if (!s) return;
    wb.state = s;
    const m = $("mode");
    m.textContent = s.mode + (s.fault ? ": " + s.fault : "");
    m.className = "badge " + s.mode;
    const p99 = s.lateness_p99_us;
    $("figures").textContent = "t " + (s.t == null ? "-" : s.t.toFixed(2)) + " s  ticks " +
      s.ticks + "  missed " + s.missed + "  late p99 " +
      (p99 == null ? "-" : p99.toFixed(0)) + " us" + (s.link ? "  " + s.link : "") +
      "  frames " + wb.frames;
    $("safety").textContent = (s.mode === "estop" ? "E-STOP latched: press Reset. " : "") +
      "soft limits " + s.limits.y_min + " .. " + s.limits.y_max + " cm; valve " +
      s.limits.v_min + " .. " + s.limits.v_max + " V (safe " + s.safe_volts + " V)" +
      (s.fault ? "; fault: " + s.fault : "");
    $("rec-state").textContent = s.recording ? "recording " + s.recording : "";
    $("rec-toggle").textContent = s.recording ? "Stop recording" : "Record";
    editable = s.editable_gains || [];
    const key = JSON.stringify(s.controller);
    if (key !== gainsShown) { showGains(s.controller); gainsShown = key; }
  }
  let editable = [];
  function gainNames(c) {
    return ["kp", "ki", "kd", "n", "b", "c"].filter((g) => g in c && editable.includes(g));
  }
  function showGains(c) {
    const box = $("gains");
    box.innerHTML = "";
    $("ctrl-type").textContent = "(" + c.type + ")";
    const loops = c.type === "cascade" ? ["outer", "inner"] : c.type === "pid" ? [""] : [];
    for (const loop of loops) {
      const src = loop ? c[loop] : c;
      for (const g of gainNames(src)) {
        const lab = document.createElement("label");
        const id = "gain-" + (loop ? loop + "-" : "") + g;
        lab.innerHTML = (loop ? loop + " " : "") + g + " <input id='" + id + "' type='number'" +
          " step='any' data-loop='" + loop + "' data-gain='" + g + "'>";
        box.appendChild(lab);
        $(id).value = src[g] === null ? "" : src[g];
        $(id).dataset.orig = $(id).value;
      }
    }
    $("apply-gains").disabled = loops.length === 0;
  }
  $("apply-gains").onclick = () => {
    const body = {};
    for (const inp of $("gains").querySelectorAll("input")) {
      if (inp.value === inp.dataset.orig) continue;
      const v = Number(inp.value);
      if (inp.value.trim() === "") { showError(inp.id.slice(5) + ": expected a number"); return; }
      if (inp.dataset.loop) { (body[inp.dataset.loop] = body[inp.dataset.loop] || {})
        [inp.dataset.gain] = v; } else body[inp.dataset.gain] = v;
    }
    if (Object.keys(body).length === 0) { showError("no gain changed"); return; }
    command("gains", body);
  };
  $("estop").onclick = () => command("estop");
  $("reset").onclick = () => command("reset");
  $("setpoint-go").onclick = () => command("setpoint", {r: Number($("setpoint").value)});
  $("profile-start").onclick = () => command("profile", {name: $("profile").value,
                                                         duration: Number($("duration").value)});
  $("profile-stop").onclick = () => command("stop");
  $("ctrl-load").onclick = () => command("controller", {file: $("ctrl-file").value});
  $("rec-toggle").onclick = async () => {
    const on = !(wb.state && wb.state.recording);
    const r = await command("record", on ? {on: true, format: $("rec-format").value} : {on: false});
    if (r) refreshRecordings();
  };

  async function refreshFiles() {
    const f = await api("/api/files");
    if (!f) return;
    const prof = $("profile"), keep = prof.value;
    prof.innerHTML = "";
    for (const n of ["step", "ramp", "speed", "multi-speed"].concat(f.references)) {
      const o = document.createElement("option"); o.textContent = n; prof.appendChild(o);
    }
    if (keep) prof.value = keep;
    const cf = $("ctrl-file"), keepc = cf.value;
    cf.innerHTML = "";
    for (const n of f.controllers) {
      const o = document.createElement("option"); o.textContent = n; cf.appendChild(o);
    }
    if (keepc) cf.value = keepc;
  }
  async function refreshRecordings() {
    const r = await api("/api/recordings");
    if (!r) return;
    const tb = $("recordings").querySelector("tbody");
    tb.innerHTML = "";
    for (const rec of r.recordings) {
      const tr = document.createElement("tr");
      const y = (rec.tracking && rec.tracking.y) || {}, e = (rec.tracking && rec.tracking.abs_e) || {};
      const a = "<a href='recordings/" + encodeURIComponent(rec.log) + "?token=" +
        encodeURIComponent(token) + "' download>" + rec.log + "</a>";
      tr.innerHTML = "<td>" + a + "</td>" + [rec.duration_s, y.min, y.max, y.mean, y.std, e.mean,
        e.std].map((v) => "<td>" + (v == null ? "-" : Number(v).toPrecision(4)) + "</td>").join("");
      tb.appendChild(tr);
    }
  }
  refreshState();
  refreshFiles();
  refreshRecordings();
  setInterval(refreshState, 500);
  setInterval(refreshFiles, 5000);
  setInterval(refreshRecordings, 3000);
})();
