// zenoh-swarm operator dashboard: draws the snapshots the server streams (/events) and sends the
// operator's actions (/api/...).  No framework and no outside URL: the page must work on a robot
// network with no internet.  Every decision about validity is the server's; the page shows its answer.
"use strict";

(() => {
  const TRAIL_S = 20;          // seconds of trail behind each robot
  const STALE_S = 0.5;         // a robot whose last state is older is drawn faded
  const QUIET_S = 1.5;         // no snapshot for this long: the whole view is marked not live
  const CAMERA_STALE_S = 2.5;  // no camera health for this long (it publishes once a second): stale
  const POSE_STALE_S = 0.3;    // a robot's pose age past this is a stale pose (the peers' own limit)
  const ROLE_COLOURS = { leader: "#f5a524", follower: "#38bdf8", none: "#8b97a8" };

  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");

  const ui = {
    info: null,               // /api/info
    snap: null,               // the latest snapshot
    mode: "goal",             // what a map click does: "goal" or "waypoints"
    pending: [],              // waypoints clicked but not sent
    hover: null,              // floor point under the mouse
    trails: new Map(),        // robot id -> [{t, x, y}]
    eventTimes: [],           // arrival times of the last snapshots (performance.now, ms)
    lastEventMs: 0,
    eventCount: 0,
    quiet: 0,                 // s since the last snapshot: every age shown adds it
    connected: false,
    view: null,               // floor -> canvas transform
    zoom: 1,                  // 1: the arena fits the map
    pan: [0, 0],              // m, the view's centre from the arena's
    drag: null,               // {x, y, moved} while the mouse button is down on the map
    dirty: true,
  };

  // ---------------------------------------------------------------------------------------------
  // Geometry: floor metres (x right, y up) <-> canvas pixels

  function computeView() {
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    const [xmin, ymin, xmax, ymax] = ui.info ? ui.info.arena : [-1, -1, 1, 1];
    const margin = 0.25 + 0.02 * Math.max(xmax - xmin, ymax - ymin);  // room to click outside
    const pad = 22;  // px for the axis labels
    const fit = Math.min((w - 2 * pad) / (xmax - xmin + 2 * margin), (h - 2 * pad) / (ymax - ymin + 2 * margin));
    const scale = fit * ui.zoom;
    const cx = (xmin + xmax) / 2 + ui.pan[0], cy = (ymin + ymax) / 2 + ui.pan[1];
    const ox = w / 2 - scale * cx, oy = h / 2 + scale * cy;
    ui.view = { dpr, w, h, scale, ox, oy, vx0: -ox / scale, vx1: (w - ox) / scale, vy0: (oy - h) / scale, vy1: oy / scale };
  }

  const toPx = (x, y) => [ui.view.ox + ui.view.scale * x, ui.view.oy - ui.view.scale * y];
  const toFloor = (px, py) => [(px - ui.view.ox) / ui.view.scale, (ui.view.oy - py) / ui.view.scale];

  // ---------------------------------------------------------------------------------------------
  // Drawing

  function draw() {
    computeView();
    const v = ui.view;
    ctx.setTransform(v.dpr, 0, 0, v.dpr, 0, 0);
    ctx.clearRect(0, 0, v.w, v.h);
    if (!ui.info) return;
    drawFloor();
    const snap = ui.snap;
    if (snap) {
      snap.obstacles.forEach(drawObstacle);
      drawMission(snap);
      drawSlots(snap);
      drawTrails(snap);
      const tags = snap.robots.map((r) => drawRobot(r, snap));
      placeTags(tags);
      drawAlerts(snap);
    }
    drawPending();
    drawHover();
  }

  // Where the last minute's alerts happened: a ring and a mark, red for the bad ones.
  const ALERT_MAP_S = 60;
  function drawAlerts(snap) {
    for (const a of snap.alerts || []) {
      if (a.x === null || a.y === null || snap.t - a.t > ALERT_MAP_S) continue;
      const [px, py] = toPx(a.x, a.y);
      const colour = a.severity === "bad" ? "#f87171" : "#fbbf24";
      ctx.globalAlpha = Math.max(0.35, 1 - (snap.t - a.t) / ALERT_MAP_S);
      ctx.strokeStyle = colour;
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.arc(px, py, 11, 0, 2 * Math.PI);
      ctx.stroke();
      ctx.fillStyle = colour;
      ctx.font = "bold 13px ui-sans-serif, system-ui, sans-serif";
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText("!", px, py + 0.5);
      ctx.globalAlpha = 1;
    }
  }

  function renderEvents(snap) {
    const list = $("events");
    const alerts = (snap.alerts || []).slice(-40).reverse();
    if (!alerts.length) return;
    const key = `${alerts.length}:${alerts[0].t}:${alerts[0].text}`;
    if (list.dataset.key === key) return;  // (unchanged: keep the operator's scroll position)
    list.dataset.key = key;
    list.replaceChildren(...alerts.map((a) => {
      const li = document.createElement("li");
      li.className = a.severity;
      li.dataset.kind = a.kind;
      const time = document.createElement("time");
      time.textContent = new Date(a.t * 1000).toLocaleTimeString([], { hour12: false });
      const text = document.createElement("span");
      text.textContent = a.text;
      li.append(time, text);
      return li;
    }));
  }

  function gridStep() {
    for (const step of [0.05, 0.1, 0.2, 0.25, 0.5, 1, 2, 5, 10, 20, 50]) {
      if (step * ui.view.scale >= 48) return step;
    }
    return 100;
  }

  function drawFloor() {
    const v = ui.view;
    const [xmin, ymin, xmax, ymax] = ui.info.arena;
    const [ax0, ay0] = toPx(xmin, ymax), [ax1, ay1] = toPx(xmax, ymin);
    ctx.fillStyle = "#141b26";
    ctx.fillRect(0, 0, v.w, v.h);
    ctx.fillStyle = "#1b2431";
    ctx.fillRect(ax0, ay0, ax1 - ax0, ay1 - ay0);

    const step = gridStep();
    ctx.lineWidth = 1;
    ctx.font = "11px ui-sans-serif, system-ui, sans-serif";
    ctx.fillStyle = "#6b7a90";
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (let x = Math.ceil(v.vx0 / step) * step; x <= v.vx1; x += step) {
      const [px] = toPx(x, 0);
      const major = Math.abs(x / (step * 2) - Math.round(x / (step * 2))) < 1e-6;
      ctx.strokeStyle = major ? "rgba(148,163,184,0.16)" : "rgba(148,163,184,0.07)";
      line(px, 0, px, v.h);
      if (major) ctx.fillText(fmtM(x, step), px, v.h - 16);
    }
    ctx.textAlign = "left";
    ctx.textBaseline = "middle";
    for (let y = Math.ceil(v.vy0 / step) * step; y <= v.vy1; y += step) {
      const [, py] = toPx(0, y);
      const major = Math.abs(y / (step * 2) - Math.round(y / (step * 2))) < 1e-6;
      ctx.strokeStyle = major ? "rgba(148,163,184,0.16)" : "rgba(148,163,184,0.07)";
      line(0, py, v.w, py);
      if (major) ctx.fillText(fmtM(y, step), 4, py);
    }
    ctx.strokeStyle = "rgba(148,163,184,0.55)";
    ctx.lineWidth = 1.5;
    ctx.setLineDash([]);
    ctx.strokeRect(ax0, ay0, ax1 - ax0, ay1 - ay0);
    ctx.fillStyle = "#8391a7";
    ctx.textAlign = "right";
    ctx.textBaseline = "bottom";
    ctx.fillText("arena", ax1 - 4, ay0 - 3);
    // Axis arrows: y up, as on the floor (and unlike a screen).
    const [x0, y0] = [v.w - 46, v.h - 40];
    ctx.strokeStyle = "#8391a7";
    ctx.lineWidth = 1.5;
    arrow(x0, y0, x0 + 28, y0);
    arrow(x0, y0, x0, y0 - 28);
    ctx.fillStyle = "#8391a7";
    ctx.textAlign = "left";
    ctx.textBaseline = "middle";
    ctx.fillText("x", x0 + 31, y0);
    ctx.textAlign = "center";
    ctx.textBaseline = "bottom";
    ctx.fillText("y", x0, y0 - 30);
  }

  function fmtM(value, step) {
    const digits = step < 0.1 ? 2 : step < 1 ? 1 : 0;
    return value.toFixed(digits);
  }

  function line(x0, y0, x1, y1) {
    ctx.beginPath();
    ctx.moveTo(x0, y0);
    ctx.lineTo(x1, y1);
    ctx.stroke();
  }

  function arrow(x0, y0, x1, y1) {
    line(x0, y0, x1, y1);
    const a = Math.atan2(y1 - y0, x1 - x0);
    ctx.beginPath();
    ctx.moveTo(x1, y1);
    ctx.lineTo(x1 - 7 * Math.cos(a - 0.45), y1 - 7 * Math.sin(a - 0.45));
    ctx.lineTo(x1 - 7 * Math.cos(a + 0.45), y1 - 7 * Math.sin(a + 0.45));
    ctx.closePath();
    ctx.fill();
  }

  function circle(x, y, radiusM) {
    const [px, py] = toPx(x, y);
    ctx.beginPath();
    ctx.arc(px, py, Math.max(radiusM * ui.view.scale, 0.5), 0, 2 * Math.PI);
  }

  function drawObstacle(o) {
    circle(o.x, o.y, o.cycle_radius_m);
    ctx.setLineDash([2, 5]);
    ctx.lineWidth = 1.2;
    ctx.strokeStyle = "rgba(251,146,60,0.55)";
    ctx.stroke();
    circle(o.x, o.y, o.safety_radius_m);  // delta, the safety circle about the centre (as report.png)
    ctx.setLineDash([8, 6]);
    ctx.lineWidth = 1.5;
    ctx.strokeStyle = "rgba(248,113,113,0.8)";
    ctx.fillStyle = "rgba(248,113,113,0.06)";
    ctx.fill();
    ctx.stroke();
    ctx.setLineDash([]);
    circle(o.x, o.y, o.radius_m);
    const [px, py] = toPx(o.x, o.y);
    const grad = ctx.createRadialGradient(px, py, 0, px, py, o.radius_m * ui.view.scale);
    grad.addColorStop(0, "#475569");
    grad.addColorStop(1, "#2b3646");
    ctx.fillStyle = grad;
    ctx.fill();
    ctx.lineWidth = 1.5;
    ctx.strokeStyle = "#64748b";
    ctx.stroke();
  }

  function leaderOf(snap) {
    return snap.robots.find((r) => r.role === "leader" && r.alive !== false) || null;
  }

  function drawMission(snap) {
    const m = snap.mission;
    if (!m) return;
    const colour = m.running ? "#4ade80" : "#94a3b8";
    if (m.path_points.length > 1) {
      ctx.beginPath();
      m.path_points.forEach(([x, y], i) => {
        const [px, py] = toPx(x, y);
        if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
      });
      ctx.setLineDash([10, 6]);
      ctx.lineWidth = 2;
      ctx.strokeStyle = colour;
      ctx.globalAlpha = 0.7;
      ctx.stroke();
      ctx.globalAlpha = 1;
      ctx.setLineDash([]);
    }
    if (!m.route.length) return;
    const leader = leaderOf(snap);
    const active = m.active_waypoint || 0;  // the waypoints before it are flown: drawn grey, off the line
    const ahead = m.route.slice(active);
    const points = leader ? [[leader.x, leader.y], ...ahead] : ahead;
    ctx.beginPath();
    points.forEach(([x, y], i) => {
      const [px, py] = toPx(x, y);
      if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
    });
    ctx.setLineDash([6, 6]);
    ctx.lineWidth = 1.5;
    ctx.strokeStyle = colour;
    ctx.globalAlpha = 0.55;
    ctx.stroke();
    ctx.globalAlpha = 1;
    ctx.setLineDash([]);
    m.route.slice(0, -1).forEach(([x, y], i) => waypointDot(x, y, i + 1, i < active ? "#475569" : colour));
    const [gx, gy] = m.route[m.route.length - 1];
    const [px, py] = toPx(gx, gy);
    ctx.strokeStyle = colour;
    ctx.lineWidth = 2;
    for (const r of [13, 7]) {
      ctx.beginPath();
      ctx.arc(px, py, r, 0, 2 * Math.PI);
      ctx.stroke();
    }
    ctx.fillStyle = colour;
    ctx.beginPath();
    ctx.arc(px, py, 2.5, 0, 2 * Math.PI);
    ctx.fill();
    const facing = m.goal_heading === null || m.goal_heading === undefined ? "" : ` facing ${Math.round((m.goal_heading * 180) / Math.PI)}°`;
    if (facing) {  // the heading to arrive in: an arrow out of the goal ring
      const hx = Math.cos(m.goal_heading), hy = -Math.sin(m.goal_heading);
      ctx.beginPath();
      ctx.moveTo(px + 13 * hx, py + 13 * hy);
      ctx.lineTo(px + 34 * hx, py + 34 * hy);
      ctx.lineTo(px + 28 * hx - 5 * hy, py + 28 * hy + 5 * hx);
      ctx.moveTo(px + 34 * hx, py + 34 * hy);
      ctx.lineTo(px + 28 * hx + 5 * hy, py + 28 * hy - 5 * hx);
      ctx.stroke();
    }
    label(`goal (${gx.toFixed(2)}, ${gy.toFixed(2)})${facing}`, px + 17, py - 12, colour);
  }

  function waypointDot(x, y, n, colour) {
    const [px, py] = toPx(x, y);
    ctx.fillStyle = colour;
    ctx.beginPath();
    ctx.arc(px, py, 8, 0, 2 * Math.PI);
    ctx.fill();
    ctx.fillStyle = "#0f141c";
    ctx.font = "bold 10px ui-sans-serif, system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(String(n), px, py + 0.5);
  }

  function label(text, px, py, colour) {
    ctx.font = "12px ui-sans-serif, system-ui, sans-serif";
    ctx.textAlign = "left";
    ctx.textBaseline = "middle";
    const w = ctx.measureText(text).width;
    ctx.fillStyle = "rgba(15,20,28,0.8)";
    roundRect(px - 4, py - 9, w + 8, 18, 4);
    ctx.fill();
    ctx.fillStyle = colour;
    ctx.fillText(text, px, py);
  }

  function roundRect(x, y, w, h, r) {
    ctx.beginPath();
    ctx.moveTo(x + r, y);
    ctx.arcTo(x + w, y, x + w, y + h, r);
    ctx.arcTo(x + w, y + h, x, y + h, r);
    ctx.arcTo(x, y + h, x, y, r);
    ctx.arcTo(x, y, x + w, y, r);
    ctx.closePath();
  }

  function drawSlots(snap) {
    const m = snap.mission, leader = leaderOf(snap);
    if (!m || !leader) return;
    const c = Math.cos(leader.theta), s = Math.sin(leader.theta);
    const [lx, ly] = toPx(leader.x, leader.y);
    const radius = ui.info.robot_radius_m;
    m.formation.offsets.slice(1, Math.max(snap.robot_count, 1)).forEach(([a, b], i) => {
      const x = leader.x + c * a - s * b, y = leader.y + s * a + c * b;
      const [px, py] = toPx(x, y);
      ctx.strokeStyle = "rgba(196,181,253,0.35)";
      ctx.lineWidth = 1;
      ctx.setLineDash([3, 4]);
      line(lx, ly, px, py);
      circle(x, y, radius);
      ctx.strokeStyle = "rgba(196,181,253,0.9)";
      ctx.lineWidth = 1.5;
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = "rgba(196,181,253,0.9)";
      ctx.font = "10px ui-sans-serif, system-ui, sans-serif";
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText(`s${i + 1}`, px, py + radius * ui.view.scale + 9);
    });
  }

  function drawTrails(snap) {
    for (const r of snap.robots) {
      const trail = ui.trails.get(r.id);
      if (!trail || trail.length < 2) continue;
      const colour = ROLE_COLOURS[r.role] || ROLE_COLOURS.none;
      ctx.lineWidth = 2;
      ctx.lineCap = "round";
      for (let i = 1; i < trail.length; i++) {
        const age = snap.t - trail[i].t;
        ctx.globalAlpha = Math.max(0, 0.75 * (1 - age / TRAIL_S));
        ctx.strokeStyle = colour;
        const [x0, y0] = toPx(trail[i - 1].x, trail[i - 1].y), [x1, y1] = toPx(trail[i].x, trail[i].y);
        line(x0, y0, x1, y1);
      }
      ctx.globalAlpha = 1;
    }
  }

  // Ages come measured by the server; while no snapshot comes, they keep growing here.
  const aged = (age) => (age === null || age === undefined ? null : age + ui.quiet);

  function robotStale(r) {
    const age = aged(r.state_age_s);
    return r.alive === false || age === null || age > STALE_S;
  }

  function drawRobot(r, snap) {
    const radius = ui.info.robot_radius_m;
    const colour = ROLE_COLOURS[r.role] || ROLE_COLOURS.none;
    const [px, py] = toPx(r.x, r.y);
    const rp = Math.max(radius * ui.view.scale, 5);  // true size, but never a dot
    const stale = robotStale(r);
    const estopped = snap.estop && snap.estop.active;
    ctx.globalAlpha = stale ? 0.45 : 1;
    if (r.reference && r.role === "leader") {  // where the leader's reference is: the robot chases it
      const [rx, ry] = toPx(r.reference[0], r.reference[1]);
      ctx.strokeStyle = "rgba(245,165,36,0.8)";
      ctx.lineWidth = 1.5;
      line(rx - 5, ry, rx + 5, ry);
      line(rx, ry - 5, rx, ry + 5);
    }
    ctx.save();
    ctx.translate(px, py);
    ctx.rotate(-r.theta);  // canvas y points down: a CCW floor angle turns clockwise on screen
    ctx.shadowColor = "rgba(0,0,0,0.55)";
    ctx.shadowBlur = 6;
    ctx.beginPath();
    ctx.arc(0, 0, rp, 0, 2 * Math.PI);
    ctx.fillStyle = colour;
    ctx.fill();
    ctx.shadowBlur = 0;
    ctx.lineWidth = estopped ? 2.5 : 1.5;
    ctx.strokeStyle = estopped ? "#ef4444" : "#0f141c";
    ctx.stroke();
    // heading: a needle from the centre out past the body, +x of the robot frame
    const tip = rp + Math.max(7, rp * 0.7);
    ctx.strokeStyle = "#f8fafc";
    ctx.fillStyle = "#f8fafc";
    ctx.lineWidth = 2;
    line(0, 0, tip - 4, 0);
    ctx.beginPath();
    ctx.moveTo(tip, 0);
    ctx.lineTo(tip - 6, -4);
    ctx.lineTo(tip - 6, 4);
    ctx.closePath();
    ctx.fill();
    ctx.beginPath();
    ctx.arc(0, 0, 2, 0, 2 * Math.PI);
    ctx.fill();
    ctx.restore();
    ctx.globalAlpha = 1;
    // id and mode go in a tag beside the body (the role is the colour), placed once every body is known
    // A stale robot's mode is history: say so rather than show it as current.
    const mode = r.alive === false ? "offline" : !r.mode ? "no state" : stale ? `no state ${ageText(aged(r.state_age_s))}` : r.mode;
    return { px, py, rp, head: String(r.id), text: mode, colour, textColour: stale ? "#f87171" : "#cbd5e1", stale };
  }

  const TAG_H = 18;
  const overlap = (a, b) =>
    Math.max(0, Math.min(a.x + a.w, b.x + b.w) - Math.max(a.x, b.x)) *
    Math.max(0, Math.min(a.y + a.h, b.y + b.h) - Math.max(a.y, b.y));

  // Robots in formation are a few body widths apart: each tag takes the first place around its robot
  // that covers no robot and no other tag (or the least covered one).
  function placeTags(tags) {
    const taken = tags.map((t) => ({ x: t.px - t.rp, y: t.py - t.rp, w: 2 * t.rp, h: 2 * t.rp }));
    for (const t of tags) {
      ctx.font = "bold 12px ui-sans-serif, system-ui, sans-serif";
      t.hw = ctx.measureText(t.head).width;
      ctx.font = "11px ui-sans-serif, system-ui, sans-serif";
      t.w = t.hw + ctx.measureText(t.text).width + 16;
      const gap = t.rp + 5;
      const candidates = [
        [t.px + gap, t.py - TAG_H / 2], [t.px - gap - t.w, t.py - TAG_H / 2],
        [t.px - t.w / 2, t.py + gap], [t.px - t.w / 2, t.py - gap - TAG_H],
        [t.px + gap, t.py + gap - 4], [t.px - gap - t.w, t.py + gap - 4],
        [t.px + gap, t.py - gap - TAG_H + 4], [t.px - gap - t.w, t.py - gap - TAG_H + 4],
      ].map(([x, y]) => ({ x, y, w: t.w, h: TAG_H }));
      let best = candidates[0], bestCover = Infinity;
      for (const c of candidates) {
        const cover = taken.reduce((sum, box) => sum + overlap(c, box), 0);
        if (cover < bestCover) [best, bestCover] = [c, cover];
        if (cover === 0) break;
      }
      taken.push(best);
      ctx.globalAlpha = t.stale ? 0.6 : 1;
      ctx.fillStyle = "rgba(12,17,24,0.85)";
      roundRect(best.x, best.y, best.w, TAG_H, 5);
      ctx.fill();
      ctx.textBaseline = "middle";
      ctx.textAlign = "left";
      ctx.fillStyle = t.colour;
      ctx.font = "bold 12px ui-sans-serif, system-ui, sans-serif";
      ctx.fillText(t.head, best.x + 5, best.y + TAG_H / 2);
      ctx.fillStyle = t.textColour;
      ctx.font = "11px ui-sans-serif, system-ui, sans-serif";
      ctx.fillText(t.text, best.x + t.hw + 11, best.y + TAG_H / 2);
      ctx.globalAlpha = 1;
    }
  }

  function drawPending() {
    if (ui.mode !== "waypoints" || !ui.pending.length) return;
    ctx.beginPath();
    ui.pending.forEach(([x, y], i) => {
      const [px, py] = toPx(x, y);
      if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
    });
    ctx.setLineDash([4, 4]);
    ctx.lineWidth = 2;
    ctx.strokeStyle = "#c084fc";
    ctx.stroke();
    ctx.setLineDash([]);
    ui.pending.forEach(([x, y], i) => waypointDot(x, y, i + 1, "#c084fc"));
  }

  function drawHover() {
    if (!ui.hover) return;
    const [x, y] = ui.hover;
    const [px, py] = toPx(x, y);
    ctx.strokeStyle = "rgba(226,232,240,0.5)";
    ctx.lineWidth = 1;
    line(px - 10, py, px + 10, py);
    line(px, py - 10, px, py + 10);
  }

  // ---------------------------------------------------------------------------------------------
  // Panels

  function ageText(age) {
    if (age === null || age === undefined) return "never";
    return age < 10 ? `${Math.round(age * 1000)} ms` : `${age.toFixed(0)} s`;
  }

  function fmtNum(value, digits) {
    return value === null || value === undefined ? "—" : Number(value).toFixed(digits);
  }

  function cell(text, cls) {
    const td = document.createElement("td");
    td.textContent = text;
    if (cls) td.className = cls;
    return td;
  }

  function renderHealth(snap) {
    const body = $("health-body");
    body.replaceChildren();
    if (!snap.robots.length) {
      const tr = document.createElement("tr");
      tr.className = "empty";
      const td = cell("no robot has reported yet");
      td.colSpan = 15;
      tr.append(td);
      body.append(tr);
      return;
    }
    const seq = snap.mission ? snap.mission.seq : null;
    for (const r of snap.robots) body.append(healthRow(r, seq));
  }

  // One robot's row.  A stale robot (no state for STALE_S, or its token gone) keeps its last values
  // greyed as history ("last: track"), and never a green chip.
  function healthRow(r, seq) {
    const h = r.health || {};
    const tr = document.createElement("tr");
    tr.dataset.robotId = String(r.id);
    const stale = robotStale(r);
    if (stale) tr.className = "stale";
    const old = stale ? "old" : "";
    const idCell = document.createElement("td");
    const swatch = document.createElement("i");
    swatch.className = `sw ${r.role || "none"}`;
    idCell.append(swatch, document.createTextNode(` ${r.id}`));
    if (r.alive === false) idCell.append(chip("offline", "bad"));
    tr.append(idCell);
    tr.append(cell(r.role || "—", `role-${r.role || "none"} ${old}`));
    tr.append(cell(r.mode ? (stale ? `last: ${r.mode}` : r.mode) : "—", `mode mode-${r.mode || "none"} ${old}`));
    tr.append(cell(r.slot === undefined || r.slot < 0 ? "—" : String(r.slot), old));
    tr.append(cell(r.mission_seq === undefined ? "—" : String(r.mission_seq),
      `${old} ${seq !== null && r.mission_seq !== undefined && r.mission_seq !== seq ? "warn" : ""}`));
    // (a stale robot's pose age is as of its last state: it has aged since)
    const poseAge = stale && h.pose_age_s !== null && h.pose_age_s !== undefined
      ? h.pose_age_s + aged(r.state_age_s) : h.pose_age_s;
    tr.append(cell(poseAge === null || poseAge === undefined ? "—" : ageText(poseAge),
      `num ${poseAge === null || poseAge > POSE_STALE_S ? "bad" : ""}`));
    tr.append(cell(fmtNum(h.pose_hz, 1), `num ${old} ${h.pose_hz !== undefined && h.pose_hz < 20 ? "warn" : ""}`));
    tr.append(cell(fmtNum(h.state_hz, 1), `num ${old} ${h.state_hz !== undefined && h.state_hz < 20 ? "warn" : ""}`));
    tr.append(cell(ageText(aged(r.state_age_s)), `num ${stale ? "bad" : ""}`));
    tr.append(cell(r.v === undefined ? "—" : `${(r.v * 100).toFixed(1)} cm/s`, `num ${old}`));
    tr.append(cell(h.rejected === undefined ? "—" : String(h.rejected), `num ${h.rejected > 0 ? "warn" : ""}`));
    tr.append(cell(h.overruns === undefined ? "—" : String(h.overruns), `num ${h.overruns > 0 ? "warn" : ""}`));
    tr.append(cell(h.errors === undefined ? "—" : String(h.errors), `num ${h.errors > 0 ? "bad" : ""}`));
    // battery_v: null (or absent, from an older peer) where the robot's board does not report it.
    tr.append(cell(h.battery_v === null || h.battery_v === undefined ? "—" : `${h.battery_v.toFixed(2)} V`, `num ${old}`));
    const warn = document.createElement("td");
    warn.className = "warnings";
    if (stale) warn.append(chip(`${r.alive === false ? "token gone, " : ""}no state for ${ageText(aged(r.state_age_s))}`, "bad"));
    for (const s of h.stale || []) warn.append(chip(`stale ${s}`, "bad"));
    if (r.reason) warn.append(chip(r.reason, stale ? "old" : "info"));
    if (r.safety) warn.append(chip("safety filter", "info"));
    if (r.saturated) warn.append(chip("saturated", "info"));
    if (!warn.childNodes.length && !stale) warn.append(chip("ok", "good"));
    tr.append(warn);
    return tr;
  }

  function chip(text, kind) {
    const span = document.createElement("span");
    span.className = `chip ${kind}`;
    span.textContent = text;
    return span;
  }

  function renderStatus(snap) {
    const m = snap.mission;
    const mi = $("mission-indicator");
    const notLive = notLiveReason(snap);
    if (notLive) {  // what the robots do now is unknown: the last mission seen is history
      mi.dataset.state = "unknown";
      $("mi-state").textContent = "NOT LIVE";
      $("mi-detail").textContent = m ? `last seen: #${m.seq} ${m.running ? "running" : "stopped"}` : notLive;
    } else if (!m) {
      mi.dataset.state = "none";
      $("mi-state").textContent = "NO MISSION";
      $("mi-detail").textContent = "set a goal on the map";
    } else {
      const held = Boolean(snap.estop && snap.estop.active);
      mi.dataset.state = held ? "estop" : m.running ? "running" : "stopped";
      $("mi-state").textContent = (m.running ? "RUNNING" : "STOPPED") + (held ? " · HELD BY ESTOP" : "");
      const what = m.route.length
        ? (m.route.length === 1 ? "goal" : `${m.route.length} waypoints`)
        : (m.path_kind ? `${m.path_kind} path` : "hold");
      const progress = m.route.length > 1 && m.active_waypoint !== null
        ? ` · ${m.active_waypoint === m.route.length - 1 ? "to the goal" : `to waypoint ${m.active_waypoint + 1}/${m.route.length - 1}`}`
        : "";
      $("mi-detail").textContent = `#${m.seq} · ${m.formation.name} · ${what}${progress}`;
    }
    mi.dataset.seq = m ? String(m.seq) : "";
    const active = Boolean(snap.estop && snap.estop.active);
    document.body.classList.toggle("estopped", active);
    $("estop").classList.toggle("active", active);
    $("estop-sub").textContent = active ? `active (${snap.estop.source})` : "stop all robots";
    $("estop-release").classList.toggle("hidden", !active);
    const replay = Boolean(snap.replay);  // recorded robots: no mission may go out (the estop may)
    document.body.classList.toggle("replaying", replay);
    $("replay-pill").classList.toggle("hidden", !replay);
    $("replay-bar").classList.toggle("hidden", !replay);
    if (replay && !replayState.polling) pollReplay();
    $("formation").disabled = replay;
    $("apply-formation").disabled = replay || !m || !m.route.length || $("formation").value === m.formation.name;
    $("start").disabled = replay || !m || m.running;
    $("stop").disabled = replay || !m || !m.running;

    const alive = snap.robots.filter((r) => r.alive !== false).length;
    $("f-robots").textContent = `${snap.robot_count}` + (snap.robots.length !== alive ? ` (${snap.robots.length - alive} offline)` : "");
    $("f-seq").textContent = m ? String(m.seq) : "—";
    $("f-cruise").textContent = m ? `${(m.cruise_speed_mps * 100).toFixed(0)} cm/s` : `${(ui.info.cruise_speed_mps * 100).toFixed(0)} cm/s (default)`;
    $("f-estop").textContent = snap.estop ? (snap.estop.active ? `ACTIVE (${snap.estop.source})` : `released (${snap.estop.source})`) : "never pressed";
    $("f-estop").className = active ? "bad" : "";
    const [camText, camClass] = cameraFact(snap);
    $("f-camera").textContent = camText;
    $("f-camera").className = camClass;
    $("f-obstacles").textContent = String(snap.obstacles.length);
    $("f-dropped").textContent = String(snap.dropped);
    $("f-dropped").title = snap.last_dropped || "";
    $("f-dropped").className = snap.dropped > 0 ? "warn" : "";
  }

  // The camera as the robots see it: its own health while fresh, and the robots' pose ages, which
  // show a frozen camera (or the world's) even when no camera node reports.
  function cameraFact(snap) {
    const cam = snap.camera;
    const fresh = snap.robots.filter((r) => !robotStale(r));
    const stalePoses = fresh.filter((r) => r.health && (r.health.pose_age_s === null || r.health.pose_age_s > POSE_STALE_S));
    const camAge = cam ? aged(cam.age_s) : null;
    if (cam && camAge > CAMERA_STALE_S) return [`stale · no camera health for ${ageText(camAge)} (was ${cam.status})`, "bad"];
    if (fresh.length && stalePoses.length === fresh.length) {
      return [`no fresh poses: ${stalePoses.length}/${fresh.length} robots report stale poses`, "bad"];
    }
    const base = cam ? `${cam.status} · ${cam.fps.toFixed(0)} fps · ${cam.source}` : "world (no camera node)";
    if (stalePoses.length) return [`${base} · ${stalePoses.length} robots' poses stale`, "warn"];
    return [base, cam && cam.status !== "ok" ? "warn" : ""];
  }

  // Why the view is not live, or "": the stream stopped, or every robot that was there went quiet.
  function notLiveReason(snap) {
    if (!ui.connected) return "the dashboard server is unreachable";
    if (ui.quiet > QUIET_S) return `no data from the dashboard server for ${ui.quiet.toFixed(1)} s`;
    // (by the server's own ages: a stream that only paused is the line above, once it is long enough)
    const silent = (r) => r.alive === false || r.state_age_s === null || r.state_age_s > STALE_S;
    if (snap && snap.robots.length && snap.robots.every(silent)) {
      const newest = Math.min(...snap.robots.map((r) => aged(r.state_age_s) ?? Infinity));
      return `no robot has reported for ${ageText(Number.isFinite(newest) ? newest : null)}`;
    }
    return "";
  }

  function markView(snap) {
    const reason = notLiveReason(snap);
    document.body.classList.toggle("view-not-live", Boolean(reason));
    $("not-live").classList.toggle("hidden", !reason);
    $("not-live").textContent = reason ? `NOT LIVE · ${reason}` : "";
  }

  // ---------------------------------------------------------------------------------------------
  // The last minute's plots, from the snapshots: a follower's distance to its slot as the map draws
  // it (the leader's pose and heading, the slot's offset), the leader's distance to its reference,
  // and every robot's speed.  Only fresh robots add points: a stale one's line stops.

  const PLOT_S = 60;
  const PLOT_COLOURS = ["#f5a524", "#38bdf8", "#4ade80", "#c084fc", "#f87171", "#2dd4bf", "#facc15", "#fb923c"];
  const plotColour = (id) => PLOT_COLOURS[(id - 1) % PLOT_COLOURS.length];
  const series = new Map();  // robot id -> [{t, slot, track, v}]

  function slotError(r, snap) {
    const m = snap.mission, leader = leaderOf(snap);
    if (!m || !leader || r.role !== "follower" || r.slot === undefined || r.slot < 1) return null;
    const offset = m.formation.offsets[r.slot];
    if (!offset) return null;
    const c = Math.cos(leader.theta), s = Math.sin(leader.theta);
    return Math.hypot(r.x - (leader.x + c * offset[0] - s * offset[1]), r.y - (leader.y + s * offset[0] + c * offset[1]));
  }

  function updateSeries(snap) {
    for (const r of snap.robots) {
      if (robotStale(r)) continue;
      let points = series.get(r.id);
      if (!points) series.set(r.id, (points = []));
      const track = r.role === "leader" && r.reference ? Math.hypot(r.x - r.reference[0], r.y - r.reference[1]) : null;
      points.push({ t: snap.t, slot: slotError(r, snap), track, v: r.v === undefined ? null : r.v });
      while (points.length && snap.t - points[0].t > PLOT_S) points.shift();
    }
  }

  function drawPlot(id, field, scale, t) {
    const plot = $(id);
    const dpr = window.devicePixelRatio || 1;
    const w = plot.clientWidth, h = plot.clientHeight;
    if (plot.width !== Math.round(w * dpr)) { plot.width = Math.round(w * dpr); plot.height = Math.round(h * dpr); }
    const g = plot.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    let top = 0;
    for (const points of series.values()) for (const p of points) if (p[field] !== null) top = Math.max(top, Math.abs(p[field] * scale));
    top = top > 0 ? niceTop(top) : 1;
    const left = 34, bottom = h - 16;
    g.strokeStyle = "#243042";
    g.fillStyle = "#8391a7";
    g.font = "10px ui-sans-serif, system-ui, sans-serif";
    g.textAlign = "right";
    g.textBaseline = "middle";
    for (const frac of [0, 0.5, 1]) {
      const y = bottom - frac * (bottom - 6);
      g.beginPath(); g.moveTo(left, y); g.lineTo(w - 4, y); g.stroke();
      g.fillText(String(+(top * frac).toPrecision(3)), left - 4, y);
    }
    g.textAlign = "center";
    g.textBaseline = "top";
    for (const ago of [60, 30, 0]) g.fillText(ago ? `-${ago} s` : "now", left + (1 - ago / PLOT_S) * (w - 4 - left), bottom + 3);
    for (const [rid, points] of series) {
      g.strokeStyle = plotColour(rid);
      g.lineWidth = 1.5;
      g.beginPath();
      let open = false;
      for (const p of points) {
        if (p[field] === null) { open = false; continue; }
        const x = left + (1 - (t - p.t) / PLOT_S) * (w - 4 - left);
        const y = bottom - (Math.abs(p[field] * scale) / top) * (bottom - 6);
        if (open) g.lineTo(x, y); else g.moveTo(x, y);
        open = true;
      }
      g.stroke();
    }
  }

  function niceTop(value) {
    const step = 10 ** Math.floor(Math.log10(value));
    return [1, 2, 5, 10].map((k) => k * step).find((v) => v >= value);
  }

  function drawPlots(snap) {
    if (!snap) return;
    drawPlot("plot-slot", "slot", 1000, snap.t);
    drawPlot("plot-track", "track", 1000, snap.t);
    drawPlot("plot-speed", "v", 100, snap.t);
    const legend = $("plot-legend");
    const ids = [...series.keys()].sort((a, b) => a - b).join(",");
    if (legend.dataset.ids !== ids) {
      legend.dataset.ids = ids;
      legend.replaceChildren(...[...series.keys()].sort((a, b) => a - b).map((rid) => {
        const span = document.createElement("span");
        const swatch = document.createElement("i");
        swatch.style.background = plotColour(rid);
        span.append(swatch, document.createTextNode(`robot ${rid}`));
        return span;
      }));
    }
  }

  // The camera's picture: fetched only when a new frame is announced, the marks drawn over it from
  // the snapshot (in the picture's own pixels), greyed with its age once it is stale.
  const PICTURE_STALE_S = 2.0;
  const picture = { frame: null, shown: null, loading: false };

  function renderPicture(snap) {
    const img = snap.image, view = $("cam-view");
    if (!img) {
      view.classList.remove("has-picture");
      return;
    }
    if (img.frame !== picture.frame && !picture.loading) {
      picture.loading = true;
      const next = new Image();
      next.onload = () => {
        $("cam-img").src = next.src;
        picture.shown = img;
        picture.loading = false;
        view.classList.add("has-picture");
        drawPictureMarks();
      };
      next.onerror = () => { picture.loading = false; };
      next.src = `/api/image.jpg?frame=${img.frame}`;
      picture.frame = img.frame;
    }
    const age = aged(img.age_s);
    const stale = age === null || age > PICTURE_STALE_S;
    view.classList.toggle("stale", stale);
    $("cam-stale").classList.toggle("hidden", !stale);
    $("cam-stale").textContent = stale ? `NOT LIVE · picture ${ageText(age)} old` : "";
    const shown = picture.shown || img;
    $("cam-caption").textContent =
      `frame ${shown.frame} · ${shown.robots.length} robots · ${shown.obstacles.length} obstacles · ${shown.source}` +
      ` · ${ageText(age)} ago`;
    $("cam-poses").textContent = shown.robots
      .map(([id, , , , , x, y, theta]) => `${id}: ${x.toFixed(3)}, ${y.toFixed(3)} m, ${Math.round((theta * 180) / Math.PI)}°`)
      .join("   ");
  }

  function drawPictureMarks() {
    const img = picture.shown, c = $("cam-marks");
    if (!img) return;
    const dpr = window.devicePixelRatio || 1, w = c.clientWidth, h = c.clientHeight;
    c.width = Math.round(w * dpr);
    c.height = Math.round(h * dpr);
    const g = c.getContext("2d"), k = w / img.width;
    g.setTransform(dpr * k, 0, 0, dpr * k, 0, 0);
    g.lineWidth = 1.5 / k;
    g.strokeStyle = "rgba(255,255,255,0.85)";
    for (const [u, v] of img.features) {
      g.beginPath(); g.arc(u, v, 3 / k, 0, 2 * Math.PI); g.stroke();
    }
    g.strokeStyle = "#facc15";
    for (const [u, v, r] of img.obstacles) {
      g.beginPath(); g.arc(u, v, r, 0, 2 * Math.PI); g.stroke();
    }
    // Ids beside the robots; their poses are listed under the picture (labels would overlap in a
    // formation seen whole).
    g.font = `bold ${11 / k}px system-ui, sans-serif`;
    for (const [id, u, v, hu, hv] of img.robots) {
      g.strokeStyle = "#f87171"; g.lineWidth = 2 / k;
      g.beginPath(); g.moveTo(u, v); g.lineTo(hu, hv); g.stroke();
      g.lineWidth = 3 / k; g.strokeStyle = "rgba(0,0,0,0.8)"; g.fillStyle = "#fff";
      g.strokeText(String(id), u + 5 / k, v - 5 / k);
      g.fillText(String(id), u + 5 / k, v - 5 / k);
    }
  }

  // The replay bar: `swarm replay`'s status polled twice a second while a replay plays, and its
  // pause, speed and seek sent through the server.  The slider is left alone while it is dragged.
  const replayState = { polling: false, status: null, dragging: false };

  async function pollReplay() {
    replayState.polling = true;
    while (ui.snap && ui.snap.replay) {
      try {
        const response = await fetch("/api/replay");
        if (response.ok) showReplay(await response.json());
      } catch (err) { /* the server is down: the view says so */ }
      await new Promise((resolve) => setTimeout(resolve, 500));
    }
    replayState.polling = false;
  }

  function showReplay(status) {
    replayState.status = status;
    $("replay-toggle").textContent = status.paused ? "▶ Play" : "❚❚ Pause";
    const seek = $("replay-seek");
    seek.max = String(status.duration_s);
    if (!replayState.dragging) seek.value = String(status.position_s);
    if (document.activeElement !== $("replay-speed")) $("replay-speed").value = String(status.speed);
    $("replay-time").textContent =
      `${status.position_s.toFixed(1)} / ${status.duration_s.toFixed(1)} s` + (status.paused ? " · paused" : "");
  }

  async function replayCommand(op, value) {
    const reply = await post("/api/replay", value === undefined ? { op } : { op, value });
    if (reply) showReplay(reply);
  }

  function render(snap) {
    renderPicture(snap);
    renderStatus(snap);
    renderHealth(snap);
    renderEvents(snap);
    markView(snap);
    ui.dirty = true;
  }

  function updateTrails(snap) {
    const seen = new Set();
    for (const r of snap.robots) {
      seen.add(r.id);
      let trail = ui.trails.get(r.id);
      if (!trail) ui.trails.set(r.id, (trail = []));
      const last = trail[trail.length - 1];
      if (!last || Math.hypot(r.x - last.x, r.y - last.y) > 0.004 || snap.t - last.t > 1) {
        trail.push({ t: snap.t, x: r.x, y: r.y });
      }
      while (trail.length && snap.t - trail[0].t > TRAIL_S) trail.shift();
    }
    for (const id of ui.trails.keys()) if (!seen.has(id)) ui.trails.delete(id);
  }

  // ---------------------------------------------------------------------------------------------
  // Live data

  function setConnection(state, text) {
    $("conn").dataset.state = state;
    $("conn-text").textContent = text;
  }

  function onSnapshot(snap) {
    const now = performance.now();
    ui.eventTimes.push(now);
    while (ui.eventTimes.length && now - ui.eventTimes[0] > 2000) ui.eventTimes.shift();
    ui.lastEventMs = now;
    ui.eventCount += 1;
    ui.quiet = 0;
    ui.snap = snap;
    updateTrails(snap);
    updateSeries(snap);
    const inForce = snap.mission ? snap.mission.formation.name : null;
    if (ui.info && (snap.robot_count !== ui.info.robot_count || inForce !== ui.info.current_formation)) {
      loadInfo();  // the choice of formations depends on both
    }
    render(snap);
  }

  function eventRate() {
    const t = ui.eventTimes;
    if (t.length < 2) return 0;
    return (1000 * (t.length - 1)) / (t[t.length - 1] - t[0]);
  }

  function connect() {
    const source = new EventSource("/events");
    source.onopen = () => { ui.connected = true; setConnection("live", "live"); };
    source.onerror = () => {
      ui.connected = false;
      setConnection("down", "reconnecting…");
      if (ui.snap) render(ui.snap);
    };
    source.onmessage = (event) => onSnapshot(JSON.parse(event.data));
  }

  // Between snapshots the page ages what it shows, so that a stream that stops shows as stopped.
  setInterval(() => {
    const quiet = ui.eventCount ? (performance.now() - ui.lastEventMs) / 1000 : 0;
    const rate = eventRate();
    const live = ui.connected && quiet <= QUIET_S;
    $("f-rate").textContent = !ui.eventCount ? "—" : live ? `${rate.toFixed(1)} Hz` : `none for ${quiet.toFixed(1)} s`;
    $("f-rate").className = live ? "" : "bad";
    if (ui.connected) {
      if (quiet > QUIET_S) setConnection("quiet", "no data");
      else setConnection("live", `live · ${rate.toFixed(0)} Hz`);
    }
    if (ui.snap && quiet > 0.4) {
      ui.quiet = quiet;
      render(ui.snap);
    }
  }, 500);

  let infoLoading = false;
  async function loadInfo() {
    if (infoLoading) return;
    infoLoading = true;
    try {
      const response = await fetch("/api/info");
      const info = await response.json();
      if (!response.ok) throw new Error(info.error || `HTTP ${response.status}`);
      // Select the formation in force at first, and whenever a new one comes into force.
      const first = !ui.info || ui.info.current_formation !== info.current_formation;
      ui.info = info;
      $("swarm-name").textContent = info.swarm;
      fillFormations(info, first);
      ui.dirty = true;
    } catch (err) {
      showBanner("error", `cannot load the swarm's info: ${err.message}`);
    } finally {
      infoLoading = false;
    }
  }

  function fillFormations(info, first) {
    const select = $("formation");
    const previous = select.value;
    select.replaceChildren();
    for (const f of info.formations) {
      const option = document.createElement("option");
      option.value = f.name;
      option.textContent = f.name;
      option.title = f.description;
      select.append(option);
    }
    const names = info.formations.map((f) => f.name);
    const wanted = first ? info.current_formation : previous;
    if (names.includes(wanted)) select.value = wanted;
    describeFormation();
  }

  function describeFormation() {
    const f = ui.info && ui.info.formations.find((g) => g.name === $("formation").value);
    $("formation-desc").textContent = f ? f.description : "";
  }

  // ---------------------------------------------------------------------------------------------
  // Actions: the server validates; the page shows its answer

  let bannerTimer = null;
  function showBanner(kind, text) {
    const banner = $("banner");
    banner.className = `banner ${kind}`;
    $("banner-icon").textContent = kind === "ok" ? "✓" : "!";
    $("banner-text").textContent = text;
    clearTimeout(bannerTimer);
    if (kind === "ok") bannerTimer = setTimeout(hideBanner, 4000);  // a warning stays until closed
  }

  function hideBanner() {
    $("banner").className = "banner hidden";
  }

  async function send(path, bodyText) {
    let response, reply;
    try {
      response = await fetch(path, {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: bodyText,
      });
      reply = await response.json();
    } catch (err) {
      showBanner("error", `${path}: the dashboard did not answer (${err.message})`);
      window.__dashboard.lastResult = { ok: false, error: err.message };
      return null;
    }
    window.__dashboard.lastResult = { status: response.status, ...reply };
    if (!response.ok) {
      showBanner("error", `Refused: ${reply.error || `HTTP ${response.status}`}`);
      return null;
    }
    return reply;
  }

  const post = (path, data) => send(path, JSON.stringify(data));
  const round3 = (v) => Math.round(v * 1000) / 1000;

  // The goal heading field: blank for none; sent with a new goal or route only.
  function headingField() {
    const text = $("goal-heading").value.trim();
    return text === "" ? {} : { heading_deg: Number(text) };
  }

  async function sendMission(body, what) {
    const route = "goal" in body || "waypoints" in body;
    const heading = route ? headingField() : {};
    if (heading.heading_deg !== undefined) what += ` facing ${heading.heading_deg}°`;
    const reply = await post("/api/mission", { formation: $("formation").value, ...body, ...heading });
    if (reply) {
      // The swarm checks every mission (shared/missions.py): a goal the formation does not fit is moved.
      const notes = reply.notes && reply.notes.length ? ` (${reply.notes.join("; ")})` : "";
      const kind = notes || reply.ack.silent.length || !Object.keys(reply.ack.confirmed).length ? "warn" : "ok";
      showBanner(kind, `Mission #${reply.seq}: ${reply.formation}, ${what}: ${reply.ack.text}${notes}`);
    }
    return reply;
  }

  function floorAt(event) {
    const rect = canvas.getBoundingClientRect();
    return toFloor(event.clientX - rect.left, event.clientY - rect.top);
  }

  // A press and release in place is a click on the floor; a drag pans the map (it must never set a
  // goal by accident), and the wheel zooms about the cursor.
  canvas.addEventListener("mousedown", (event) => {
    if (event.button === 0) ui.drag = { x: event.clientX, y: event.clientY, moved: false };
  });
  window.addEventListener("mouseup", (event) => {
    const drag = ui.drag;
    ui.drag = null;
    if (!drag || drag.moved || event.target !== canvas || !ui.view || !ui.info) return;
    const [x, y] = floorAt(event).map(round3);
    if (ui.mode === "goal") {
      sendMission({ goal: [x, y] }, `goal (${x.toFixed(2)}, ${y.toFixed(2)})`);
    } else {
      ui.pending.push([x, y]);
      updateWaypointPanel();
    }
  });
  window.addEventListener("mousemove", (event) => {
    const drag = ui.drag;
    if (!drag || !ui.view) return;
    const dx = event.clientX - drag.x, dy = event.clientY - drag.y;
    if (!drag.moved && Math.hypot(dx, dy) < 5) return;
    drag.moved = true;
    ui.pan = [ui.pan[0] - dx / ui.view.scale, ui.pan[1] + dy / ui.view.scale];
    drag.x = event.clientX;
    drag.y = event.clientY;
    canvas.classList.add("panning");
    ui.dirty = true;
  });
  window.addEventListener("mouseup", () => canvas.classList.remove("panning"));
  canvas.addEventListener("wheel", (event) => {
    if (!ui.view) return;
    event.preventDefault();
    const [fx, fy] = floorAt(event);
    const factor = Math.exp(-event.deltaY * 0.0015);
    const zoom = Math.min(Math.max(ui.zoom * factor, 0.5), 12);
    const k = ui.zoom / zoom;  // keep the floor point under the cursor where it is
    const [xmin, ymin, xmax, ymax] = ui.info.arena;
    const cx = (xmin + xmax) / 2 + ui.pan[0], cy = (ymin + ymax) / 2 + ui.pan[1];
    ui.pan = [fx + (cx - fx) * k - (xmin + xmax) / 2, fy + (cy - fy) * k - (ymin + ymax) / 2];
    ui.zoom = zoom;
    ui.dirty = true;
  }, { passive: false });
  $("fit").addEventListener("click", () => { ui.zoom = 1; ui.pan = [0, 0]; ui.dirty = true; });

  canvas.addEventListener("contextmenu", (event) => {
    if (ui.mode !== "waypoints") return;
    event.preventDefault();
    ui.pending.pop();
    updateWaypointPanel();
  });

  canvas.addEventListener("mousemove", (event) => {
    if (!ui.view || !ui.info) return;
    ui.hover = floorAt(event);
    const [x, y] = ui.hover;
    const [xmin, ymin, xmax, ymax] = ui.info.arena;
    const inside = x >= xmin && x <= xmax && y >= ymin && y <= ymax;
    $("readout").textContent = `x ${x.toFixed(2)} m · y ${y.toFixed(2)} m${inside ? "" : " · outside the arena"}`;
    $("readout").className = `map-readout ${inside ? "" : "warn"}`;
    ui.dirty = true;
  });

  canvas.addEventListener("mouseleave", () => { ui.hover = null; $("readout").textContent = "—"; ui.dirty = true; });

  function setMode(mode) {
    ui.mode = mode;
    $("mode-goal").classList.toggle("active", mode === "goal");
    $("mode-waypoints").classList.toggle("active", mode === "waypoints");
    $("mode-goal").setAttribute("aria-checked", String(mode === "goal"));
    $("mode-waypoints").setAttribute("aria-checked", String(mode === "waypoints"));
    $("waypoint-panel").classList.toggle("hidden", mode !== "waypoints");
    $("hint").textContent = mode === "goal"
      ? "Click the map to set the goal"
      : "Click to add waypoints · right-click removes the last · then Send path";
    updateWaypointPanel();
  }

  function updateWaypointPanel() {
    const n = ui.pending.length;
    $("wp-count").textContent = n ? `${n} waypoint${n > 1 ? "s" : ""}; the last is the goal` : "no waypoints yet: click the map";
    $("wp-send").disabled = $("wp-undo").disabled = $("wp-clear").disabled = n === 0;
    ui.dirty = true;
  }

  $("mode-goal").addEventListener("click", () => setMode("goal"));
  $("mode-waypoints").addEventListener("click", () => setMode("waypoints"));
  $("wp-undo").addEventListener("click", () => { ui.pending.pop(); updateWaypointPanel(); });
  $("wp-clear").addEventListener("click", () => { ui.pending = []; updateWaypointPanel(); });
  $("wp-send").addEventListener("click", async () => {
    const n = ui.pending.length;
    if (await sendMission({ waypoints: ui.pending }, `${n} waypoint${n > 1 ? "s" : ""}`)) {
      ui.pending = [];
      updateWaypointPanel();
    }
  });
  $("formation").addEventListener("change", () => {
    describeFormation();
    if (ui.snap) renderStatus(ui.snap);  // (Apply is for a formation other than the one in force)
  });
  $("apply-formation").addEventListener("click", () => sendMission({}, "the route in force"));
  // Every action's banner says what the robots confirmed (the server waits for their next messages),
  // never what was only sent.
  const complete = (ack) => !ack.silent.length && Object.keys(ack.confirmed).length > 0;
  $("start").addEventListener("click", async () => {
    const reply = await post("/api/run", { running: true });
    if (reply) showBanner(complete(reply.ack) ? "ok" : "warn", `Mission #${reply.seq} started: ${reply.ack.text}`);
  });
  $("stop").addEventListener("click", async () => {
    const reply = await post("/api/run", { running: false });
    if (reply) showBanner(complete(reply.ack) ? "ok" : "warn", `Mission #${reply.seq} stopped: ${reply.ack.text}`);
  });

  async function pressEstop() {
    showBanner("error", "ESTOP sent: waiting for the robots to confirm");
    const reply = await post("/api/estop", { active: true });
    if (reply) showBanner("error", `ESTOP: ${reply.ack.text}`);
  }
  $("estop").addEventListener("click", pressEstop);
  $("estop-release").addEventListener("click", async () => {
    const reply = await post("/api/estop", { active: false });
    if (reply) showBanner(complete(reply.ack) ? "ok" : "warn", `Estop released: ${reply.ack.text}`);
  });
  $("banner-close").addEventListener("click", hideBanner);
  document.addEventListener("keydown", (event) => {
    // Escape in a menu or a field closes it, as everywhere; anywhere else it stops the swarm.
    const inControl = event.target instanceof HTMLSelectElement || event.target instanceof HTMLInputElement;
    if ((event.key === "Escape" && !inControl) || (event.key === " " && event.target === document.body)) {
      event.preventDefault();
      pressEstop();  // a key only ever stops; releasing takes the button
    }
  });

  // ---------------------------------------------------------------------------------------------
  // Render loop, and a small window for tests and for the console

  function frame() {
    if (ui.dirty) {
      ui.dirty = false;
      draw();
      drawPlots(ui.snap);
    }
    requestAnimationFrame(frame);
  }
  new ResizeObserver(() => { ui.dirty = true; }).observe($("map-wrap"));

  window.addEventListener("resize", drawPictureMarks);
  $("replay-toggle").addEventListener("click", () => {
    replayCommand(replayState.status && replayState.status.paused ? "play" : "pause");
  });
  $("replay-speed").addEventListener("change", () => replayCommand("speed", Number($("replay-speed").value)));
  $("replay-seek").addEventListener("input", () => { replayState.dragging = true; });
  $("replay-seek").addEventListener("change", () => {
    replayState.dragging = false;
    ui.trails.clear();  // the robots jump: their trails would draw a line across the arena
    replayCommand("seek", Number($("replay-seek").value));
  });

  window.__dashboard = {
    ui,
    /** The camera picture on screen: its frame and the marks drawn over it. */
    picture: () => picture.shown,
    send,
    eventRate,
    /** Robot id -> [x, y, theta] of the latest snapshot. */
    positions: () => Object.fromEntries((ui.snap ? ui.snap.robots : []).map((r) => [r.id, [r.x, r.y, r.theta]])),
    /** Page (client) coordinates of a floor point, to click it. */
    floorToClient: (x, y) => {
      computeView();
      const rect = canvas.getBoundingClientRect();
      const [px, py] = toPx(x, y);
      return { x: rect.left + px, y: rect.top + py };
    },
    lastResult: null,
    /** Robot id -> number of points in the last minute's plots, per plot. */
    plotPoints: () => Object.fromEntries([...series].map(([rid, points]) => [rid, {
      slot: points.filter((p) => p.slot !== null).length,
      track: points.filter((p) => p.track !== null).length,
      v: points.filter((p) => p.v !== null).length,
    }])),
  };

  loadInfo().then(connect);
  requestAnimationFrame(frame);
})();
