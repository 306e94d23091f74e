// edge-ground viewer: polls the JSON API (docs/ground.md) and draws what the drones sent.
// Everything a drone sent is shown as text (textContent), never as markup.
"use strict";

const POLL_MS = 2000;
const PAGE = 120;
const SVG = "http://www.w3.org/2000/svg";
const $ = (id) => document.getElementById(id);

const state = {
  me: null, vehicle: null, order: "captured", items: [], next: null, tiles: new Map(),
  selected: null, gridKey: null, timer: null, first: true,
};

class AuthError extends Error {}

async function api(path, options = {}) {
  const r = await fetch(path, { credentials: "same-origin", cache: "no-store", ...options });
  if (r.status === 401) { throw new AuthError("log in"); }
  const body = await r.json().catch(() => ({}));
  if (!r.ok) { throw new Error(body.error || `HTTP ${r.status}`); }
  return body;
}

// -- formatting -----------------------------------------------------------------------------

const num = (v, digits = 3) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));
const short = (v) => (v === null || v === undefined ? "–" : Math.abs(v) >= 100 ? Number(v).toFixed(0) : Number(v).toFixed(2));
function utc(sec, withDate = true) {
  if (sec === null || sec === undefined) { return "–"; }
  const s = new Date(sec * 1000).toISOString();
  return (withDate ? s.slice(0, 10) + " " : "") + s.slice(11, 19) + " UTC";
}
function age(sec) {
  if (sec === null || sec === undefined) { return "never"; }
  if (sec < 1) { return "just now"; }
  if (sec < 120) { return `${Math.round(sec)} s ago`; }
  if (sec < 7200) { return `${Math.round(sec / 60)} min ago`; }
  return `${(sec / 3600).toFixed(1)} h ago`;
}
function bytes(b) {
  if (b === null || b === undefined) { return "–"; }
  if (b < 1024) { return `${Math.round(b)} B`; }
  if (b < 1048576) { return `${(b / 1024).toFixed(1)} kB`; }
  return `${(b / 1048576).toFixed(2)} MB`;
}
function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) { e.className = cls; }
  if (text !== undefined) { e.textContent = text; }
  return e;
}
function svg(tag, attrs = {}, text) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) { e.setAttribute(k, v); }
  if (text !== undefined) { e.textContent = text; }
  return e;
}
const kfUrl = (id) => `/v1/vehicles/${encodeURIComponent(state.vehicle)}/keyframes/${encodeURIComponent(id)}`;
const score = (k) => (k.sc_semantic !== null && k.sc_semantic !== undefined ? k.sc_semantic : k.sc_quality);
// Keyframe colour by score within [lo, hi] (scores are not on one scale): grey (none), blue (low) to orange (high).
function scoreColour(s, lo = 0, hi = 1) {
  if (s === null || s === undefined) { return "#9aa4ae"; }
  const x = hi > lo ? Math.max(0, Math.min(1, (s - lo) / (hi - lo))) : 1;
  return `hsl(${Math.round(210 - 180 * x)}, 75%, ${Math.round(48 - 6 * x)}%)`;
}

// -- log in / out -----------------------------------------------------------------------------

function showLogin(message) {
  clearTimeout(state.timer);
  state.me = null;
  $("app").hidden = true;
  $("detail").hidden = true;
  $("logout").hidden = true;
  $("open-form").hidden = true;
  $("vehicles").replaceChildren();
  $("whoami").textContent = "";
  $("login").hidden = false;
  $("login-error").textContent = message || "";
  $("token").focus();
}

async function login(token) {
  const r = await fetch("/v1/session", {
    method: "POST", credentials: "same-origin", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ token }),
  });
  if (!r.ok) {
    const body = await r.json().catch(() => ({}));
    showLogin(r.status === 401 ? "That token is not known here." : body.error || `HTTP ${r.status}`);
    return false;
  }
  return true;
}

