// The operator's page: LERs and their status, a map of the chosen user's beam pattern, the
// precoder's figures. Everything comes from this server's API (nothing from outside):
// GET /lers, GET /methods, POST /precoder, GET /ler/{ler_id}/pattern (PNG; its X-Pattern-*
// headers give the map's pixel box and extent, which turn a click into a position).
"use strict";

const $ = (id) => document.getElementById(id);
const KEY_STORE = "ler-precoder-api-key";
const state = {
  ler: null, window: null, box: null, extent: null, user: null, seq: 0, key: null, radios: {},
};

function setStatus(text, isError = false) {
  $("status").textContent = text;
  $("status").className = isError ? "error" : "";
}

function headers(extra = {}) {
  const key = $("api-key").value.trim();
  return key ? { ...extra, "X-API-Key": key } : extra;
}

// Return the fetch response; throw an Error with the API's error message if it failed.
async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: headers(options.headers) });
  if (!response.ok) {
    let message = `${response.status} ${response.statusText}`;
    try {
      const body = await response.json();
      message = `${response.status} ${body.error.code}: ${body.error.message}`;
    } catch (_) { /* not the JSON error shape: keep the status line */ }
    throw new Error(message);
  }
  return response;
}

function numbers(header) {
  return header.split(",").map(Number);
}

function cell(row, text, className) {
  const td = row.insertCell();
  td.textContent = text === null || text === undefined ? "-" : String(text);
  if (className) td.className = className;
  return td;
}

async function loadMethods() {
  const body = await (await api("methods")).json();
  const select = $("method");
  const chosen = select.value;
  select.replaceChildren();
  for (const name of body.methods) {
    const heavy = body.heavy.includes(name) ? " (slow)" : "";
    select.add(new Option(name + heavy, name));
  }
  // The best certified answer when the server has it, else the API's default.
  const preferred = body.methods.includes("auto") ? "auto" : body.default;
  select.value = body.methods.includes(chosen) ? chosen : preferred;
}

async function loadLers() {
  const body = await (await api("lers")).json();
  const tbody = $("lers").tBodies[0];
  tbody.replaceChildren();
  let first = null;
  for (const ler of body.lers) {
    const row = tbody.insertRow();
    row.dataset.ler = ler.ler_id;
    const radio = document.createElement("input");
    radio.type = "radio";
    radio.name = "ler";
    radio.value = ler.ler_id;
    radio.disabled = ler.status !== "ready";
    radio.checked = ler.ler_id === state.ler;
    radio.addEventListener("change", () => chooseLer(ler.ler_id));
    row.insertCell().append(radio);
    cell(row, ler.ler_id);
    cell(row, ler.status, ler.status).title = ler.message || "";
    cell(row, ler.unit);
    cell(row, ler.threshold_db);
    cell(row, ler.samples);
    cell(row, ler.rank);
    state.radios[ler.ler_id] = ler.radio;
    if (first === null && ler.status === "ready") first = ler.ler_id;
  }
  return first;
}

async function start() {
  state.key = $("api-key").value.trim();
  try {
    const [, first] = await Promise.all([loadMethods(), loadLers()]);
    if (first === null) {
      setStatus("no LER is ready: run the precompute (python -m precompute)", true);
      return;
    }
    await chooseLer(state.ler && document.querySelector(`input[value="${state.ler}"]:not(:disabled)`)
      ? state.ler : first);
  } catch (error) {
    setStatus(`could not load the LERs: ${error.message}`, true);
  }
}

async function chooseLer(lerId) {
  state.ler = lerId;
  state.window = null;
  const radio = document.querySelector(`input[name="ler"][value="${lerId}"]`);
  if (radio) radio.checked = true;
  await place(null);
}

function patternQuery(user) {
  const query = new URLSearchParams({ method: $("method").value });
  const threshold = $("threshold").value.trim();
  if (threshold !== "") query.set("threshold_db", threshold);
  if (user !== null) query.set("user", user.join(","));
  if (state.window !== null) query.set("window", state.window.join(","));
  const width = Math.round(Math.min(Math.max($("view").clientWidth, 480), 1400));
  query.set("width", String(width));
  return query;
}

async function loadMap(user, seq) {
  const path = `ler/${encodeURIComponent(state.ler)}/pattern?${patternQuery(user)}`;
  const response = await api(path, { headers: { Accept: "image/png" } });
  const blob = await response.blob();
  if (seq !== state.seq) return null;
  const img = $("map");
  const previous = img.src;
  await new Promise((resolve, reject) => {
    img.onload = resolve;
    img.onerror = () => reject(new Error("the map is not a readable image"));
    img.src = URL.createObjectURL(blob);
  });
  if (previous.startsWith("blob:")) URL.revokeObjectURL(previous);
  state.box = numbers(response.headers.get("X-Pattern-Axes"));
  state.extent = numbers(response.headers.get("X-Pattern-Extent"));
  state.window = numbers(response.headers.get("X-Pattern-Window"));
  return numbers(response.headers.get("X-Pattern-User"));
}

async function loadFigures(user) {
  const body = { ler_id: state.ler, user: user, method: $("method").value };
  const threshold = $("threshold").value.trim();
  if (threshold !== "") body.threshold_db = Number(threshold);
  const response = await api("precoder", {
    method: "POST",
    headers: { "Content-Type": "application/json", Accept: "application/json" },
    body: JSON.stringify(body),
  });
  return response.json();
}

