// The operator page: a station's jobs with their live progress, and one job's images, PSF
// overlay, report and provenance. Everything is read from the API with the station token of
// this tab (sessionStorage) in the Authorization header, never in a URL: the event streams are
// read with fetch() because EventSource cannot send that header, and the images are fetched
// as blobs for the same reason.
"use strict";

const TOKEN_KEY = "svdeblur.token";
// At most this many event streams at once (a browser opens 6 connections per origin).
const MAX_STREAMS = 4;
const LIST_REFRESH_MS = 5000;
const FINAL = ["successful", "failed", "dismissed"];

// The service's root, behind a proxy's path prefix too: the page is served at
// <root>/jobs or <root>/jobs/{id}.
const match = location.pathname.match(/^(.*)\/jobs(?:\/([^/]+))?$/);
const root = match ? match[1] : "";
const jobId = match && match[2] ? decodeURIComponent(match[2]) : null;

const $ = (id) => document.getElementById(id);

class SignInNeeded extends Error {}

function pageUrl(id) {
  return root + "/jobs" + (id ? "/" + encodeURIComponent(id) : "") + "?f=html";
}

function showError(message) {
  $("error").textContent = message;
  $("error").hidden = !message;
}

// A request to the API with the token; a 401 shows the sign-in form.
async function api(path, options = {}) {
  const headers = { Accept: options.accept || "application/json" };
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (token) headers.Authorization = "Bearer " + token;
  const response = await fetch(root + path, { method: options.method || "GET", headers });
  if (response.status === 401) {
    showSignIn(token ? "The service does not know this token: sign in again." :
      "This service needs a station token.");
    throw new SignInNeeded();
  }
  if (!response.ok) {
    const problem = await response.json().catch(() => ({}));
    const error = new Error(problem.detail || response.status + " " + response.statusText);
    error.status = response.status;
    throw error;
  }
  return response;
}

const json = async (path) => (await api(path)).json();

function showSignIn(reason) {
  $("signin-reason").textContent = reason;
  $("signin").hidden = false;
  $("list-view").hidden = true;
  $("job-view").hidden = true;
  $("signout").hidden = true;
  $("token").focus();
}

// Calls onStatus with every statusInfo of the job's event stream, until the stream ends.
async function follow(id, onStatus) {
  const response = await api("/jobs/" + encodeURIComponent(id) + "/events",
    { accept: "text/event-stream" });
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value.replace(/\r\n?/g, "\n");
    let end;
    while ((end = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      const data = block.split("\n").filter((l) => l.startsWith("data:"))
        .map((l) => l.slice(5).replace(/^ /, "")).join("\n");
      if (data) onStatus(JSON.parse(data));
    }
  }
}

function expected(job) {
  if (job.expectedSeconds == null) return "\u2014";
  return "about " + job.expectedSeconds.toFixed(1) + " s" +
    (job.quality ? " (" + job.quality + ")" : "");
}

function elapsed(job) {
  if (!job.started) return "";
  const end = job.finished ? Date.parse(job.finished) : Date.now();
  return ((end - Date.parse(job.started)) / 1000).toFixed(1) + " s";
}

// An RFC 3339 stamp to the second, for reading.
const shortTime = (stamp) => stamp.replace("T", " ").replace(/\.\d+/, "");

function setState(el, status) {
  el.textContent = status;
  el.className = "state " + status;
}

// ---- The job list ----

const streams = new Set();

function jobRow(job) {
  const row = document.createElement("tr");
  row.dataset.job = job.jobID;
  const cells = ["id", "process", "status", "progress", "stage", "expected", "created"];
  for (const name of cells) {
    const cell = document.createElement("td");
    cell.className = name;
    row.appendChild(cell);
  }
  const link = document.createElement("a");
  link.href = pageUrl(job.jobID);
  link.textContent = job.jobID;
  row.cells[0].appendChild(link);
  const bar = document.createElement("progress");
  bar.max = 100;
  row.cells[3].append(bar, " ", document.createElement("span"));
  updateRow(row, job);
  return row;
}

function updateRow(row, job) {
  row.querySelector(".process").textContent = job.processID;
  const state = document.createElement("span");
  setState(state, job.status);
  row.querySelector(".status").replaceChildren(state);
  row.querySelector(".progress progress").value = job.progress;
  row.querySelector(".progress span").textContent = job.progress + " %";
  row.querySelector(".stage").textContent = job.stage || "";
  row.querySelector(".expected").textContent = expected(job);
  row.querySelector(".created").textContent = shortTime(job.created);
}

