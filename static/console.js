// The admin console (app/web/routes/console.py): the job list with live progress bars, a job's
// page (progress, log tail, learning curve, cancel and retry), and the launch form of a kind
// (parameters typed from the form, posted as JSON to POST /api/jobs, a 422's problems shown
// next to the fields they name; a demo picker counting what a `demos.*` selection matches).

import { curveMetrics, drawCurve } from "/static/chart.js";

const POLL_MS = 1000;
const $ = (id) => document.getElementById(id);

function csrfToken() {
  return document.querySelector('meta[name="csrf-token"]')?.content || "";
}

async function postJson(url, body) {
  const response = await fetch(url, {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-CSRF-Token": csrfToken() },
    body: JSON.stringify(body ?? {}),
    credentials: "same-origin",
  });
  const data = await response.json().catch(() => ({}));
  return { response, data };
}

function errorText(data, response) {
  return data?.error?.message || data?.detail || `request failed (${response.status})`;
}

function percent(fraction) {
  return `${Math.round((fraction || 0) * 100)} %`;
}

function progressText(job) {
  const parts = [];
  if (job.phase) parts.push(job.phase);
  if (job.done != null && job.total != null) {
    parts.push(`${Math.round(job.done)} / ${Math.round(job.total)} ${job.unit || ""}`.trim());
  }
  if (job.steps_per_second) parts.push(`${Math.round(job.steps_per_second)} steps/s`);
  return parts.join(" · ");
}

function paintBar(container, job) {
  const bar = container.querySelector(".bar");
  if (!bar) return;
  bar.querySelector(".fill").style.width = `${(job.fraction || 0) * 100}%`;
  bar.dataset.fraction = String(job.fraction || 0);
  bar.setAttribute("aria-valuenow", String(Math.round((job.fraction || 0) * 100)));
  bar.classList.toggle("failed", job.status === "failed");
  const pct = container.querySelector(".pct");
  if (pct) pct.textContent = percent(job.fraction);
}

// -- the job list -------------------------------------------------------------------------------

function jobRow(job) {
  const row = document.createElement("tr");
  row.dataset.jobId = String(job.id);
  row.innerHTML = `
    <td><a href="/console/jobs/${job.id}">#${job.id}</a></td>
    <td class="kind"></td>
    <td class="status"></td>
    <td class="progress-cell">
      <div class="bar" role="progressbar" aria-label="Progress of job ${job.id}" aria-valuemin="0" aria-valuemax="100"><div class="fill"></div></div>
      <span class="pct"></span> <span class="detail"></span>
    </td>
    <td class="created"></td>`;
  row.querySelector(".kind").textContent = job.kind;
  row.querySelector(".created").textContent = (job.created_at || "").slice(0, 19).replace("T", " ");
  return row;
}

function updateRow(row, job) {
  row.dataset.status = job.status;
  const status = row.querySelector(".status");
  status.textContent = job.status + (job.cancel_requested && !job.final ? " (cancelling)" : "");
  status.className = `status status-${job.status}`;
  paintBar(row, job);
  row.querySelector(".detail").textContent = job.error ? job.error[0] : progressText(job);
}

async function pollJobList(table) {
  const body = table.querySelector("tbody");
  try {
    const response = await fetch("/console/jobs.json", { credentials: "same-origin" });
    if (response.ok) {
      const { jobs } = await response.json();
      for (const job of [...jobs].reverse()) {
        let row = body.querySelector(`tr[data-job-id="${job.id}"]`);
        if (!row) {
          row = jobRow(job);
          body.prepend(row);
          $("no-jobs")?.remove();
        }
        updateRow(row, job);
      }
    }
  } finally {
    setTimeout(() => pollJobList(table), POLL_MS);
  }
}

// -- one job ------------------------------------------------------------------------------------