async function start() {
  // A link may carry the token in its fragment (#token=...): it never reaches a server log.
  const m = location.hash.match(/^#token=(.+)$/);
  if (m) {
    history.replaceState(null, "", location.pathname + location.search);
    if (!(await login(decodeURIComponent(m[1])))) { return; }
  }
  try {
    state.me = await api("/v1/me");
  } catch (e) {
    if (e instanceof AuthError) { showLogin(); return; }
    setStatus(`ground unreachable: ${e.message}`, true);
    state.timer = setTimeout(start, POLL_MS);
    return;
  }
  $("login").hidden = true;
  $("app").hidden = false;
  $("logout").hidden = state.me.open;
  $("open-form").hidden = false;
  $("whoami").textContent = state.me.open ? "open ground (no authentication)"
    : `${state.me.kind} ${state.me.name}` + (state.me.vehicles ? "" : " · all vehicles");
  await poll();
  // ?open=FILE_URL: a link from a ground station's CAMERA_IMAGE_CAPTURED opens that keyframe.
  const wanted = new URLSearchParams(location.search).get("open");
  if (wanted) { openFileUrl(wanted); }
}

async function openFileUrl(fileUrl) {
  try {
    const r = await api(`/v1/resolve?file_url=${encodeURIComponent(fileUrl)}`);
    selectVehicle(r.vehicle, true);
    await showDetail(r.id);
  } catch (e) {
    if (e instanceof AuthError) { showLogin(); return; }
    setStatus(`${fileUrl}: ${e.message}`, true);
  }
}

// -- polling --------------------------------------------------------------------------------------

function setStatus(text, error = false) {
  $("status").textContent = text;
  $("status").className = error ? "error" : "";
}

async function poll() {
  clearTimeout(state.timer);
  try {
    const v = await api("/v1/vehicles");
    renderVehicles(v);
    const entry = v.vehicles.find((x) => x.vehicle === state.vehicle);
    if (entry) {
      const stats = await api(`/v1/vehicles/${encodeURIComponent(state.vehicle)}/stats`);
      renderHealth(stats);
      const key = [state.vehicle, state.order, entry.keyframes, entry.last_received, entry.duplicates].join("|");
      if (key !== state.gridKey) {
        await refreshKeyframes();
        state.gridKey = key;
      }
    }
    $("empty").hidden = !!(entry && entry.keyframes);
    setStatus(`updated ${utc(v.now, false)} · every ${POLL_MS / 1000} s`);
  } catch (e) {
    if (e instanceof AuthError) { showLogin("Your session ended; log in again."); return; }
    setStatus(`ground unreachable (${e.message}); retrying`, true);
  }
  state.timer = setTimeout(poll, POLL_MS);
}

function renderVehicles(v) {
  const nav = $("vehicles");
  if (!state.vehicle || !v.vehicles.some((x) => x.vehicle === state.vehicle)) {
    const withKf = v.vehicles.find((x) => x.keyframes > 0) || v.vehicles[0];
    selectVehicle(withKf ? withKf.vehicle : null, false);
  }
  nav.replaceChildren();
  for (const x of v.vehicles) {
    const b = el("button", x.vehicle === state.vehicle ? "active" : "", x.vehicle);
    b.type = "button";
    b.dataset.vehicle = x.vehicle;
    b.append(el("span", "badge", `${x.keyframes}` + (x.refusals ? ` · ${x.refusals} refused` : "")));
    b.addEventListener("click", () => { selectVehicle(x.vehicle, true); });
    nav.append(b);
  }
  if (v.unidentified && v.unidentified.refusals) {
    nav.append(el("span", "unidentified", `${v.unidentified.refusals} refused from unidentified senders`));
  }
  if (!v.vehicles.length) { nav.append(el("span", "unidentified", "no vehicle has sent anything yet")); }
}

function selectVehicle(vehicle, now) {
  if (vehicle === state.vehicle) { return; }
  state.vehicle = vehicle;
  state.items = [];
  state.next = null;
  state.gridKey = null;
  state.first = true;
  state.tiles.clear();
  $("grid").replaceChildren();
  $("track").replaceChildren();
  closeDetail();
  $("health-vehicle").textContent = vehicle || "";
  if (now) { poll(); }
}

// -- link health ------------------------------------------------------------------------------------

function renderHealth(s) {
  const dl = $("health-figures");
  dl.replaceChildren();
  const since = s.last_arrival === null ? null : s.now - s.last_arrival;
  const rows = [
    ["last received", s.last_arrival === null ? "never" : `${age(since)} (${utc(s.last_arrival, false)})`,
      since === null || since > 60 ? "stale" : ""],
    ["keyframes/s", `${num(s.rates.last_minute.items_per_s, 2)} last min · ${num(s.rates.window.items_per_s, 2)} over ${Math.round(s.window_s / 60)} min`],
    ["bytes/s", `${bytes(s.rates.last_minute.bytes_per_s)}/s last min · ${bytes(s.rates.window.bytes_per_s)}/s over ${Math.round(s.window_s / 60)} min`],
    ["stored", `${s.keyframes} keyframes, ${bytes(s.stored_bytes)}`],
    ["duplicates", `${s.duplicates} (re-sent, stored once)`],
    ["refusals", `${s.refusals.total}`, s.refusals.total ? "stale" : ""],
  ];
  for (const [k, v, cls] of rows) {
    dl.append(el("dt", "", k));
    dl.append(el("dd", cls || "", v));
  }
  spark($("spark-items"), s.bins.items, s.bins.duplicates, s);
  spark($("spark-bytes"), s.bins.bytes, null, s);
  const ul = $("refusals");
  ul.replaceChildren();
  for (const r of s.refusals.by_code) {
    const li = el("li", "bad", `${r.count} × ${r.code} ${r.meaning} (last ${age(s.now - r.last)})`);
    li.title = r.error;
    ul.append(li);
  }
}

function spark(box, values, extra, s) {
  box.replaceChildren();
  const n = values.length;
  const max = Math.max(1, ...values.map((v, i) => v + (extra ? extra[i] : 0)));
  const w = 300 / n;
  values.forEach((v, i) => {
    const t0 = s.start + i * s.bin_s;
    const h = (v / max) * 40;
    const r = svg("rect", { x: i * w, y: 40 - h, width: Math.max(w - 0.5, 0.5), height: h });
    r.append(svg("title", {}, `${utc(t0, false)}: ${v}` + (extra ? ` new, ${extra[i]} duplicate` : " bytes")));
    box.append(r);
    if (extra && extra[i]) {
      const d = (extra[i] / max) * 40;
      box.append(svg("rect", { class: "dup", x: i * w, y: 40 - h - d, width: Math.max(w - 0.5, 0.5), height: d }));
    }
  });
}

// -- the grid ----------------------------------------------------------------------------------------

async function refreshKeyframes() {
  const veh = encodeURIComponent(state.vehicle);
  const [page, track] = await Promise.all([
    api(`/v1/vehicles/${veh}/keyframes?limit=${PAGE}&order=${state.order}`),
    api(`/v1/vehicles/${veh}/track`),
  ]);
  // The newest page replaces the head of the list; older pages loaded with "older" stay.
  const ids = new Set(page.keyframes.map((k) => k.id));
  const rest = state.items.length > PAGE ? state.items.slice(PAGE).filter((k) => !ids.has(k.id)) : [];
  state.items = page.keyframes.concat(rest);
  if (!rest.length) { state.next = page.next; }
  renderGrid();
  drawTrack(track);
}

async function loadOlder() {
  if (!state.next) { return; }
  const veh = encodeURIComponent(state.vehicle);
  const page = await api(`/v1/vehicles/${veh}/keyframes?limit=${PAGE}&order=${state.order}&before=${encodeURIComponent(state.next)}`);
  const ids = new Set(state.items.map((k) => k.id));
  state.items = state.items.concat(page.keyframes.filter((k) => !ids.has(k.id)));
  state.next = page.next;
  renderGrid();
}

function tile(k) {
  const f = el("figure", "tile");
  f.dataset.id = k.id;
  const img = el("img");
  img.loading = "lazy";
  img.alt = `keyframe ${k.id}`;
  img.src = k.image_url;
  const cap = el("figcaption");
  cap.append(el("span", "", utc(k.created, false)));
  const b = el("b", "", short(score(k)));
  b.title = k.sc_semantic !== null && k.sc_semantic !== undefined ? "semantic score" : "quality score";
  cap.append(b);
  f.append(img, cap);
  f.title = `${k.base_reason || ""} frame ${k.frame ?? "?"}`;
  f.addEventListener("click", () => { showDetail(k.id); });
  return f;
}

function renderGrid() {
  const grid = $("grid");
  const keep = new Set(state.items.map((k) => k.id));
  for (const [id, node] of state.tiles) {
    if (!keep.has(id)) { node.remove(); state.tiles.delete(id); }
  }
  let prev = null;
  for (const k of state.items) {
    let node = state.tiles.get(k.id);
    if (!node) {
      node = tile(k);
      if (!state.first) { node.classList.add("new"); }
      state.tiles.set(k.id, node);
    }
    node.classList.toggle("selected", k.id === state.selected);
    if (prev === null ? grid.firstChild !== node : prev.nextSibling !== node) {
      grid.insertBefore(node, prev === null ? grid.firstChild : prev.nextSibling);
    }
    prev = node;
  }
  state.first = false;
  $("count").textContent = `${state.items.length}${state.next ? "+" : ""}`;
  $("more").hidden = !state.next;
}

// -- the track ---------------------------------------------------------------------------------------

function drawTrack(track) {
  const box = $("track");
  box.replaceChildren();
  const W = 600, H = 420, P = 28;
  const geo = track.points.filter((p) => p.lat !== null && p.lon !== null);
  const pts = geo.length ? geo : track.points.filter((p) => p.ned);
  $("track-frame").textContent = geo.length ? "(lat/lon, north up)" : pts.length ? "(local NED, north up)" : "";
  $("track-note").textContent = pts.length < track.keyframes
    ? `${track.keyframes - pts.length} of ${track.keyframes} keyframes came without a position.` : "";
  if (!pts.length) {
    box.append(svg("text", { x: W / 2, y: H / 2, "text-anchor": "middle" }, "no poses yet"));
    return;
  }
  // Metres east (x) and north (y) of the first point: equirectangular about it (a flight is small).
  const lat0 = geo.length ? pts[0].lat : 0, lon0 = geo.length ? pts[0].lon : 0;
  const kx = 111320 * Math.cos((lat0 * Math.PI) / 180), ky = 110574;
  const xy = pts.map((p) => (geo.length ? [(p.lon - lon0) * kx, (p.lat - lat0) * ky] : [p.ned[1], p.ned[0]]));
  const xs = xy.map((q) => q[0]), ys = xy.map((q) => q[1]);
  const minx = Math.min(...xs), maxx = Math.max(...xs), miny = Math.min(...ys), maxy = Math.max(...ys);
  const span = Math.max(maxx - minx, maxy - miny, 1);
  const scale = Math.min((W - 2 * P) / Math.max(maxx - minx, span / 10), (H - 2 * P) / Math.max(maxy - miny, span / 10));
  const cx = (minx + maxx) / 2, cy = (miny + maxy) / 2;
  const sx = (x) => W / 2 + (x - cx) * scale, sy = (y) => H / 2 - (y - cy) * scale;
  box.append(svg("path", { class: "path", d: xy.map((q, i) => `${i ? "L" : "M"}${sx(q[0]).toFixed(1)},${sy(q[1]).toFixed(1)}`).join(" ") }));
  box.append(svg("rect", { class: "start", x: sx(xy[0][0]) - 7, y: sy(xy[0][1]) - 7, width: 14, height: 14 }));
  const last = xy[xy.length - 1];
  box.append(svg("circle", { class: "latest", cx: sx(last[0]), cy: sy(last[1]), r: 10 }));
  const scores = pts.map((p) => p.score).filter((v) => v !== null && v !== undefined);
  const lo = Math.min(0, ...scores), hi = Math.max(1, ...scores);
  pts.forEach((p, i) => {
    const c = svg("circle", {
      class: "kf" + (p.id === state.selected ? " selected" : ""), cx: sx(xy[i][0]), cy: sy(xy[i][1]), r: 5,
      fill: scoreColour(p.score, lo, hi), "data-id": p.id,
    });
    c.append(svg("title", {}, `${utc(p.created, false)} · score ${short(p.score)}` + (p.alt !== null ? ` · ${num(p.alt, 1)} m` : "")));
    c.addEventListener("click", () => { showDetail(p.id); });
    box.append(c);
  });
  // A scale bar of a round length, about a fifth of the width.
  const target = (W / 5) / scale;
  const pow = 10 ** Math.floor(Math.log10(target));
  const len = [1, 2, 5, 10].map((m) => m * pow).reverse().find((v) => v <= target) || pow;
  box.append(svg("line", { class: "scale", x1: P, y1: H - 12, x2: P + len * scale, y2: H - 12 }));
  box.append(svg("text", { x: P, y: H - 18 }, len >= 1000 ? `${len / 1000} km` : `${len} m`));
  box.append(svg("text", { x: W - P, y: 16, "text-anchor": "end" }, "N ↑"));
}

// -- the detail panel -------------------------------------------------------------------------------

function closeDetail() {
  state.selected = null;
  $("detail").hidden = true;
  document.body.classList.remove("with-detail");
  document.querySelectorAll(".tile.selected, #track .kf.selected").forEach((n) => n.classList.remove("selected"));
}

function step(delta) {
  const i = state.items.findIndex((k) => k.id === state.selected);
  const k = state.items[i + delta];
  if (i >= 0 && k) { showDetail(k.id); }
}

async function showDetail(id) {
  let k;
  try {
    k = await api(kfUrl(id));
  } catch (e) {
    if (e instanceof AuthError) { showLogin("Your session ended; log in again."); return; }
    setStatus(`keyframe ${id}: ${e.message}`, true);
    return;
  }
  state.selected = id;
  document.querySelectorAll(".tile").forEach((n) => n.classList.toggle("selected", n.dataset.id === id));
  document.querySelectorAll("#track .kf").forEach((n) => n.classList.toggle("selected", n.dataset.id === id));
  $("detail-title").textContent = `${k.vehicle} / ${k.id}`;
  $("detail-img").src = k.image_url;
  $("detail-mask").hidden = !k.has_mask || !$("show-mask").checked;
  $("mask-toggle").hidden = !k.has_mask;
  if (k.has_mask) { $("detail-mask").src = `${k.url}/mask`; } else { $("detail-mask").removeAttribute("src"); }
  const words = $("words");
  words.replaceChildren();
  for (const w of k.words || []) {
    const li = el("li", "", w.text);
    if (w.conf !== undefined) { li.title = `confidence ${num(w.conf, 2)}`; }
    words.append(li);
  }
  $("detail-words").hidden = !(k.words && k.words.length);
  if (k.words_by) { $("detail-words").querySelector("h3").textContent = `Words read (${k.words_by})`; }
  const p = k.pose || {};
  const rec = k.received || {};
  const groups = [
    ["Time", [
      ["captured (drone clock)", utc(k.created)],
      ["autopilot clock", k.time_utc_us ? utc(k.time_utc_us / 1e6) : "–"],
      ["camera stream time", k.t === null ? "–" : `${num(k.t, 3)} s`],
      ["received", `${utc(rec.time)} via ${rec.via || "?"}`],
    ]],
    ["Pose", [
      ["lat, lon", p.lat !== undefined ? `${num(p.lat, 7)}, ${num(p.lon, 7)}` : "–"],
      ["altitude", p.alt !== undefined ? `${num(p.alt, 1)} m AMSL` + (p.relative_alt !== undefined ? `, ${num(p.relative_alt, 1)} m above home` : "") : "–"],
      ["NED", p.ned ? `${p.ned.map((v) => num(v, 2)).join(", ")} m` + (p.ned_source ? ` (${p.ned_source})` : "") : "–"],
      ["roll, pitch, yaw", p.rpy_deg ? `${p.rpy_deg.map((v) => num(v, 1)).join("°, ")}°` : "–"],
      ["pose age", p.max_age_s !== undefined ? `${num(p.max_age_s, 2)} s` + (p.extrapolated ? " (extrapolated)" : "") : "–"],
    ]],
    ["Scores", [
      ["semantic (text)", num(k.sc_semantic)],
      ["quality", num(k.sc_quality)],
      ["text in frame", k.text_fraction === null ? "–" : `${num(100 * k.text_fraction, 2)} %`],
      ["blur, brightness (raw)", `${num(k.blur, 1)}, ${k.brightness === null ? "–" : Number(k.brightness).toPrecision(3)}`],
      ["priority", num(k.priority)],
    ]],
    ["Selection", [
      ["base keyframe replaced", k.base_frame === null ? "–" : `frame ${k.base_frame} (${k.base_reason || "?"})`],
      ["chosen frame", k.frame === null ? "–" : `frame ${k.frame}` + (k.base_frame !== null ? ` (${k.frame - k.base_frame >= 0 ? "+" : ""}${k.frame - k.base_frame} from the base)` : "")
        + (k.source_frame !== null ? `, camera frame ${k.source_frame}` : "")],
      ["window", k.window ? `frames ${k.window[0]}–${k.window[1]}, ${k.evaluated ?? "?"} through the model` : "–"],
      ["mode", k.mode || "–"],
      ["model", k.model || "–"],
    ]],
    ["Delivery", [
      ["bytes", `${bytes(k.bytes)}` + (k.reencoded ? " (re-encoded for the link)" : "")],
      ["duplicates", `${k.duplicates}`],
      ["payload SHA-256", k.payload_sha256 || "–"],
    ]],
  ];
  const dl = $("detail-fields");
  dl.replaceChildren();
  for (const [title, rows] of groups) {
    dl.append(el("dt", "group", title));
    for (const [name, value] of rows) {
      dl.append(el("dt", "", name));
      dl.append(el("dd", "", value));
    }
  }
  $("detail-raw").textContent = JSON.stringify({ meta: k.meta, extra: k.extra }, null, 1);
  $("detail").hidden = false;
  document.body.classList.add("with-detail");
}

// -- wiring -------------------------------------------------------------------------------------------

document.addEventListener("DOMContentLoaded", () => {
  $("login-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    if (await login($("token").value)) { $("token").value = ""; start(); }
  });
  $("logout").addEventListener("click", async () => {
    await fetch("/v1/session/logout", { method: "POST", credentials: "same-origin" });
    showLogin("Logged out.");
  });
  $("order").addEventListener("change", () => {
    state.order = $("order").value;
    const v = state.vehicle;
    state.vehicle = null;
    selectVehicle(v, true);
  });
  $("open-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    if ($("open-url").value.trim()) { openFileUrl($("open-url").value.trim()); }
  });
  $("more").addEventListener("click", () => { loadOlder().catch((e) => setStatus(e.message, true)); });
  $("close").addEventListener("click", closeDetail);
  $("prev").addEventListener("click", () => step(-1));
  $("next").addEventListener("click", () => step(1));
  $("show-mask").addEventListener("change", () => { $("detail-mask").hidden = !$("show-mask").checked; });
  document.addEventListener("keydown", (ev) => {
    if ($("detail").hidden) { return; }
    if (ev.key === "Escape") { closeDetail(); } else if (ev.key === "ArrowLeft") { step(-1); } else if (ev.key === "ArrowRight") { step(1); }
  });
  start();
});