async function refreshList() {
  const list = await json("/jobs?limit=100");
  const body = $("jobs").tBodies[0];
  const rows = new Map([...body.rows].map((r) => [r.dataset.job, r]));
  body.replaceChildren(...list.jobs.map((job) => {
    const row = rows.get(job.jobID);
    if (!row) return jobRow(job);
    // A row followed by its stream keeps the stream's newer state.
    if (!streams.has(job.jobID)) updateRow(row, job);
    return row;
  }));
  $("no-jobs").hidden = list.jobs.length > 0;
  const unfinished = list.jobs.filter((j) => !FINAL.includes(j.status))
    .sort((a, b) => (b.status === "running") - (a.status === "running"));
  for (const job of unfinished) {
    if (streams.size >= MAX_STREAMS) break;
    if (streams.has(job.jobID)) continue;
    streams.add(job.jobID);
    follow(job.jobID, (status) => {
      const row = body.querySelector(`tr[data-job="${CSS.escape(status.jobID)}"]`);
      if (row) updateRow(row, status);
    }).catch(() => {}).finally(() => streams.delete(job.jobID));
  }
}

async function showList() {
  $("list-view").hidden = false;
  await refreshList();
  setInterval(() => refreshList().then(() => showError(""), (e) => {
    if (!(e instanceof SignInNeeded)) showError("Refreshing the list: " + e.message);
  }), LIST_REFRESH_MS);
}

// ---- One job ----

// The zoom and pan both images share: a scale and a translation in viewport pixels.
const view = { scale: 1, x: 0, y: 0 };

function applyView() {
  const box = document.querySelector(".viewport").getBoundingClientRect();
  // Keep the image over the viewport: no panning past its edges.
  view.scale = Math.min(Math.max(view.scale, 1), 64);
  const img = $("blurred");
  const height = img.naturalWidth ? box.width * img.naturalHeight / img.naturalWidth : box.height;
  view.x = Math.min(0, Math.max(view.x, box.width - box.width * view.scale));
  view.y = Math.min(0, Math.max(view.y, Math.min(0, box.height - height * view.scale)));
  const transform = `translate(${view.x}px, ${view.y}px) scale(${view.scale})`;
  for (const image of document.querySelectorAll(".viewport img")) image.style.transform = transform;
}

// Zooms by `factor` about the point (px, py) of the viewport.
function zoom(factor, px, py) {
  const scale = Math.min(Math.max(view.scale * factor, 1), 64);
  view.x = px - (px - view.x) * scale / view.scale;
  view.y = py - (py - view.y) * scale / view.scale;
  view.scale = scale;
  applyView();
}

function zoomAtCentre(factor) {
  const box = document.querySelector(".viewport").getBoundingClientRect();
  zoom(factor, box.width / 2, box.height / 2);
}

function setUpZoom() {
  $("zoom-in").onclick = () => zoomAtCentre(1.5);
  $("zoom-out").onclick = () => zoomAtCentre(1 / 1.5);
  $("zoom-reset").onclick = () => { view.scale = 1; view.x = 0; view.y = 0; applyView(); };
  for (const port of document.querySelectorAll(".viewport")) {
    port.addEventListener("wheel", (e) => {
      e.preventDefault();
      const box = port.getBoundingClientRect();
      zoom(Math.exp(-e.deltaY / 300), e.clientX - box.left, e.clientY - box.top);
    }, { passive: false });
    let last = null;
    port.addEventListener("pointerdown", (e) => {
      last = { x: e.clientX, y: e.clientY };
      try { port.setPointerCapture(e.pointerId); } catch { /* not a live pointer */ }
      port.classList.add("dragging");
    });
    port.addEventListener("pointermove", (e) => {
      if (!last) return;
      view.x += e.clientX - last.x;
      view.y += e.clientY - last.y;
      last = { x: e.clientX, y: e.clientY };
      applyView();
    });
    const stop = () => { last = null; port.classList.remove("dragging"); };
    port.addEventListener("pointerup", stop);
    port.addEventListener("pointercancel", stop);
  }
}

// Shows the image at `path` in `img` (fetched with the token); `note` tells why not.
async function loadImage(img, path, note) {
  try {
    const blob = await (await api(path, { accept: "image/png" })).blob();
    if (img.src) URL.revokeObjectURL(img.src);
    img.src = URL.createObjectURL(blob);
    await img.decode();
    note.textContent = "";
  } catch (e) {
    if (e instanceof SignInNeeded) throw e;
    note.textContent = e.message;
  }
}

