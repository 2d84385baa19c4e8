// The operator console page: a 3-D view of the arms' capsules, the robots' states,
// their jobs, the dispatch form, the e-stop, and the replay slider.
//
// The server sends a "hello" (the cell's static scene) and then a "frame" every
// period over /ws; capsules arrive computed by the planner's own kinematics, so
// this file only draws them. Coordinates: metres, z up (as in the cell file).
import * as THREE from "./vendor/three/three.module.js";

const COLOURS = [0x1f77b4, 0xff7f0e, 0x2ca02c, 0xd62728, 0x9467bd, 0x8c564b];
const $ = (id) => document.getElementById(id);

// What tests and scripts may read: frames received, the rate over the last second, the
// latest frame, renders of the 3-D view, and in a replay the closest-approach marker.
const stats = {
  frames: 0, rate: 0, last: null, hello: null, times: [], socket: "connecting", renders: 0,
  closest: { shown: false, now: false },
};
window.sppConsole = stats;

// --- the 3-D view ------------------------------------------------------------------
class View {
  constructor(host) {
    this.host = host;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    host.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0xe9ecef);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.05, 50);
    this.camera.up.set(0, 0, 1);
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x667788, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(2, -3, 5);
    this.scene.add(sun);
    const grid = new THREE.GridHelper(4, 40, 0xb0b6be, 0xcfd4da);
    grid.rotation.x = Math.PI / 2; // the helper lies in x-z; the floor is x-y
    this.scene.add(grid);
    this.target = new THREE.Vector3(0, 0, 0.3);
    this.orbit = { azimuth: -Math.PI / 2.6, elevation: 0.62, distance: 2.7 };
    this.arms = new Map();
    this.shown = null; // the capsules last drawn, as JSON
    this.unit = {
      cylinder: new THREE.CylinderGeometry(1, 1, 1, 20, 1, true),
      sphere: new THREE.SphereGeometry(1, 20, 14),
    };
    this.dirty = true;
    this.closest = null; // the closest-approach marker of a replay
    this.bindControls();
    new ResizeObserver(() => this.resize()).observe(host);
    this.resize();
    const loop = () => {
      if (this.dirty) {
        this.dirty = false;
        stats.renders += 1;
        this.placeCamera();
        this.renderer.render(this.scene, this.camera);
      }
      requestAnimationFrame(loop);
    };
    requestAnimationFrame(loop);
  }

  resize() {
    const w = Math.max(this.host.clientWidth, 1);
    const h = Math.max(this.host.clientHeight, 1);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.dirty = true;
  }

  placeCamera() {
    const o = this.orbit;
    const c = Math.cos(o.elevation);
    this.camera.position.set(
      this.target.x + o.distance * c * Math.cos(o.azimuth),
      this.target.y + o.distance * c * Math.sin(o.azimuth),
      this.target.z + o.distance * Math.sin(o.elevation),
    );
    this.camera.lookAt(this.target);
  }

  bindControls() {
    const el = this.renderer.domElement;
    let drag = null;
    el.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY }; el.setPointerCapture(e.pointerId); });
    el.addEventListener("pointerup", () => { drag = null; });
    el.addEventListener("pointermove", (e) => {
      if (!drag) return;
      this.orbit.azimuth -= (e.clientX - drag.x) * 0.008;
      this.orbit.elevation = Math.min(1.5, Math.max(0.05, this.orbit.elevation + (e.clientY - drag.y) * 0.008));
      drag = { x: e.clientX, y: e.clientY };
      this.dirty = true;
    });
    el.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.orbit.distance = Math.min(10, Math.max(0.8, this.orbit.distance * Math.exp(e.deltaY * 0.001)));
      this.dirty = true;
    }, { passive: false });
  }

  setScene(scene) {
    for (const arm of this.arms.values()) this.scene.remove(arm.group);
    this.arms.clear();
    this.shown = null;
    if (this.tables) this.scene.remove(this.tables);
    this.tables = new THREE.Group();
    for (const t of scene.tables) {
      const box = new THREE.Mesh(
        new THREE.BoxGeometry(t.size[0], t.size[1], t.size[2]),
        new THREE.MeshLambertMaterial({ color: 0xc9b79c, transparent: true, opacity: 0.85 }),
      );
      box.position.set(t.center[0], t.center[1], t.center[2]);
      box.rotation.z = t.yaw;
      this.tables.add(box);
      if (t.name) {
        const label = textSprite(t.name);
        label.position.set(t.center[0], t.center[1], t.center[2] + t.size[2] / 2 + 0.06);
        this.tables.add(label);
      }
    }
    this.scene.add(this.tables);
    const centre = new THREE.Vector3();
    scene.robots.forEach((r, i) => {
      const colour = COLOURS[i % COLOURS.length];
      const material = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.55, metalness: 0.1 });
      const group = new THREE.Group();
      const parts = r.radii.map((radius) => {
        const body = new THREE.Mesh(this.unit.cylinder, material);
        const a = new THREE.Mesh(this.unit.sphere, material);
        const b = new THREE.Mesh(this.unit.sphere, material);
        for (const m of [a, b]) m.scale.setScalar(radius);
        group.add(body, a, b);
        return { radius, body, a, b };
      });
      const label = textSprite(r.id, colour);
      group.add(label);
      group.visible = false;
      this.scene.add(group);
      this.arms.set(r.id, { group, parts, label });
      centre.add(new THREE.Vector3(r.base[0], r.base[1], 0));
    });
    if (scene.robots.length) centre.divideScalar(scene.robots.length);
    this.target.set(centre.x, centre.y, 0.3);
    this.setClosest(null);
    this.dirty = true;
  }

  // The run's closest approach: a red bar between the two surface points, a dot on each and
  // the distance; solid at its moment, faint otherwise. closest: {points, distance_m} or null.
  setClosest(closest) {
    if (this.closest) this.scene.remove(this.closest.group);
    this.closest = null;
    stats.closest = { shown: false, now: false };
    if (!closest) return;
    const [a, b] = closest.points.map((p) => new THREE.Vector3(p[0], p[1], p[2]));
    const material = new THREE.MeshBasicMaterial({ color: 0xd0021b, transparent: true, depthTest: false });
    const group = new THREE.Group();
    const d = b.clone().sub(a);
    const length = Math.max(d.length(), 1e-4);
    const bar = new THREE.Mesh(this.unit.cylinder, material);
    bar.position.copy(a).addScaledVector(d, 0.5);
    bar.scale.set(0.004, length, 0.004);
    bar.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), d.clone().divideScalar(length));
    group.add(bar);
    for (const p of [a, b]) {
      const dot = new THREE.Mesh(this.unit.sphere, material);
      dot.scale.setScalar(0.012);
      dot.position.copy(p);
      group.add(dot);
    }
    const label = textSprite(`${(closest.distance_m * 1000).toFixed(0)} mm`, 0xd0021b);
    label.position.copy(a).addScaledVector(d, 0.5).add(new THREE.Vector3(0, 0, 0.1));
    group.add(label);
    group.renderOrder = 10;
    this.scene.add(group);
    this.closest = { group, material, label, now: null };
    stats.closest = { shown: true, now: false };
    this.closestAt(false);
  }

  closestAt(now) {
    const c = this.closest;
    if (!c || c.now === now) return;
    c.now = now;
    c.material.opacity = now ? 1.0 : 0.3;
    c.label.material.opacity = now ? 1.0 : 0.4;
    stats.closest = { shown: true, now };
    this.dirty = true;
  }

  // capsules: {robot: [[x0,y0,z0,x1,y1,z1] x 4]}. A frame that shows the arms where
  // they already are draws nothing: an idle cell costs the page no rendering.
  update(robots) {
    const shown = JSON.stringify([...this.arms.keys()].map((id) => robots[id] && robots[id].capsules));
    if (shown === this.shown) return;
    this.shown = shown;
    const up = new THREE.Vector3(0, 1, 0);
    for (const [id, arm] of this.arms) {
      const caps = robots[id] && robots[id].capsules;
      arm.group.visible = Boolean(caps);
      if (!caps) continue;
      caps.forEach((c, i) => {
        const p = arm.parts[i];
        const s = new THREE.Vector3(c[0], c[1], c[2]);
        const e = new THREE.Vector3(c[3], c[4], c[5]);
        const d = e.clone().sub(s);
        const length = Math.max(d.length(), 1e-6);
        p.body.position.copy(s).addScaledVector(d, 0.5);
        p.body.scale.set(p.radius, length, p.radius);
        p.body.quaternion.setFromUnitVectors(up, d.divideScalar(length));
        p.a.position.copy(s);
        p.b.position.copy(e);
      });
      const tip = caps[0];
      arm.label.position.set(tip[3], tip[4], tip[5] + 0.25);
    }
    this.dirty = true;
  }
}

