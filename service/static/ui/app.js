// densitrack's jobs page: lists jobs newest first, follows the unfinished ones through their
// server-sent events, shows the figures of succeeded ones, cancels, and submits the endpoints'
// OpenAPI examples as jobs. Only this origin is called; with API keys on, the key typed in is
// sent as a bearer token on every call (kept for this tab only, in sessionStorage).
"use strict";

const PAGE = 25;
const FINAL = new Set(["succeeded", "failed", "cancelled", "timed_out"]);
const $ = (id) => document.getElementById(id);
const state = { key: sessionStorage.getItem("densitrack-key") || "", jobs: new Map(), streams: new Map(),
                next: null, figureKinds: new Set(), examples: [] };

class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

function headers(extra) {
  const h = Object.assign({}, extra || {});
  if (state.key) h["Authorization"] = "Bearer " + state.key;
  return h;
}

async function api(path, options) {
  const opts = Object.assign({}, options || {});
  opts.headers = headers(opts.headers);
  const response = await fetch(path, opts);
  if (response.status === 401 || response.status === 403) askForKey(response.status === 403);
  if (!response.ok) {
    let detail = response.statusText;
    try { detail = (await response.json()).detail || detail; } catch (e) { /* not JSON */ }
    throw new ApiError(response.status, detail);
  }
  return response;
}

function askForKey(wrong) {
  $("key").hidden = false;
  $("key-message").textContent = wrong ? "that key is not valid here" : "";
}

function age(seconds) {
  if (seconds < 60) return Math.floor(seconds) + " s";
  if (seconds < 3600) return Math.floor(seconds / 60) + " min";
  if (seconds < 86400) return Math.floor(seconds / 3600) + " h";
  return Math.floor(seconds / 86400) + " d";
}

function cell(text, className) {
  const td = document.createElement("td");
  if (className) td.className = className;
  if (text !== undefined) td.textContent = text;
  return td;
}

function row(job) {
  let tr = document.querySelector(`tr[data-job="${job.id}"]`);
  if (!tr) {
    tr = document.createElement("tr");
    tr.dataset.job = job.id;
    tr.append(cell(job.id.slice(0, 8), "id"), cell(job.kind, "kind"), cell("", "state"), cell("", "age"),
              cell("", "progress"), cell("", "actions"));
    tr.querySelector(".id").title = job.id;
    const progress = document.createElement("progress");
    progress.max = 1;
    tr.querySelector(".progress").append(progress);
  }
  return tr;
}

function update(job) {
  state.jobs.set(job.id, job);
  const tr = row(job);
  const st = tr.querySelector(".state");
  st.textContent = job.state.replace("_", " ");
  st.className = "state state-" + job.state;
  tr.dataset.state = job.state;
  const progress = tr.querySelector("progress");
  const fraction = job.progress && job.progress.fraction;
  if (job.state === "succeeded") progress.value = 1;
  else if (typeof fraction === "number") progress.value = fraction;
  else if (job.state === "running") progress.removeAttribute("value");  // indeterminate
  else progress.value = 0;
  progress.title = job.progress && job.progress.iteration !== undefined
    ? `iteration ${job.progress.iteration}` + (job.progress.residual !== undefined ? `, residual ${job.progress.residual.toExponential(2)}` : "")
    : "";
  const actions = tr.querySelector(".actions");
  actions.replaceChildren();
  if (!FINAL.has(job.state)) {
    const cancel = document.createElement("button");
    cancel.type = "button"; cancel.className = "cancel"; cancel.textContent = "Cancel";
    cancel.addEventListener("click", () => cancelJob(job.id));
    actions.append(cancel);
  } else if (job.state === "succeeded" && state.figureKinds.has(job.kind)) {
    const show = document.createElement("button");
    show.type = "button"; show.className = "show-figure"; show.textContent = "Figure";
    show.addEventListener("click", () => toggleFigure(job.id));
    actions.append(show);
  }
  if (job.error) {
    const e = document.createElement("div");
    e.className = "error"; e.textContent = job.error.detail;
    actions.append(e);
  }
  tick(tr, job);
  return tr;
}

function tick(tr, job) {
  tr.querySelector(".age").textContent = age(Date.now() / 1000 - job.created);
}

async function showFigure(id) {
  const tr = row(state.jobs.get(id));
  let figureRow = tr.nextElementSibling;
  if (figureRow && figureRow.classList.contains("figure-row")) return;
  figureRow = document.createElement("tr");
  figureRow.className = "figure-row";
  figureRow.dataset.figureOf = id;
  const td = document.createElement("td");
  td.colSpan = 6;
  td.textContent = "drawing…";
  figureRow.append(td);
  tr.after(figureRow);
  try {
    const response = await api(`/v1/jobs/${id}/figure?format=png&width=800&height=600`);
    const img = document.createElement("img");
    img.className = "figure";
    img.alt = `figure of job ${id}`;
    img.src = URL.createObjectURL(await response.blob());
    td.replaceChildren(img);
  } catch (e) {
    td.textContent = "no figure: " + e.message;
  }
}