// A JSON document as nested tables: keys on the left, values on the right.
function docTable(value) {
  if (value === null || typeof value !== "object") {
    const span = document.createElement("span");
    span.textContent = typeof value === "number" && !Number.isInteger(value) ?
      Number(value.toPrecision(6)).toString() : String(value);
    return span;
  }
  if (Array.isArray(value) && value.every((v) => v === null || typeof v !== "object")) {
    const span = document.createElement("span");
    span.textContent = value.length ? value.map((v) => docTable(v).textContent).join(", ") : "none";
    return span;
  }
  if (Object.keys(value).length === 0) return docTable("\u2014");
  const table = document.createElement("table");
  for (const [key, v] of Object.entries(value)) {
    const row = table.insertRow();
    row.insertCell().textContent = key;
    row.insertCell().appendChild(docTable(v));
  }
  return table;
}

let resultsShown = false;

async function showResults(job) {
  if (resultsShown || job.status !== "successful") return;
  resultsShown = true;
  const base = "/jobs/" + encodeURIComponent(job.jobID);
  const results = await json(base + "/results");
  const loads = [];
  if (results["restored.tiff"]) {
    loads.push(loadImage($("restored"), base + "/preview/restored", $("restored-note")));
  } else {
    $("restored-note").textContent = "(this process restores no image)";
  }
  if (results["psf_overlay.png"]) {
    loads.push(loadImage($("overlay"), base + "/results/psf_overlay.png", $("overlay-note")));
  } else {
    $("overlay-note").textContent = "No overlay in this job's results.";
  }
  if (results["report.json"]) {
    const report = await json(base + "/results/report.json");
    $("report").replaceChildren(docTable(report));
  } else {
    $("report").replaceChildren(docTable({ note: "this process writes no report" }));
  }
  $("provenance").replaceChildren(docTable(await json(base + "/provenance")));
  await Promise.all(loads);
}

function showStatus(job) {
  $("job-process").textContent = job.processID;
  setState($("job-state"), job.status);
  $("job-bar").value = job.progress;
  $("job-progress").textContent = job.progress + " %";
  $("job-stage").textContent = job.stage || "";
  $("job-expected").textContent = expected(job);
  $("job-message").textContent = job.message || "";
  $("job-times").textContent = "created " + shortTime(job.created) +
    (job.started ? ", started " + shortTime(job.started) : "") +
    (job.finished ? ", finished " + shortTime(job.finished) : "") +
    (job.started ? " (" + elapsed(job) + ")" : "");
  $("dismiss").disabled = job.status === "dismissed";
  if (job.status === "successful") {
    showResults(job).catch((e) => { if (!(e instanceof SignInNeeded)) showError(e.message); });
  } else if (job.status !== "running" && job.status !== "accepted") {
    $("restored-note").textContent = "(the job is " + job.status + ")";
  } else {
    $("restored-note").textContent = "(once the job is successful)";
  }
}

async function showJob(id) {
  $("job-view").hidden = false;
  $("job-id").textContent = id;
  document.title = "svdeblur job " + id;
  setUpZoom();
  const base = "/jobs/" + encodeURIComponent(id);
  $("dismiss").onclick = async () => {
    if (!confirm("Dismiss job " + id + "? A running job stops; a finished one loses its results.")) return;
    try {
      showStatus(await (await api(base, { method: "DELETE" })).json());
    } catch (e) {
      if (!(e instanceof SignInNeeded)) showError("Dismissing: " + e.message);
    }
  };
  const job = await json(base);
  showStatus(job);
  const blurred = $("blurred");
  blurred.addEventListener("load", () => {
    for (const port of document.querySelectorAll(".viewport")) {
      port.style.aspectRatio = blurred.naturalWidth + " / " + blurred.naturalHeight;
    }
    applyView();
  });
  loadImage(blurred, base + "/preview/blurred", $("blurred-note")).catch(() => {});
  if (!FINAL.includes(job.status)) {
    follow(id, showStatus).catch((e) => {
      if (!(e instanceof SignInNeeded)) showError("Following the job: " + e.message);
    });
  }
}

async function start() {
  $("signin").hidden = true;
  $("home").href = pageUrl(null);
  try {
    const signedIn = Boolean(sessionStorage.getItem(TOKEN_KEY));
    const shown = jobId ? showJob(jobId) : showList();
    await shown;
    $("station").textContent = signedIn ? "signed in with a station token" :
      "open mode: no token needed";
    $("signout").hidden = !signedIn;
  } catch (e) {
    if (!(e instanceof SignInNeeded)) showError(e.message);
  }
}

$("signin").addEventListener("submit", (e) => {
  e.preventDefault();
  sessionStorage.setItem(TOKEN_KEY, $("token").value.trim());
  location.reload();
});

$("signout").addEventListener("click", () => {
  sessionStorage.removeItem(TOKEN_KEY);
  location.reload();
});

start();