// A label as wide as its text (64 px of canvas per 0.12 m of height).
function textSprite(text, colour = 0x1d232b) {
  const canvas = document.createElement("canvas");
  const font = "bold 40px sans-serif";
  let ctx = canvas.getContext("2d");
  ctx.font = font;
  canvas.width = Math.max(128, Math.ceil(ctx.measureText(text).width) + 16);
  canvas.height = 64;
  ctx = canvas.getContext("2d"); // resizing reset the context's state
  ctx.font = font;
  ctx.textAlign = "center";
  ctx.textBaseline = "middle";
  ctx.fillStyle = "#" + colour.toString(16).padStart(6, "0");
  ctx.fillText(text, canvas.width / 2, 32);
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: new THREE.CanvasTexture(canvas), depthTest: false }));
  sprite.scale.set(0.24 * canvas.width / 128, 0.12, 1);
  return sprite;
}

// --- panels --------------------------------------------------------------------------
function cell(text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

// The robots' rows are made once per hello and updated in place (no flicker, stable nodes).
function buildRobots(hello) {
  const body = document.querySelector("#robots tbody");
  body.replaceChildren();
  hello.scene.robots.forEach((r, i) => {
    const tr = document.createElement("tr");
    tr.dataset.robot = r.id;
    const name = cell(r.id);
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = "#" + COLOURS[i % COLOURS.length].toString(16).padStart(6, "0");
    name.prepend(sw);
    tr.append(
      name, cell("–", "mode"), cell("–", "job"), cell("–", "strategy"),
      cell("–", "num clearance"), cell("–", "num robot-clearance"),
    );
    body.append(tr);
  });
}

function renderRobots(hello, frame) {
  for (const r of hello.scene.robots) {
    const s = frame.robots[r.id] || {};
    const tr = document.querySelector(`#robots tr[data-robot="${r.id}"]`);
    if (!tr) continue;
    const down = s.alive === false;
    const mode = tr.querySelector(".mode");
    mode.textContent = down ? "DOWN" : (s.mode || "–");
    mode.className = "mode mode-" + (down ? "down" : s.mode);
    tr.querySelector(".job").textContent = s.job || "–";
    tr.querySelector(".strategy").textContent = s.strategy ? `${s.strategy}${s.problem ? " (" + s.problem + ")" : ""}` : "–";
    // a state that says no obstacle is in range: "far"; no state (or a bare trace): "–"
    tr.querySelector(".clearance").textContent =
      s.clearance != null ? (s.clearance * 1000).toFixed(0) : (s.seq != null ? "far" : "–");
    tr.querySelector(".robot-clearance").textContent =
      s.robot_clearance == null ? "–" : (s.robot_clearance * 1000).toFixed(0);
  }
}

// Robot–robot distances (surface to surface, the planner's capsules), every pair.
let shownDistances = "";
function renderDistances(frame) {
  const rows = frame.robot_distances || [];
  const key = JSON.stringify(rows);
  if (key === shownDistances) return;
  shownDistances = key;
  const host = $("distances");
  host.replaceChildren();
  const h = document.createElement("h2");
  h.textContent = "between robots, mm";
  host.append(h);
  for (const row of rows) {
    const span = document.createElement("div");
    span.dataset.pair = `${row.a}-${row.b}`;
    span.textContent = `${row.a}–${row.b}: ${(row.distance_m * 1000).toFixed(0)}`;
    if (row.distance_m < 0.1) span.className = "near";
    host.append(span);
  }
}

let shownJobs = "";
function renderJobs(hello, frame) {
  const replaying = hello.mode === "replay";
  const host = $("jobs");
  const key = JSON.stringify(hello.scene.robots.map((r) => frame.robots[r.id] && [frame.robots[r.id].queue, frame.robots[r.id].history]));
  if (key === shownJobs) return; // rebuilt only when a queue or a history changed
  shownJobs = key;
  host.replaceChildren();
  for (const r of hello.scene.robots) {
    const s = frame.robots[r.id] || { queue: [], history: [] };
    const box = document.createElement("div");
    box.className = "robot-jobs";
    box.dataset.robot = r.id;
    const h = document.createElement("h2");
    const total = s.queue_total == null ? s.queue.length : s.queue_total;
    h.textContent = replaying ? `${r.id}: jobs` :
      `${r.id}: queue ${total}` + (total > s.queue.length ? ` (first ${s.queue.length} shown)` : "");
    const queue = document.createElement("ul");
    queue.className = "queue";
    for (const j of s.queue) {
      const li = document.createElement("li");
      li.dataset.job = j.job_id;
      li.textContent = `${j.job_id} ${j.pick}→${j.place} ${j.status}`;
      queue.append(li);
    }
    const hist = document.createElement("ul");
    hist.className = "history";
    for (const j of s.history.slice(0, 6)) {
      const li = document.createElement("li");
      li.dataset.job = j.job_id;
      li.dataset.event = j.event;
      li.className = "ev-" + j.event;
      const route = j.pick ? ` ${j.pick}→${j.place}` : "";
      li.textContent = `${j.event} ${j.job_id}${route}${j.detail ? " (" + j.detail + ")" : ""}`;
      hist.append(li);
    }
    box.append(h, queue, hist);
    host.append(box);
  }
}

function fillDispatch(hello) {
  const robot = $("job-robot");
  robot.replaceChildren(...hello.scene.robots.map((r) => new Option(r.id, r.id)));
  const fillTables = () => {
    const r = hello.scene.robots.find((x) => x.id === robot.value);
    const tables = r ? r.tables : [];
    $("job-pick").replaceChildren(...tables.map((t) => new Option(t, t)));
    $("job-place").replaceChildren(...tables.map((t) => new Option(t, t)));
    if (tables.length > 1) $("job-place").value = tables[1];
  };
  robot.onchange = fillTables;
  fillTables();
}

async function post(path, body) {
  const reply = await fetch(path, {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body),
  });
  const data = await reply.json().catch(() => ({ error: "bad_reply", detail: reply.statusText }));
  if (!reply.ok) throw new Error(`${data.error}: ${data.detail}`);
  return data;
}

