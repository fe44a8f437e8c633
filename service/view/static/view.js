// zenloc view: one WebSocket (/ws), one canvas. Plain JS, no build step.
// What the page draws of each robot is mirrored in <ul id="drawn"> (data-x, data-y, data-theta,
// data-stamp, data-drawn), and window.zenlocView.worldToCanvas(x, y) maps a point of the
// focused robot's map to canvas pixels (tests read both).
"use strict";
(function () {
  const CHI2_95 = 5.991464547107979;   // 2 degrees of freedom, 95 %
  const TRAIL_STEP = 0.02, TRAIL_MAX = 20000;
  const robots = new Map();            // name -> {pose, trail: [x, y, ...], map, img, loops, row, li, dirty}
  const canvas = document.getElementById("map");
  const ctx = canvas.getContext("2d");
  const picker = document.getElementById("picker");
  const filter = document.getElementById("filter");
  const allBox = document.getElementById("all");
  const drawnList = document.getElementById("drawn");
  const tbody = document.querySelector("#status tbody");
  const view = { cx: 0, cy: 0, scale: 40, fitted: false, user: false };   // user: panned or zoomed
  let focus = null, needDraw = true, frames = 0;

  function robot(name) {
    let r = robots.get(name);
    if (!r) {
      r = { name, pose: null, trail: [], map: null, img: null, loops: [], row: null, li: null, dirty: true };
      robots.set(name, r);
      r.li = document.createElement("li");
      r.li.dataset.robot = name;
      drawnList.appendChild(r.li);
      refreshPicker();
      if (focus === null) setFocus(name);
    }
    return r;
  }

  // -- the picker (large fleets: a filter box over a list) -----------------------------------
  function refreshPicker() {
    const f = filter.value.trim().toLowerCase();
    const names = [...robots.keys()].sort().filter(n => !f || n.toLowerCase().includes(f));
    picker.innerHTML = "";
    for (const n of names) {
      const o = document.createElement("option");
      o.value = o.textContent = n;
      if (n === focus) o.selected = true;
      picker.appendChild(o);
    }
  }
  function setFocus(name) {
    focus = name;
    view.fitted = view.user = false;
    document.getElementById("focus-name").textContent = name;
    for (const r of robots.values()) if (r.row) r.row.classList.toggle("focus", r.name === name);
    fit();
    needDraw = true;
  }
  picker.addEventListener("change", () => setFocus(picker.value));
  filter.addEventListener("input", refreshPicker);
  allBox.addEventListener("change", () => { needDraw = true; });
  document.getElementById("fit").addEventListener("click", () => { view.fitted = view.user = false; fit(); needDraw = true; });

  // -- view transform, pan and zoom -----------------------------------------------------------
  function worldToCanvas(x, y) {
    return [canvas.width / 2 + (x - view.cx) * view.scale, canvas.height / 2 - (y - view.cy) * view.scale];
  }
  function canvasToWorld(px, py) {
    return [view.cx + (px - canvas.width / 2) / view.scale, view.cy - (py - canvas.height / 2) / view.scale];
  }
  function fit() {
    const r = robots.get(focus);
    if (!r) return;
    let box = null;
    if (r.map) {
      const m = r.map;
      box = [m.origin[0], m.origin[1], m.origin[0] + m.width * m.resolution, m.origin[1] + m.height * m.resolution];
    } else if (r.pose) {
      box = [r.pose[0] - 5, r.pose[1] - 5, r.pose[0] + 5, r.pose[1] + 5];
    }
    if (!box) return;
    view.cx = (box[0] + box[2]) / 2;
    view.cy = (box[1] + box[3]) / 2;
    view.scale = Math.min(canvas.width / Math.max(box[2] - box[0], 1e-3), canvas.height / Math.max(box[3] - box[1], 1e-3)) * 0.95;
    view.fitted = !!r.map;
    canvas.dataset.scale = view.scale;
  }
  let drag = null;
  canvas.addEventListener("mousedown", e => { drag = [e.offsetX, e.offsetY, view.cx, view.cy]; canvas.style.cursor = "grabbing"; });
  window.addEventListener("mouseup", () => { drag = null; canvas.style.cursor = "grab"; });
  canvas.addEventListener("mousemove", e => {
    if (!drag) return;
    view.cx = drag[2] - (e.offsetX - drag[0]) / view.scale;
    view.cy = drag[3] + (e.offsetY - drag[1]) / view.scale;
    view.fitted = view.user = true;
    needDraw = true;
  });
  canvas.addEventListener("wheel", e => {
    e.preventDefault();
    const [wx, wy] = canvasToWorld(e.offsetX, e.offsetY);
    const k = Math.exp(-e.deltaY * 0.0015);
    view.scale = Math.min(Math.max(view.scale * k, 0.5), 5000);
    view.cx = wx - (e.offsetX - canvas.width / 2) / view.scale;
    view.cy = wy + (e.offsetY - canvas.height / 2) / view.scale;
    view.fitted = view.user = true;
    canvas.dataset.scale = view.scale;
    needDraw = true;
  }, { passive: false });
  function resize() {
    const w = Math.max(100, canvas.clientWidth), h = Math.max(100, canvas.clientHeight);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; needDraw = true; }
  }
  window.addEventListener("resize", resize);

  // -- drawing ----------------------------------------------------------------------------------
  function drawRobot(r, main) {
    const p = r.pose;
    if (!p) return;
    const [x, y, th, cxx, cxy, cyy] = p;
    // the recent trajectory
    if (r.trail.length >= 4) {
      ctx.strokeStyle = main ? "rgba(80,170,255,0.9)" : "rgba(180,180,180,0.6)";
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      for (let i = 0; i < r.trail.length; i += 2) {
        const [px, py] = worldToCanvas(r.trail[i], r.trail[i + 1]);
        if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
      }
      ctx.stroke();
    }
    // the 95 % covariance ellipse of the position
    const tr = cxx + cyy, det = cxx * cyy - cxy * cxy;
    const d = Math.sqrt(Math.max(tr * tr / 4 - det, 0));
    const l1 = Math.max(tr / 2 + d, 0), l2 = Math.max(tr / 2 - d, 0);
    const ang = Math.abs(cxy) > 1e-15 ? Math.atan2(l1 - cxx, cxy) : (cxx >= cyy ? 0 : Math.PI / 2);
    const [px, py] = worldToCanvas(x, y);
    ctx.strokeStyle = "rgba(255,200,40,0.95)";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.ellipse(px, py, Math.max(Math.sqrt(CHI2_95 * l1) * view.scale, 0.5), Math.max(Math.sqrt(CHI2_95 * l2) * view.scale, 0.5), -ang, 0, 2 * Math.PI);
    ctx.stroke();
    // the robot: a triangle pointing along theta
    const s = Math.max(6, 0.3 * view.scale);
    ctx.fillStyle = main ? "#ff5a36" : "#c0c0c0";
    ctx.beginPath();
    ctx.moveTo(px + s * Math.cos(th), py - s * Math.sin(th));
    ctx.lineTo(px + 0.6 * s * Math.cos(th + 2.4), py - 0.6 * s * Math.sin(th + 2.4));
    ctx.lineTo(px + 0.6 * s * Math.cos(th - 2.4), py - 0.6 * s * Math.sin(th - 2.4));
    ctx.closePath();
    ctx.fill();
  }
  function draw() {
    resize();
    if (!view.fitted) fit();
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = "#2a2c2e";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const r = robots.get(focus);
    if (r && r.img && r.map) {
      const m = r.map;
      const [left, top] = worldToCanvas(m.origin[0], m.origin[1] + m.height * m.resolution);
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(r.img, left, top, m.width * m.resolution * view.scale, m.height * m.resolution * view.scale);
    }
    if (r && r.loops.length) {
      ctx.strokeStyle = "rgba(60,220,120,0.55)";
      ctx.lineWidth = 1;
      ctx.beginPath();
      for (let i = 0; i + 3 < r.loops.length; i += 4) {
        const [ax, ay] = worldToCanvas(r.loops[i], r.loops[i + 1]);
        const [bx, by] = worldToCanvas(r.loops[i + 2], r.loops[i + 3]);
        ctx.moveTo(ax, ay);
        ctx.lineTo(bx, by);
      }
      ctx.stroke();
    }
    const shown = allBox.checked ? [...robots.values()] : (r ? [r] : []);
    for (const o of shown) if (o !== r) drawRobot(o, false);
    if (r) drawRobot(r, true);
    // mirror what is drawn in the DOM
    for (const o of robots.values()) {
      const isDrawn = shown.includes(o) && !!o.pose;
      if (!o.dirty && o.li.dataset.drawn === String(isDrawn)) continue;
      if (o.pose) {
        o.li.dataset.x = o.pose[0];
        o.li.dataset.y = o.pose[1];
        o.li.dataset.theta = o.pose[2];
        o.li.dataset.stamp = o.pose[6];
        o.li.dataset.frame = o.pose[7];
      }
      o.li.dataset.drawn = String(isDrawn);
      o.dirty = false;
    }
    if (r && r.pose) {
      document.getElementById("hud-pose").textContent =
        `x ${r.pose[0].toFixed(2)} m, y ${r.pose[1].toFixed(2)} m, θ ${(r.pose[2] * 180 / Math.PI).toFixed(1)}° (${r.pose[7]}, ${r.pose[8]})`;
    }
    canvas.dataset.frames = ++frames;
    canvas.dataset.mapRevision = r && r.map ? r.map.revision : -1;
  }
  function loop() {
    if (needDraw) { needDraw = false; try { draw(); } catch (e) { console.error(e); } }
    requestAnimationFrame(loop);
  }

  // -- messages ---------------------------------------------------------------------------------
  function addTrail(r, x, y) {
    const n = r.trail.length;
    if (n >= 2 && Math.hypot(x - r.trail[n - 2], y - r.trail[n - 1]) < TRAIL_STEP) return;
    r.trail.push(x, y);
    if (r.trail.length > 2 * TRAIL_MAX) r.trail.splice(0, r.trail.length - 2 * TRAIL_MAX);
  }
  function fmt(v, digits) { return v === null || v === undefined ? "-" : Number(v).toFixed(digits); }
  function onStatus(rows) {
    for (const row of rows) {
      const r = robot(row.name);
      if (!r.row) {
        r.row = document.createElement("tr");
        r.row.dataset.robot = row.name;
        r.row.addEventListener("click", () => { setFocus(row.name); refreshPicker(); });
        const names = [...robots.values()].filter(o => o.row).map(o => o.name).sort();
        const after = names.indexOf(row.name) + 1 < names.length ? robots.get(names[names.indexOf(row.name) + 1]).row : null;
        tbody.insertBefore(r.row, after && after.parentNode === tbody ? after : null);
        r.row.classList.toggle("focus", row.name === focus);
      }
      const refused = row.refused ? Object.entries(row.refused).map(([k, v]) => `${k} ${v}`).join(", ") : "";
      const loops = row.loops ? `${row.loops.accepted} / ${row.loops.rejected} / ${row.loops.pending}` : "-";
      const precision = row.loops && row.loops.precision !== null ? `${(100 * row.loops.precision).toFixed(1)} %` : "-";
      const mode = row.mode === "localization" ? (row.localized ? " (localized)" : " (NOT localized)") : "";
      r.row.innerHTML = "";
      for (const text of [row.name + mode, fmt(row.scans_per_s, 1), refused || "0",
                          row.pose_query_ms === null ? "-" : `${fmt(row.pose_query_ms, 2)} ms`,
                          row.map_query_ms === null ? "-" : `${fmt(row.map_query_ms, 0)} ms`,
                          row.keyframes === undefined ? "-" : row.keyframes, loops, precision]) {
        const td = document.createElement("td");
        td.textContent = text;
        r.row.appendChild(td);
      }
    }
  }
  function onMessage(msg) {
    switch (msg.t) {
      case "hello":
        document.getElementById("version").textContent = msg.version ? `(service ${msg.version})` : "";
        if (!msg.connected) document.getElementById("conn").textContent = "no service has answered yet";
        break;
      case "frame":
        for (const [name, p] of Object.entries(msg.poses)) {
          const r = robot(name);
          if (r.pose && r.pose[7] !== p[7]) r.trail = [];   // odom -> map: another frame
          r.pose = p;
          r.dirty = true;
          addTrail(r, p[0], p[1]);
        }
        needDraw = true;
        break;
      case "trail": {
        const r = robot(msg.robot);
        r.trail = msg.points.slice();
        needDraw = true;
        break;
      }
      case "map": {
        const r = robot(msg.robot);
        const img = new Image();
        img.onload = () => {
          r.img = img;
          r.map = msg;
          if (msg.robot === focus && !view.user) view.fitted = false;   // the map grew: fit it again
          needDraw = true;
        };
        img.src = "data:image/png;base64," + msg.png;
        break;
      }
      case "loops":
        robot(msg.robot).loops = msg.segments;
        needDraw = true;
        break;
      case "status":
        document.getElementById("conn").textContent = "live";
        onStatus(msg.rows);
        {
          const notes = [];
          if (msg.bad_messages) notes.push(`${msg.bad_messages} unreadable messages ignored (` +
            Object.entries(msg.bad_by_kind || {}).map(([k, v]) => `${k} ${v}`).join(", ") + ")");
          if (msg.unanswered) notes.push(`${msg.unanswered} map queries without an answer in time`);
          document.getElementById("note").textContent = notes.join("; ");
        }
        break;
    }
  }
  function connect() {
    const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
    ws.onopen = () => { document.getElementById("conn").textContent = "live"; document.body.dataset.connected = "1"; };
    ws.onclose = () => {
      document.getElementById("conn").textContent = "disconnected, retrying";
      document.body.dataset.connected = "0";
      setTimeout(connect, 1000);
    };
    ws.onmessage = e => { try { onMessage(JSON.parse(e.data)); } catch (err) { console.error(err); } };
  }
  window.zenlocView = { worldToCanvas, canvasToWorld, robots, view, focus: () => focus, setFocus };
  resize();
  connect();
  requestAnimationFrame(loop);
})();