function setupJobPage(root) {
  const jobId = Number(root.dataset.jobId);
  const initial = JSON.parse($("job-data").textContent);
  const metricSelect = $("curve-metric");
  let lastCurve = [];

  function renderCurve(curve) {
    lastCurve = curve;
    const metrics = curveMetrics(curve);
    const chosen = metricSelect.value;
    metricSelect.replaceChildren(...metrics.map((name) => new Option(name, name)));
    metricSelect.value = metrics.includes(chosen) ? chosen : metrics[0] || "";
    metricSelect.hidden = metrics.length < 2;
    drawCurve($("curve"), curve, metricSelect.value);
  }
  metricSelect.addEventListener("change", () => drawCurve($("curve"), lastCurve, metricSelect.value));

  function render(job) {
    root.dataset.status = job.status;
    $("job-status").textContent = job.status + (job.cancel_requested && !job.final ? " (cancelling)" : "");
    $("job-status").className = `status status-${job.status}`;
    paintBar(root, job);
    $("job-progress-detail").textContent = progressText(job);
    $("job-log").textContent = job.log || "(no log lines yet)";
    $("job-result").textContent = job.result ? JSON.stringify(job.result, null, 2) : "—";
    $("job-error").textContent = job.error || "";
    $("job-error").hidden = !job.error;
    $("job-cancel").disabled = job.final || job.cancel_requested;
    const link = $("policy-link");
    if (job.policy_id) {
      link.href = `/console/policies/${job.policy_id}`;
      link.textContent = `policy #${job.policy_id}`;
      link.hidden = false;
      $("no-policy").hidden = true;
    }
    renderCurve(job.curve || []);
  }

  async function poll() {
    let final = false;
    try {
      const response = await fetch(`/console/jobs/${jobId}.json`, { credentials: "same-origin" });
      if (response.ok) {
        const job = await response.json();
        render(job);
        final = job.final;
      }
    } finally {
      if (!final) setTimeout(poll, POLL_MS);
    }
  }

  $("job-cancel").addEventListener("click", async () => {
    $("job-action-error").textContent = "";
    const { response, data } = await postJson(`/api/jobs/${jobId}/cancel`);
    if (!response.ok) $("job-action-error").textContent = errorText(data, response);
    poll();
  });
  $("job-retry").addEventListener("click", async () => {
    $("job-action-error").textContent = "";
    const { response, data } = await postJson("/api/jobs", { kind: initial.kind, params: initial.params });
    if (response.ok && data.id != null) location.href = `/console/jobs/${data.id}`;
    else $("job-action-error").textContent = errorText(data, response);
  });
  render(initial);
  if (!initial.final) setTimeout(poll, POLL_MS);
}

// -- the launch form ----------------------------------------------------------------------------

function fieldValue(input) {
  const kind = input.dataset.kind;
  const text = (input.value ?? "").trim();
  switch (kind) {
    case "boolean":
      return { value: input.checked };
    case "choices":
      return {
        value: [...input.querySelectorAll("input[type=checkbox]:checked")].map((box) =>
          coerceItem(box.value, box.dataset.itemKind || "string")),
      };
    case "integer":
    case "number": {
      if (text === "") return { omit: true };
      const number = Number(text);
      if (!Number.isFinite(number)) return { problem: "not a number" };
      if (kind === "integer" && !Number.isInteger(number)) return { problem: "not a whole number" };
      return { value: number };
    }
    case "list": {
      // Empty means the default (the kind's, often the game's preset): left out, never `[]`.
      if (text === "") return { omit: true };
      const items = text.split(",").map((item) => item.trim()).filter(Boolean);
      const values = items.map((item) => coerceItem(item, input.dataset.itemKind));
      if (values.some((value) => value === undefined)) return { problem: "a list of numbers" };
      return { value: values };
    }
    case "json": {
      if (text === "") return { omit: true };
      try {
        return { value: JSON.parse(text) };
      } catch {
        return { problem: "not valid JSON" };
      }
    }
    default: // string, choice
      if (text === "") return { omit: true };
      return { value: input.value };
  }
}

function coerceItem(text, itemKind) {
  if (itemKind === "integer" || itemKind === "number") {
    const number = Number(text);
    if (!Number.isFinite(number) || (itemKind === "integer" && !Number.isInteger(number))) return undefined;
    return number;
  }
  return text;
}

function collectParams(form) {
  const params = {};
  const problems = [];
  const disabled = [...form.querySelectorAll("[data-group-enable]")]
    .filter((toggle) => !toggle.checked)
    .map((toggle) => `${toggle.dataset.groupEnable}.`);
  for (const input of form.querySelectorAll("[data-field]")) {
    const name = input.dataset.field;
    if (disabled.some((prefix) => name.startsWith(prefix))) continue;
    const { value, omit, problem } = fieldValue(input);
    if (problem) problems.push([name, problem]);
    if (omit || problem) continue;
    const parts = name.split(".");
    let target = params;
    for (const part of parts.slice(0, -1)) target = target[part] ??= {};
    target[parts[parts.length - 1]] = value;
  }
  return { params, problems };
}

// The problems a 422 (or 400) names, as [field, message] pairs; field "" when it names none.
export function namedProblems(data) {
  const error = data?.error || {};
  const pairs = [];
  const details = error.details || error.problems || error.fields;
  if (Array.isArray(details)) {
    for (const item of details) {
      if (Array.isArray(item)) pairs.push([String(item[0] ?? ""), String(item[1] ?? "")]);
      else if (item && typeof item === "object") {
        const loc = Array.isArray(item.loc) ? item.loc : String(item.field ?? item.loc ?? "").split(".");
        const path = loc.map(String).filter((part) => part !== "body");
        pairs.push([path.join("."), String(item.msg ?? item.message ?? "")]);
      }
    }
  } else if (details && typeof details === "object") {
    for (const [field, message] of Object.entries(details)) pairs.push([field, String(message)]);
  }
  if (error.field) pairs.push([String(error.field), error.message || ""]);
  if (pairs.length === 0 && error.message) {
    const text = error.message.replace(/^bad parameters for an? \S+ job: /, "");
    for (const part of text.split("; ")) {
      const match = part.match(/^([\w.]+): (.*)$/);
      pairs.push(match ? [match[1], match[2]] : ["", part]);
    }
  }
  return pairs;
}