function showFigures(user, answer) {
  $("fig-user").textContent = `(${user.join(", ")})`;
  $("fig-user").dataset.x = String(user[0]);
  $("fig-user").dataset.y = String(user[1]);
  const chosen = answer.details && answer.details.chosen ? ` (${answer.details.chosen})` : "";
  $("fig-method").textContent = answer.method + chosen;
  $("fig-k").textContent = answer.k === null ? "-" : String(answer.k);
  $("fig-rank").textContent = answer.rank === null ? "-" : String(answer.rank);
  $("fig-user-power-db").textContent = answer.user_power_db.toFixed(3);
  $("fig-user-power").textContent = answer.user_power.toFixed(4);
  $("fig-max-ler-power-db").textContent = answer.max_ler_power_db.toFixed(2);
  $("fig-threshold-db").textContent = String(answer.threshold_db);
  $("fig-compute-ms").textContent = answer.compute_ms.toFixed(2);
  // Powers in the LER's own unit: relative to MRT, or absolute (W/m^2) with spherical spreading.
  const radio = state.radios[state.ler] || {};
  const absolute = radio.power_unit === "W/m^2";
  for (const span of document.querySelectorAll(".db-unit")) {
    span.textContent = absolute ? "dBW/m^2" : "dB";
  }
  $("fig-linear-unit").textContent = absolute ? "W/m^2" : "of MRT";
  const hardware = radio.hardware;
  let emitted = "ideal weights";
  if (hardware && answer.codes) {
    const gain = hardware.gain === "fixed" ? "phase-only" : `${hardware.gain.step_db} dB steps`;
    emitted = `${hardware.phase_bits}-bit phases, ${gain}; scale ${answer.scale.toPrecision(4)}`;
    if (answer.max_ler_power_hardware_db !== undefined) {
      emitted += `; with calibration errors <= ${answer.max_ler_power_hardware_db.toFixed(2)}` +
        ` (floor ${answer.calibration_floor_db.toFixed(2)})`;
    }
  }
  $("fig-hardware").textContent = emitted;
  const list = $("fig-warnings");
  list.replaceChildren(...answer.warnings.map((text) => {
    const item = document.createElement("li");
    item.textContent = text;
    return item;
  }));
  $("user-x").value = String(user[0]);
  $("user-y").value = String(user[1]);
  $("user-z").value = user.length > 2 ? String(user[2]) : "";
}

// Place the user (null: the server's default beside the LER), then show the map and figures.
async function place(user) {
  const seq = ++state.seq;
  setStatus("computing...");
  try {
    // The figures need the position: for the default user, the map's answer names it first.
    let figures;
    let shown = user;
    if (user === null) {
      shown = await loadMap(null, seq);
      if (shown === null) return;
      figures = await loadFigures(shown);
    } else {
      [figures] = await Promise.all([loadFigures(user), loadMap(user, seq)]);
    }
    if (seq !== state.seq) return;
    state.user = shown;
    showFigures(shown, figures);
    setStatus(`${state.ler}: click the map to move the user`);
    document.body.dataset.answers = String(Number(document.body.dataset.answers) + 1);
  } catch (error) {
    if (seq === state.seq) setStatus(error.message, true);
  }
}

function insideWindow(user) {
  const w = state.window;
  return w !== null && user[0] >= w[0] && user[0] <= w[1] && user[1] >= w[2] && user[1] <= w[3];
}

// The position under a click: pixels of the PNG -> the map's data coordinates.
function clickedPosition(event) {
  const img = $("map");
  const rect = img.getBoundingClientRect();
  const px = (event.clientX - rect.left) * img.naturalWidth / rect.width;
  const py = (event.clientY - rect.top) * img.naturalHeight / rect.height;
  const [left, top, width, height] = state.box;
  const [x0, x1, y0, y1] = state.extent;
  const fx = (px - left) / width;
  const fy = (py - top) / height;
  if (fx < 0 || fx > 1 || fy < 0 || fy > 1) return null;
  // Rounded to 1e-6 of the window: far below a pixel, and a short number to show and send.
  const digits = Math.max(0, Math.ceil(-Math.log10((x1 - x0) * 1e-6)));
  const round = (v) => Number(v.toFixed(Math.min(digits, 12)));
  const position = [round(x0 + fx * (x1 - x0)), round(y1 - fy * (y1 - y0))];
  // The map is the horizontal slice through the user: a click stays on it.
  if (state.user !== null && state.user.length > 2) position.push(state.user[2]);
  return position;
}

document.addEventListener("DOMContentLoaded", () => {
  $("api-key").value = sessionStorage.getItem(KEY_STORE) || "";
  $("api-key").addEventListener("change", () => {
    const key = $("api-key").value.trim();
    sessionStorage.setItem(KEY_STORE, key);
    if (key !== state.key) start();  // a second change event for the same key changes nothing
  });
  $("refresh").addEventListener("click", () => start());
  $("map").addEventListener("click", (event) => {
    if (state.box === null) return;
    const user = clickedPosition(event);
    if (user !== null) place(user);
  });
  $("place").addEventListener("submit", (event) => {
    event.preventDefault();
    const user = [Number($("user-x").value), Number($("user-y").value)];
    if ($("user-z").value.trim() !== "") user.push(Number($("user-z").value));
    if (!insideWindow(user)) state.window = null;  // reframe around the new user
    place(user);
  });
  for (const id of ["method", "threshold"]) {
    $(id).addEventListener("change", () => { if (state.user !== null) place(state.user); });
  }
  start();
});