function toggleFigure(id) {
  const next = row(state.jobs.get(id)).nextElementSibling;
  if (next && next.classList.contains("figure-row")) {
    const img = next.querySelector("img");
    if (img) URL.revokeObjectURL(img.src);
    next.remove();
  } else {
    showFigure(id);
  }
}

// follows a job's server-sent events (fetched, so the key goes with them) until it finishes
async function watch(id) {
  if (state.streams.has(id)) return;
  const controller = new AbortController();
  state.streams.set(id, controller);
  try {
    const response = await api(`/v1/jobs/${id}/events`, { signal: controller.signal });
    const reader = response.body.getReader();
    const decoder = new TextDecoder();
    let buffer = "", last = null;
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += decoder.decode(value, { stream: true });
      let end;
      while ((end = buffer.indexOf("\n\n")) >= 0) {
        const event = buffer.slice(0, end);
        buffer = buffer.slice(end + 2);
        for (const line of event.split("\n")) {
          if (line.startsWith("data: ")) { last = JSON.parse(line.slice(6)); update(last); }
        }
      }
    }
    if (last && last.state === "succeeded" && state.figureKinds.has(last.kind)) showFigure(id);
  } catch (e) {
    if (e.name !== "AbortError") console.warn("events of", id, e);
  } finally {
    state.streams.delete(id);
  }
}

async function cancelJob(id) {
  try {
    update(await (await api(`/v1/jobs/${id}`, { method: "DELETE" })).json());
  } catch (e) {
    $("count").textContent = "cancel: " + e.message;
  }
}

async function loadJobs(older) {
  const params = new URLSearchParams({ limit: String(PAGE) });
  const filter = $("state-filter").value;
  if (filter) params.set("state", filter);
  if (older && state.next) params.set("before", state.next);
  let page;
  try {
    page = await (await api("/v1/jobs?" + params)).json();
  } catch (e) {
    $("count").textContent = e.status === 401 || e.status === 403 ? "" : "could not list jobs: " + e.message;
    return;
  }
  const body = $("job-rows");
  if (!older) {
    for (const c of state.streams.values()) c.abort();
    body.replaceChildren();
    state.jobs.clear();
  }
  for (const job of page.items) {
    body.append(update(job));
    if (!FINAL.has(job.state)) watch(job.id);
  }
  state.next = page.next || null;
  $("older").hidden = !state.next;
  $("count").textContent = `${state.jobs.size} job${state.jobs.size === 1 ? "" : "s"} shown`;
}

async function submit(event) {
  event.preventDefault();
  const example = state.examples[Number($("example").value)];
  if (!example) return;
  $("submit-message").textContent = "submitting…";
  try {
    const response = await api("/v1/jobs", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ kind: example.kind, request: example.value }),
    });
    const job = await response.json();
    $("submit-message").textContent = `job ${job.id.slice(0, 8)} ${job.state}`;
    const tr = update(job);
    $("job-rows").prepend(tr);
    if (!FINAL.has(job.state)) watch(job.id);
    else if (job.state === "succeeded" && state.figureKinds.has(job.kind)) showFigure(job.id);
  } catch (e) {
    $("submit-message").textContent = "refused: " + e.message;
  }
}

async function loadExamples() {
  const config = await (await fetch("/ui/config.json")).json();
  state.figureKinds = new Set(config.figure_kinds);
  state.examples = config.examples;
  const select = $("example");
  select.replaceChildren();
  config.examples.forEach((ex, i) => {
    const option = document.createElement("option");
    option.value = String(i);
    option.textContent = `${ex.kind} — ${ex.summary}`;
    option.dataset.kind = ex.kind;
    option.dataset.name = ex.name;
    select.append(option);
  });
}

function start() {
  $("key-form").addEventListener("submit", (event) => {
    event.preventDefault();
    state.key = $("key-input").value.trim();
    sessionStorage.setItem("densitrack-key", state.key);
    $("key").hidden = true;
    loadJobs(false);
  });
  $("submit-form").addEventListener("submit", submit);
  $("refresh").addEventListener("click", () => loadJobs(false));
  $("state-filter").addEventListener("change", () => loadJobs(false));
  $("older").addEventListener("click", () => loadJobs(true));
  setInterval(() => {
    for (const tr of document.querySelectorAll("tr[data-job]")) tick(tr, state.jobs.get(tr.dataset.job));
  }, 1000);
  loadExamples().then(() => loadJobs(false));
}

document.addEventListener("DOMContentLoaded", start);