function fieldFor(form, name) {
  // "params.demos.source.0" → the longest known field path it starts with.
  let parts = name.split(".").filter(Boolean);
  if (parts[0] === "params") parts = parts.slice(1);
  for (let length = parts.length; length > 0; length -= 1) {
    const candidate = parts.slice(0, length).join(".");
    const holder = form.querySelector(`[data-error-for="${CSS.escape(candidate)}"]`);
    if (holder) return holder;
  }
  return null;
}

function showProblems(form, pairs, fallback) {
  const general = [];
  for (const [name, message] of pairs) {
    const holder = name ? fieldFor(form, name) : null;
    if (holder) {
      holder.textContent = holder.textContent ? `${holder.textContent}; ${message}` : message;
      holder.hidden = false;
      holder.closest(".field")?.classList.add("invalid");
    } else general.push(name ? `${name}: ${message}` : message);
  }
  if (general.length === 0 && pairs.length === 0 && fallback) general.push(fallback);
  $("launch-error").textContent = general.join("; ");
  $("launch-error").hidden = general.length === 0;
}

function clearProblems(form) {
  for (const holder of form.querySelectorAll("[data-error-for]")) {
    holder.textContent = "";
    holder.hidden = true;
  }
  for (const field of form.querySelectorAll(".field.invalid")) field.classList.remove("invalid");
  $("launch-error").hidden = true;
}

const DEMO_QUERY = {
  game: "game", source: "source", status: "status", participant: "participant",
  episodes: "episode", since: "since", until: "until", bot: "bot", policy: "policy",
  exclude_practice: "exclude_practice",
};

function setupDemoPicker(form) {
  const output = $("demo-count");
  if (!output) return;
  const warning = $("demo-warning");
  const warns = output.dataset.trainsStudents === "true";
  const showWarning = (text) => {
    warning.textContent = text || "";
    warning.hidden = !text;
  };
  const group = output.dataset.group;
  let timer = null;
  let generation = 0;

  async function count() {
    const { params } = collectParams(form);
    const selection = params[group] || {};
    const game = selection.game || params.game;
    if (!game) {
      output.textContent = "Choose a game to count the matching episodes.";
      return;
    }
    const query = new URLSearchParams();
    query.append("game", game);
    for (const [name, value] of Object.entries(selection)) {
      const key = DEMO_QUERY[name];
      if (!key || key === "game" || value === null || value === undefined) continue;
      for (const item of Array.isArray(value) ? value : [value]) query.append(key, String(item));
    }
    const mine = ++generation;
    output.textContent = "Counting…";
    showWarning(null);
    const response = await fetch(`/console/demos/count?${query}`, { credentials: "same-origin" });
    const data = await response.json().catch(() => ({}));
    if (mine !== generation) return;
    if (!response.ok) {
      output.textContent = errorText(data, response);
      output.dataset.episodes = "";
      return;
    }
    output.dataset.episodes = String(data.episodes);
    output.dataset.frames = String(data.frames);
    output.textContent = `${data.episodes} episode${data.episodes === 1 ? "" : "s"}, ${data.frames} frames match (${data.game}).`;
    if (warns) showWarning(data.warning);
  }

  const schedule = () => {
    clearTimeout(timer);
    timer = setTimeout(count, 250);
  };
  form.addEventListener("input", (event) => {
    const name = event.target.closest("[data-field]")?.dataset.field || "";
    if (name === "game" || name.startsWith(`${group}.`)) schedule();
  });
  form.addEventListener("change", schedule);
  count();
}

function setupLaunchForm(form) {
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    clearProblems(form);
    const { params, problems } = collectParams(form);
    if (problems.length) {
      showProblems(form, problems);
      return;
    }
    const button = form.querySelector("button[type=submit]");
    button.disabled = true;
    try {
      const { response, data } = await postJson("/api/jobs", { kind: form.dataset.kind, params });
      if (response.ok && data.id != null) {
        location.href = `/console/jobs/${data.id}`;
        return;
      }
      showProblems(form, namedProblems(data), errorText(data, response));
    } catch (error) {
      showProblems(form, [], String(error));
    } finally {
      button.disabled = false;
    }
  });
  setupDemoPicker(form);
}

// The pages are rendered without inline styles (the CSP forbids them): paint the bars here.
for (const bar of document.querySelectorAll(".bar[data-fraction]")) {
  bar.querySelector(".fill").style.width = `${Number(bar.dataset.fraction) * 100}%`;
}
const jobTable = $("job-table");
if (jobTable) pollJobList(jobTable);
const jobPage = $("job-page");
if (jobPage) setupJobPage(jobPage);
const launchForm = $("launch-form");
if (launchForm) setupLaunchForm(launchForm);