// --- wiring --------------------------------------------------------------------------
const view = new View($("view"));

function showBanner(text) {
  const b = $("banner");
  b.hidden = !text;
  b.textContent = text || "";
}

// A warning from an action (a refused e-stop...) stays up for 10 s over the frames.
let warning = null;
function warn(text) {
  warning = { text, until: performance.now() + 10000 };
  showBanner(text);
}

function onHello(hello) {
  stats.hello = hello;
  $("cell-name").textContent = hello.scene.name;
  $("mode-badge").textContent =
    hello.mode === "replay" ? "replay" : (hello.read_only ? "live (observer: view only)" : "live");
  view.setScene(hello.scene);
  buildRobots(hello);
  shownJobs = "";
  const live = hello.mode === "live";
  $("dispatch").hidden = !live || hello.read_only;
  $("estop").hidden = !live || hello.read_only;
  $("replay").hidden = live;
  if (live) fillDispatch(hello);
  buildReplay(hello.replay || null);
}

// --- replay: the timeline's marks, the list of events, the closest approach --------------
function fmtTime(t) { return `${t.toFixed(1)} s`; }

function seekTo(t) {
  return post("/api/replay", { type: "seek", t_s: t }).catch((err) => warn(err.message));
}

function mark(host, t, duration, cls, title) {
  const m = document.createElement("button");
  m.type = "button";
  m.className = "mark " + cls;
  m.title = title;
  m.dataset.tS = String(t);
  // the slider's track runs from half a thumb in to half a thumb before its end
  m.style.left = `calc(8px + (100% - 16px) * ${duration > 0 ? t / duration : 0})`;
  m.addEventListener("click", () => seekTo(t));
  host.append(m);
  return m;
}

