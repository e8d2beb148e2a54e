// gcs-guidance live page: one WebSocket (/ws) carrying {"topic", "payload"} JSON messages
// (schema: docs/live-view.md in the repository). Plain SVG, no build step, no network but
// the service that served this page.
"use strict";

(function () {
  const SVGNS = "http://www.w3.org/2000/svg";
  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.search);
  const token = params.get("token");

  const data = {
    hello: null, geometry: null, mission: null, obstacles: [], state: null, plan: null,
    polar: null, track: [], events: [], avoidanceEnabled: null, connected: false,
    messages: 0, selected: null,
  };
  // Local map extent in metres (north/east), grown to fit, never shrunk (no jumping view).
  const bounds = { minN: Infinity, maxN: -Infinity, minE: Infinity, maxE: -Infinity };
  let ws = null;
  let dirty = true;

  // ---- connection -----------------------------------------------------------------------
  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const q = token ? "?token=" + encodeURIComponent(token) : "";
    ws = new WebSocket(proto + "//" + location.host + "/ws" + q);
    ws.onopen = () => { data.connected = true; setConn("live", "ok"); };
    ws.onclose = () => {
      data.connected = false;
      setConn("disconnected", "bad");
      setTimeout(connect, 1000);
    };
    ws.onmessage = (ev) => {
      let msg;
      try { msg = JSON.parse(ev.data); } catch (e) { return; }
      data.messages += 1;
      const fn = handlers[msg.topic];
      if (fn) fn(msg.payload);
      dirty = true;
    };
  }

  function setConn(text, cls) {
    $("conn").textContent = text;
    $("chip-conn").className = "chip " + cls;
    document.body.dataset.connected = data.connected ? "yes" : "no";
  }

  function send(topic, payload) {
    if (!ws || ws.readyState !== WebSocket.OPEN) { hint("not connected"); return false; }
    ws.send(JSON.stringify({ topic: topic, payload: payload }));
    window.gcs.sent += 1;
    return true;
  }

  // ---- incoming -------------------------------------------------------------------------
  const handlers = {
    hello(p) {
      data.hello = p;
      data.avoidanceEnabled = p.avoidance_enabled;
      $("scenario").textContent = p.scenario + " · " + p.command + " · v" + p.version;
      const c = p.controls;
      document.body.dataset.controls = c.allowed ? "on" : "off";
      const ro = $("readonly");
      ro.hidden = c.allowed;
      ro.textContent = c.allowed ? "" : c.reason;
      for (const el of document.querySelectorAll("#toolbar input, #toolbar button")) {
        el.disabled = !c.allowed;
      }
    },
    geometry(p) { data.geometry = p; buildCells(); },
    mission(p) { data.mission = p; },
    obstacles(p) { data.obstacles = p.obstacles || []; renderObstacleList(); },
    track(p) { data.track = (p.track_ned_m || []).map((r) => [r[1], r[2]]); },
    state(p) {
      data.state = p;
      if (p.pos_ned_m) {
        const last = data.track[data.track.length - 1];
        const [n, e] = p.pos_ned_m;
        if (!last || Math.hypot(last[0] - n, last[1] - e) > 1.0) data.track.push([n, e]);
        if (data.track.length > 20000) data.track.splice(0, data.track.length - 20000);
      }
    },
    plan(p) { data.plan = p; },
    polar(p) { data.polar = p; },
    events(p) { addEvent(p); },
  };

  // ---- helpers --------------------------------------------------------------------------
  function el(tag, attrs, parent) {
    const node = document.createElementNS(SVGNS, tag);
    for (const k in attrs) node.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(node);
    return node;
  }
  const fmt = (v, d) => (v === null || v === undefined ? "-" : Number(v).toFixed(d));
  const pts = (list) => list.map((p) => p[0].toFixed(1) + "," + p[1].toFixed(1)).join(" ");
  function hint(text) {
    $("hint").textContent = text || "";
    if (text && window.gcs) window.gcs.hints.push(text); // what the page told the operator, for tests
  }
  function grow(n, e, pad) {
    bounds.minN = Math.min(bounds.minN, n - pad); bounds.maxN = Math.max(bounds.maxN, n + pad);
    bounds.minE = Math.min(bounds.minE, e - pad); bounds.maxE = Math.max(bounds.maxE, e + pad);
  }
  function obstacleRadius(o) {
    return o.kind === "box" ? 0.5 * Math.hypot(o.size_m[0], o.size_m[1]) : o.radius_m;
  }
  function boxCorners(o) {
    const yaw = ((o.yaw_deg || 0) * Math.PI) / 180, c = Math.cos(yaw), s = Math.sin(yaw);
    const hx = o.size_m[0] / 2, hy = o.size_m[1] / 2;
    return [[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]].map(([x, y]) =>
      [o.center_ne[0] + c * x - s * y, o.center_ne[1] + s * x + c * y]);
  }

  // ---- local map (x = east, y = -north, metres) -----------------------------------------
  const map = $("map");
  const CLICK_SLOP_PX = 6; // a press that moves further than this is a drag, not a click
  function mapScale() {
    // metres per screen pixel of the current viewBox
    const box = map.getBoundingClientRect();
    const w = bounds.maxE - bounds.minE, h = bounds.maxN - bounds.minN;
    return Math.max(w / Math.max(box.width, 1), h / Math.max(box.height, 1));
  }
  function fitBounds() {
    for (const w of (data.mission && data.mission.waypoints) || []) grow(w.ned_m[0], w.ned_m[1], 60);
    for (const o of data.obstacles) grow(o.center_ne[0], o.center_ne[1], obstacleRadius(o) + 30);
    for (const p of data.track) grow(p[0], p[1], 60);
    if (data.state && data.state.pos_ned_m) grow(data.state.pos_ned_m[0], data.state.pos_ned_m[1], 120);
    if (!isFinite(bounds.minN)) grow(0, 0, 150);
    // at least 300 m across, centred
    for (const [lo, hi] of [["minN", "maxN"], ["minE", "maxE"]]) {
      const span = bounds[hi] - bounds[lo];
      if (span < 300) { bounds[lo] -= (300 - span) / 2; bounds[hi] += (300 - span) / 2; }
    }
    map.setAttribute("viewBox", [bounds.minE, -bounds.maxN, bounds.maxE - bounds.minE,
      bounds.maxN - bounds.minN].map((v) => v.toFixed(1)).join(" "));
  }

  let gridKey = "";
  function drawGrid(k) {
    const step = niceStep(100 * k);
    const key = [bounds.minN, bounds.maxN, bounds.minE, bounds.maxE, step, k.toFixed(3)].join();
    if (key === gridKey) return;
    gridKey = key;
    const g = $("grid");
    g.replaceChildren();
    const fs = 10 * k;
    for (let e = Math.ceil(bounds.minE / step) * step; e <= bounds.maxE; e += step) {
      el("line", { x1: e, x2: e, y1: -bounds.maxN, y2: -bounds.minN }, g);
      el("text", { x: e + 3 * k, y: -bounds.minN - 4 * k, "font-size": fs }, g).textContent = "E " + e;
    }
    for (let n = Math.ceil(bounds.minN / step) * step; n <= bounds.maxN; n += step) {
      el("line", { x1: bounds.minE, x2: bounds.maxE, y1: -n, y2: -n }, g);
      el("text", { x: bounds.minE + 3 * k, y: -n - 3 * k, "font-size": fs }, g).textContent = "N " + n;
    }
    $("scale").textContent = "grid " + step + " m · north up";
  }
  function niceStep(raw) {
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
    return 10 * p;
  }

  // Shapes are rebuilt only when what they show changes (state arrives at 10 Hz): no work
  // wasted, and the shape under the pointer stays the one the operator pressed.
  let obstaclesKey = "";
  function drawObstacles(k) {
    const key = JSON.stringify([data.obstacles, data.selected, k.toFixed(4)]);
    if (key === obstaclesKey) return;
    obstaclesKey = key;
    const g = $("obstacles");
    g.replaceChildren();
    for (const o of data.obstacles) {
      let shape;
      if (o.kind === "box") {
        shape = el("polygon", { points: pts(boxCorners(o).map(([n, e]) => [e, -n])) }, g);
      } else {
        shape = el("circle", { cx: o.center_ne[1], cy: -o.center_ne[0], r: o.radius_m }, g);
      }
      shape.setAttribute("class", "obstacle" + (data.selected === o.id ? " selected" : ""));
      shape.dataset.id = o.id;
      const label = el("text", {
        x: o.center_ne[1], y: -o.center_ne[0] - Math.max(obstacleRadius(o), 4) - 8 * k,
        "font-size": 11 * k, class: "obstacle-label", id: "label-" + o.id,
      }, g);
      label.textContent = o.id;
    }
  }

  let waypointsKey = "";
  function drawMission(k) {
    const wps = (data.mission && data.mission.waypoints) || [];
    const line = wps.map((w) => [w.ned_m[1], -w.ned_m[0]]);
    if (data.track.length && line.length) line.unshift([data.track[0][1], -data.track[0][0]]);
    $("mission").setAttribute("points", pts(line));
    const target = data.state ? data.state.mission_seq : data.mission && data.mission.target_seq;
    const key = JSON.stringify([wps, target, k.toFixed(4)]);
    if (key === waypointsKey) return;
    waypointsKey = key;
    const g = $("waypoints");
    g.replaceChildren();
    for (const w of wps) {
      el("circle", {
        cx: w.ned_m[1], cy: -w.ned_m[0], r: 5 * k,
        class: "waypoint" + (w.seq === target ? " target" : ""),
      }, g);
      el("text", {
        x: w.ned_m[1] + 7 * k, y: -w.ned_m[0] - 6 * k, "font-size": 11 * k, class: "waypoint-label",
      }, g).textContent = "WP" + w.seq;
    }
  }

  function drawMap() {
    fitBounds();
    const k = mapScale();
    drawGrid(k);
    drawObstacles(k);
    drawMission(k);
    $("track").setAttribute("points", pts(data.track.map(([n, e]) => [e, -n])));
    // The service sends a plan only when it changes beyond its first point (the vehicle):
    // an unchanged plan runs from where the vehicle is now.
    const plan = data.plan && data.plan.status === "ok" ? data.plan.path_ned_m.slice() : [];
    if (plan.length && data.state && data.state.pos_ned_m) plan[0] = data.state.pos_ned_m;
    $("plan").setAttribute("points", pts(plan.map((p) => [p[1], -p[0]])));
    const veh = $("vehicle");
    const s = data.state;
    if (s && s.pos_ned_m) {
      veh.setAttribute("transform", `translate(${s.pos_ned_m[1].toFixed(2)},${(-s.pos_ned_m[0]).toFixed(2)})` +
        ` rotate(${(s.yaw_deg || 0).toFixed(1)}) scale(${(1.1 * k).toFixed(4)})`);
      veh.style.display = "";
    } else {
      veh.style.display = "none";
    }
  }

  // ---- body-frame polar map (screen x = y_body to the right, screen y = -x_body) ----------
  const polar = $("polar");
  const P = (r, bDeg) => {
    const b = (bDeg * Math.PI) / 180;
    return [r * Math.sin(b), -r * Math.cos(b)];
  };
  const B = (xy) => [xy[1], -xy[0]]; // body (x ahead, y right) -> screen
  let cellNodes = [];
  function buildCells() {
    const g = $("cells");
    g.replaceChildren();
    cellNodes = [];
    for (const [lv, r0, r1, b0, b1] of data.geometry.cells) {
      const large = b1 - b0 > 180 ? 1 : 0;
      const a = P(r1, b0), b = P(r1, b1), c = P(r0, b1), d = P(r0, b0);
      const path = `M${a[0].toFixed(2)},${a[1].toFixed(2)} A${r1},${r1} 0 ${large} 1 ${b[0].toFixed(2)},${b[1].toFixed(2)}` +
        ` L${c[0].toFixed(2)},${c[1].toFixed(2)}` +
        (r0 > 0 ? ` A${r0},${r0} 0 ${large} 0 ${d[0].toFixed(2)},${d[1].toFixed(2)}` : "") + " Z";
      cellNodes.push(el("path", { d: path, class: "cell l" + lv }, g));
    }
    setPolarView();
  }
  let occupiedNow = [];
  function setPolarView() {
    if (!data.geometry) return;
    const z = Number($("zoom").value) || data.geometry.radius_m;
    const r = z * 1.04;
    polar.setAttribute("viewBox", `${-r} ${-r} ${2 * r} ${2 * r}`);
    $("polar-clip-circle").setAttribute("r", Math.min(z, data.geometry.radius_m));
  }
  function drawPolar() {
    const p = data.polar;
    if (!data.geometry) return;
    const box = polar.getBoundingClientRect();
    const vb = polar.viewBox.baseVal;
    const k = vb && vb.width ? vb.width / Math.max(box.width, 1) : 1;
    for (const i of occupiedNow) if (cellNodes[i]) cellNodes[i].classList.remove("occ");
    occupiedNow = p ? p.occupied : [];
    for (const i of occupiedNow) if (cellNodes[i]) cellNodes[i].classList.add("occ");
    const g = $("polar-tracked");
    g.replaceChildren();
    for (const ob of (p && p.obstacles) || []) {
      for (const q of ob.points_xy_m) {
        const [x, y] = B(q);
        el("circle", { cx: x, cy: y, r: 1.6 * k, class: "tracked-pt" }, g);
      }
      const [cx, cy] = B(ob.centroid_xy_m);
      const e = ob.ellipse;
      if (e.major_m !== null) {
        el("ellipse", {
          rx: Math.max(e.major_m, 0.5), ry: Math.max(e.minor_m, 0.5), class: "ellipse",
          transform: `translate(${cx.toFixed(2)},${cy.toFixed(2)}) rotate(${(e.angle_deg - 90).toFixed(1)})`,
        }, g);
      }
    }
    $("raw-path").setAttribute("points", pts(((p && p.raw_path_xy_m) || []).map(B)));
    $("smoothed-path").setAttribute("points", pts(((p && p.smoothed_path_xy_m) || []).map(B)));
    const goal = $("goal");
    goal.replaceChildren();
    if (p && p.goal_xy_m) {
      let [gx, gy] = p.goal_xy_m;
      const r = Math.hypot(gx, gy), R = data.geometry.radius_m;
      if (r > R) { gx *= R / r; gy *= R / r; }
      const [x, y] = B([gx, gy]);
      const s = 8 * k;
      el("path", { d: `M${x - s},${y} H${x + s} M${x},${y - s} V${y + s}` }, goal);
    }
    const s = 7 * k;
    $("mav").setAttribute("d", `M0,${-1.6 * s} L${s},${s} L0,${0.5 * s} L${-s},${s} Z`);
  }

  // ---- header chips -----------------------------------------------------------------------
  function drawChips() {
    const s = data.state || {};
    $("link").textContent = s.link || "-";
    $("chip-link").className = "chip " + (s.link === "ok" ? "ok" : s.link ? "bad" : "");
    $("mode").textContent = s.mode || "-";
    $("avoidance").textContent = s.avoidance || "-";
    document.body.dataset.avoidance = s.avoidance || "";
    $("chip-avoid").className = "chip " + ({ avoiding: "bad", rejoining: "warn", monitor: "ok" }[s.avoidance] || "");
    $("time").textContent = fmt(s.time_boot_s, 1);
    $("airspeed").textContent = fmt(s.airspeed_mps, 1);
    $("alt").textContent = fmt(s.alt_amsl_m, 0);
    const ms = data.polar ? data.polar.engine_ms : data.plan ? data.plan.engine_ms : null;
    $("planning").textContent = fmt(ms, 1);
    $("tracked").textContent = data.polar ? data.polar.obstacles.length : "-";
    $("occupied").textContent = data.polar ? data.polar.occupied.length : "-";
    const btn = $("avoid-toggle");
    const on = data.avoidanceEnabled;
    btn.textContent = on === false ? "avoidance OFF" : on ? "avoidance ON" : "avoidance ?";
    btn.title = on === false ? "turn avoidance on" : on ? "turn avoidance off" : "";
    btn.className = on === false ? "off" : on ? "on" : "";
  }

  // ---- events and the log -----------------------------------------------------------------
  const LOG_MAX = 300;
  function addEvent(p) {
    data.events.push(p);
    if (data.events.length > LOG_MAX) data.events.shift();
    if (p.type === "avoidance") data.avoidanceEnabled = !!p.enabled;
    if (p.type === "injection_applied" || p.type === "injection_rejected" ||
        p.type === "control_applied" || p.type === "control_rejected" || p.type === "command_rejected") {
      hint(describe(p).text);
    }
    const li = document.createElement("li");
    const d = describe(p);
    li.className = d.cls;
    li.dataset.type = p.type;
    const t = document.createElement("span");
    t.className = "t";
    t.textContent = p.time_boot_s !== null && p.time_boot_s !== undefined ? Number(p.time_boot_s).toFixed(1) + " s" : "";
    li.appendChild(t);
    if (d.html) {
      const body = document.createElement("span");
      body.innerHTML = d.html;
      li.appendChild(body);
    } else {
      li.appendChild(document.createTextNode(d.text));
    }
    const log = $("log");
    log.insertBefore(li, log.firstChild);
    while (log.children.length > LOG_MAX) log.removeChild(log.lastChild);
  }
  const esc = (s) => String(s === null || s === undefined ? "" : s)
    .replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));
  function describe(p) {
    switch (p.type) {
      case "avoidance_state":
        return {
          cls: "transition",
          text: `${p.old} → ${p.new}: ${p.reason}`,
          html: `${esc(p.old)} → <span class="to-${esc(p.new)}">${esc(p.new)}</span> <span class="reason">${esc(p.reason)}</span>`,
        };
      case "mode": return { cls: "", text: `mode ${p.old || "?"} → ${p.new}` };
      case "link": case "link_lost": return { cls: p.type === "link_lost" ? "rejected" : "", text: `link ${p.state}: ${p.reason || ""}` };
      case "avoidance": return { cls: "applied", text: `avoidance ${p.enabled ? "enabled" : "disabled"}` };
      case "injection_applied": return { cls: "applied", text: `obstacle ${p.op} ${p.id || ""} applied (${p.obstacles} obstacles)` };
      case "injection_rejected": return { cls: "rejected", text: `obstacle ${p.id || ""} rejected: ${p.reason}` };
      case "control_applied": return { cls: "applied", text: `control applied: avoidance ${p.avoidance}` };
      case "control_rejected": return { cls: "rejected", text: `control rejected: ${p.reason}` };
      case "command_rejected": return { cls: "rejected", text: `${p.topic || "command"} refused: ${p.reason}` };
      default: {
        const rest = Object.assign({}, p);
        delete rest.type; delete rest.time_boot_s; delete rest.wall_s;
        return { cls: "", text: `${p.type} ${JSON.stringify(rest)}` };
      }
    }
  }

  function renderObstacleList() {
    const ul = $("obstacle-list");
    ul.replaceChildren();
    for (const o of data.obstacles) {
      const li = document.createElement("li");
      li.dataset.id = o.id;
      const size = o.kind === "box" ? `${o.size_m[0]}×${o.size_m[1]}` : `r ${o.radius_m}`;
      li.appendChild(document.createTextNode(`${o.id} ${o.kind} ${size} m `));
      const x = document.createElement("button");
      x.type = "button";
      x.title = "remove " + o.id;
      x.textContent = "×";
      x.disabled = !(data.hello && data.hello.controls.allowed);
      x.addEventListener("click", () => removeObstacle(o.id));
      li.appendChild(x);
      ul.appendChild(li);
    }
    if (!data.obstacles.length) {
      const li = document.createElement("li");
      li.textContent = "none";
      ul.appendChild(li);
    }
  }

  // ---- controls -----------------------------------------------------------------------------
  const tool = () => document.querySelector("input[name=tool]:checked").value;
  function controlsAllowed() {
    if (data.hello && data.hello.controls.allowed) return true;
    hint(data.hello ? data.hello.controls.reason : "not connected");
    return false;
  }
  function newId() {
    const ids = new Set(data.obstacles.map((o) => o.id));
    let i = 1;
    while (ids.has("W" + i)) i += 1;
    return "W" + i;
  }
  function toWorld(ev) {
    const pt = map.createSVGPoint();
    pt.x = ev.clientX; pt.y = ev.clientY;
    const w = pt.matrixTransform(map.getScreenCTM().inverse());
    return [-w.y, w.x]; // north, east
  }
  function obstacleAt(n, e, id, kind, size, height) {
    const o = { id: id, kind: kind, center_ne: [round1(n), round1(e)], height_m: height };
    if (kind === "box") o.size_m = [size, size]; else o.radius_m = size / 2;
    return o;
  }
  const round1 = (v) => Math.round(v * 10) / 10;
  function removeObstacle(id) {
    if (!controlsAllowed()) return;
    if (send("obstacles/remove", { op: "remove", id: id })) hint("removing " + id + "…");
    if (data.selected === id) data.selected = null;
  }
  function obstacleClicked(o) {
    const t = tool();
    if (t === "remove") { removeObstacle(o.id); return; }
    if (t === "move") { data.selected = data.selected === o.id ? null : o.id; dirty = true;
      hint(data.selected ? `click where ${o.id} goes` : ""); return; }
  }
  // A map click is a press and a release of the primary button, close together, both read on
  // the map itself rather than as a DOM "click": Chromium fires no click when the element
  // pressed (a grid line, an obstacle) is replaced before the release, and the page rebuilds
  // them whenever the view's scale changes, so on a busy machine a click could be lost.
  let press = null;
  map.addEventListener("pointerdown", (ev) => {
    press = null;
    if (!ev.isPrimary || ev.button !== 0) return;
    const shape = ev.target.closest ? ev.target.closest(".obstacle") : null;
    press = { pointer: ev.pointerId, x: ev.clientX, y: ev.clientY, obstacle: shape ? shape.dataset.id : null };
  });
  map.addEventListener("pointercancel", () => { press = null; });
  map.addEventListener("pointerup", (ev) => {
    const p = press;
    press = null;
    if (!p || ev.pointerId !== p.pointer || Math.hypot(ev.clientX - p.x, ev.clientY - p.y) > CLICK_SLOP_PX) return;
    mapClicked(ev, p.obstacle);
  });
  function mapClicked(ev, obstacleId) {
    const t = tool();
    // Adding over an obstacle adds; move and remove pick the obstacle pressed.
    const picked = data.obstacles.find((o) => o.id === obstacleId);
    if (picked && (t === "move" || t === "remove")) { obstacleClicked(picked); return; }
    if (t === "view" || !controlsAllowed()) return;
    const [n, e] = toWorld(ev);
    if (t === "box" || t === "cylinder") {
      const size = Number($("size").value), height = Number($("height").value);
      const o = obstacleAt(n, e, newId(), t, size, height);
      if (send("obstacles/add", Object.assign({ op: "add" }, o))) hint(`adding ${o.id} at N ${o.center_ne[0]} E ${o.center_ne[1]}…`);
    } else if (t === "move") {
      if (!data.selected) { hint("click an obstacle first"); return; }
      if (send("obstacles/add", { op: "move", id: data.selected, center_ne: [round1(n), round1(e)] })) {
        hint(`moving ${data.selected}…`);
      }
      data.selected = null;
    }
  }
  map.addEventListener("mousemove", (ev) => {
    const g = $("ghost");
    g.replaceChildren();
    const t = tool();
    if (t !== "box" && t !== "cylinder") return;
    const [n, e] = toWorld(ev);
    const size = Number($("size").value) || 1;
    if (t === "box") el("rect", { x: e - size / 2, y: -n - size / 2, width: size, height: size }, g);
    else el("circle", { cx: e, cy: -n, r: size / 2 }, g);
  });
  map.addEventListener("mouseleave", () => $("ghost").replaceChildren());
  for (const r of document.querySelectorAll("input[name=tool]")) {
    r.addEventListener("change", () => {
      const t = tool();
      document.body.className = t === "view" ? "" : t === "box" || t === "cylinder" ? "tool-add" : "tool-" + t;
      data.selected = null; dirty = true;
      hint({ box: "click the map to add a box", cylinder: "click the map to add a cylinder",
        move: "click an obstacle, then where it goes", remove: "click an obstacle to remove it" }[t] || "");
    });
  }
  $("avoid-toggle").addEventListener("click", () => {
    if (!controlsAllowed()) return;
    send("control", { avoidance: data.avoidanceEnabled === false ? "on" : "off" });
  });
  $("zoom").addEventListener("change", () => { setPolarView(); dirty = true; });
  window.addEventListener("resize", () => { gridKey = ""; dirty = true; });

  // ---- drawing loop -------------------------------------------------------------------------
  function frame() {
    if (dirty) {
      dirty = false;
      try { drawMap(); drawPolar(); drawChips(); } catch (e) { console.error(e); }
      window.gcs.frames += 1;
      window.gcs.drawnTime = data.state && data.state.time_boot_s !== undefined ? data.state.time_boot_s : null;
    }
    requestAnimationFrame(frame);
  }

  // For tests and the curious: the data the page draws, and where a map point is on screen.
  window.gcs = {
    data: data,
    frames: 0,
    hints: [], // every hint shown, oldest first
    sent: 0, // commands sent on the WebSocket
    drawnTime: null, // vehicle time (s) of the state last drawn
    toClient(north, east) {
      const pt = map.createSVGPoint();
      pt.x = east; pt.y = -north;
      const s = pt.matrixTransform(map.getScreenCTM());
      return { x: s.x, y: s.y };
    },
  };
  connect();
  requestAnimationFrame(frame);
})();