function buildReplay(replay) {
  const line = $("timeline");
  const list = $("event-list");
  line.replaceChildren();
  list.replaceChildren();
  $("events").hidden = !replay;
  view.setClosest(replay && replay.closest);
  if (!replay) return;
  const duration = replay.duration_s;
  replay.events.forEach((e, i) => {
    const text = `${e.robot} ${e.event}${e.job_id ? " " + e.job_id : ""}${e.detail ? " (" + e.detail + ")" : ""}`;
    mark(line, e.t_s, duration, "ev ev-" + e.event, `${fmtTime(e.t_s)} ${text}`).dataset.index = String(i);
    const li = document.createElement("li");
    const b = document.createElement("button");
    b.type = "button";
    b.className = "event ev-" + e.event;
    b.dataset.index = String(i);
    b.dataset.tS = String(e.t_s);
    b.textContent = `${fmtTime(e.t_s)}  ${text}`;
    b.addEventListener("click", () => seekTo(e.t_s));
    li.append(b);
    list.append(li);
  });
  const more = replay.events_total - replay.events.length;
  $("events-more").textContent = more > 0 ? `(${more} more not listed)` : "";
  $("events-none").hidden = replay.events_total > 0;
  const c = replay.closest;
  const jump = $("closest-jump");
  jump.hidden = !c;
  if (c) {
    const text = `closest approach ${(c.distance_m * 1000).toFixed(0)} mm, ${c.a}–${c.b}, at ${fmtTime(c.t_s)}`;
    const m = mark(line, c.t_s, duration, "closest", text);
    m.id = "closest-marker";
    jump.textContent = text;
    jump.dataset.tS = String(c.t_s);
    jump.onclick = () => seekTo(c.t_s);
  }
}

// Where the play position is: the past events dimmed, the latest one marked, and the
// 3-D marker solid within half a tick of the closest approach.
function renderReplay(hello, r) {
  const replay = hello.replay;
  if (!replay) return;
  let latest = -1;
  replay.events.forEach((e, i) => { if (e.t_s <= r.t_s + 1e-9) latest = i; });
  for (const b of document.querySelectorAll("#event-list button")) {
    const i = Number(b.dataset.index);
    b.classList.toggle("past", i <= latest);
    b.classList.toggle("latest", i === latest);
  }
  const c = replay.closest;
  if (c) view.closestAt(Math.abs(r.t_s - c.t_s) <= replay.tick_s / 2 + 1e-9);
}

function onFrame(frame) {
  const hello = stats.hello;
  if (!hello) return;
  const now = performance.now();
  stats.frames += 1;
  stats.last = frame;
  stats.lastAt = now;
  if (stats.firstAt == null) stats.firstAt = now;
  stats.times.push([now, frame.stamp]);
  showRate();
  view.update(frame.robots);
  renderRobots(hello, frame);
  renderDistances(frame);
  if (hello.mode === "live" || (hello.replay && hello.replay.recorded)) renderJobs(hello, frame);
  const warned = warning && performance.now() < warning.until ? warning.text : "";
  showBanner(frame.connected ? (warned || frame.note || "") : (frame.note || "the cell is not reachable"));
  document.body.classList.toggle("estopped", Boolean(frame.estop));
  // The e-stop is said page-wide, with its reason and who engaged it.
  $("estop-banner").hidden = !frame.estop;
  const why = [frame.estop_reason, frame.estop_by ? `by ${frame.estop_by}` : ""].filter(Boolean).join(" — ");
  $("estop-why").textContent = why ? `: ${why}` : "";
  // A gone cell greys the page and its controls (the E-STOP stays live: it is sent anyway).
  const gone = hello.mode === "live" && !frame.connected;
  document.body.classList.toggle("gone", gone);
  for (const el of document.querySelectorAll("#dispatch select, #dispatch button")) el.disabled = gone;
  $("release").disabled = gone;
  $("release").hidden = !frame.estop || hello.read_only;
  if (frame.replay) {
    const r = frame.replay;
    const slider = $("replay-slider");
    slider.max = String(r.duration_s);
    if (!slider.matches(":active")) slider.value = String(r.t_s);
    $("replay-time").textContent = `${r.t_s.toFixed(1)} / ${r.duration_s.toFixed(1)} s`;
    $("replay-play").textContent = r.playing ? "pause" : "play";
    renderReplay(hello, r);
  }
}

// The rate is the frames of the last second (a sliding window): those that arrived within the
// last second and were sent (the server's stamp) within the second before the newest of them.
// A page that was busy (its first seconds: WebGL starting) gets the frames it missed in one
// burst; counted by arrival alone, that burst read as 18 Hz and more at --rate 10. Shown once
// the page has listened for a whole second; recomputed on a timer, so it falls to 0 when
// frames stop. arrivals: [[arrived ms (performance.now), stamp s (Unix)], ...], oldest first.
function framesInLastSecond(arrivals, now) {
  const recent = arrivals.filter(([at]) => at > now - 1000 && at <= now);
  if (!recent.length) return 0;
  const newest = Math.max(...recent.map(([, stamp]) => stamp));
  return recent.filter(([, stamp]) => stamp > newest - 1).length;
}
stats.framesInLastSecond = framesInLastSecond; // for tests: the rule, on any arrivals

function showRate() {
  const now = performance.now();
  while (stats.times.length && now - stats.times[0][0] > 1000) stats.times.shift();
  if (stats.firstAt == null || now - stats.firstAt < 1000) return;
  stats.rate = framesInLastSecond(stats.times, now);
  $("rate").textContent = `${stats.rate} Hz`;
}
setInterval(showRate, 250);

function connect() {
  const scheme = window.location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${scheme}://${window.location.host}/ws`);
  ws.onopen = () => { stats.socket = "open"; };
  ws.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "hello") { stats.times = []; stats.firstAt = null; onHello(message); }
    else if (message.type === "frame") onFrame(message);
  };
  ws.onclose = () => {
    stats.socket = "closed";
    // A refused socket (no login, or it expired) closes before it opened: ask why.
    fetch("/api/frame").then((r) => { if (r.status === 401) window.location.assign("/login"); }, () => {});
    showBanner("the console server has gone; reconnecting…");
    setTimeout(connect, 2000);
  };
}

$("estop").addEventListener("click", async () => {
  stats.estopClickedAt = Date.now(); // Unix ms: when the page took the click
  try {
    await post("/api/estop", { engage: true });
  } catch (err) {
    warn(`e-stop not sent: ${err.message}`);
    return;
  }
  // The e-stop is a put nobody answers: if no robot shows it soon, say so loudly
  // (a cell gone, or an identity the cell does not let stop it).
  setTimeout(() => {
    if (!(stats.last && stats.last.estop)) {
      warn("e-stop sent, but no robot reports it: check the cell and this console's identity");
    }
  }, 1500);
});
$("release").addEventListener("click", () => $("release-dialog").showModal());
$("logout").addEventListener("click", async () => {
  try {
    await post("/api/logout", {});
  } finally {
    window.location.assign("/login");
  }
});
$("release-dialog").addEventListener("close", async () => {
  if ($("release-dialog").returnValue !== "release") return;
  try {
    await post("/api/estop", { engage: false, confirm: true });
  } catch (err) {
    warn(`release not sent: ${err.message}`);
  }
});
$("dispatch").addEventListener("submit", async (event) => {
  event.preventDefault();
  const out = $("job-result");
  const job = { robot: $("job-robot").value, pick: $("job-pick").value, place: $("job-place").value };
  out.textContent = "sending…";
  try {
    const reply = await post("/api/jobs", job);
    out.textContent = `sent ${reply.job_id} to ${reply.robot} (queued ${reply.queued})`;
    out.dataset.job = reply.job_id;
  } catch (err) {
    out.textContent = `refused: ${err.message}`;
    delete out.dataset.job;
  }
});
$("replay-play").addEventListener("click", () => {
  const playing = stats.last && stats.last.replay && stats.last.replay.playing;
  post("/api/replay", { type: playing ? "pause" : "play" }).catch((err) => warn(err.message));
});
$("replay-slider").addEventListener("input", (event) => {
  post("/api/replay", { type: "seek", t_s: Number(event.target.value) }).catch((err) => warn(err.message));
});
$("replay-speed").addEventListener("change", (event) => {
  post("/api/replay", { type: "speed", value: Number(event.target.value) }).catch((err) => warn(err.message));
});

// Frames stop without the socket closing (a stuck server): say so rather than freeze.
setInterval(() => {
  const period = stats.hello ? stats.hello.period_s * 1000 : 100;
  if (stats.socket === "open" && stats.lastAt && performance.now() - stats.lastAt > Math.max(2000, 10 * period)) {
    showBanner(`no update from the console for ${((performance.now() - stats.lastAt) / 1000).toFixed(0)} s`);
  }
}, 500);

connect();
