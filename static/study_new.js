// The new-study form (app/web/routes/studies.py, /experimenter/studies/new): the study JSON's
// fields and a list of sources, optionally started from a template of GET /api/studies/templates,
// posted to POST /api/studies; a 422's problems are shown next to the fields they name, a 201
// goes on to the study's page. A source may be an attention check (its `attention`: the answer
// its items must get), as in the study file. The plan's fields (the difference in judged-human
// rate to detect, power, α) go with it as `plan`; as any field changes the planner asks
// GET /api/studies/plan for the participants and answers that takes and the minimum detectable
// difference of target_participants, and shows them under the fields.

const $ = (id) => document.getElementById(id);
const form = $("study-form");
const rows = document.querySelector("#source-rows tbody");
let templates = {};

function csrfToken() {
  return document.querySelector('meta[name="csrf-token"]')?.content || "";
}

function showKind(row) {
  const kind = row.querySelector("[data-source=kind]").value;
  for (const input of row.querySelectorAll("[data-for-kind]")) {
    input.hidden = input.dataset.forKind !== kind;
  }
}

function addSource(source = {}) {
  const row = $("source-row").content.firstElementChild.cloneNode(true);
  row.querySelector("[data-source=label]").value = source.label ?? "";
  row.querySelector("[data-source=kind]").value = source.kind ?? "human";
  row.querySelector("[data-source=policy]").value = source.policy ?? "";
  row.querySelector("[data-source=bot]").value = source.bot ?? "";
  row.querySelector("[data-source=attention]").value = source.attention ?? "";
  const demos = source.demos?.source;
  row.querySelector("[data-source=demos]").value = (Array.isArray(demos) ? demos[0] : demos) || "human";
  row.querySelector("[data-source=kind]").addEventListener("change", () => showKind(row));
  row.querySelector(".remove-source").addEventListener("click", () => {
    row.remove();
    schedulePlan();
  });
  showKind(row);
  rows.append(row);
  schedulePlan();
}

function fillFrom(template) {
  for (const input of form.querySelectorAll("[data-field]")) {
    const value = template[input.dataset.field];
    if (input.dataset.kind === "boolean") input.checked = Boolean(value);
    else input.value = value == null ? "" : String(value);
  }
  rows.replaceChildren();
  for (const source of template.sources || []) addSource(source);
}

// A number typed in a text box; what is not a number goes as typed, for the API to name.
function numberOr(text) {
  const trimmed = text.trim();
  if (trimmed === "") return null;
  const value = Number(trimmed);
  return Number.isNaN(value) ? trimmed : value;
}

function studyBody() {
  const body = {};
  for (const input of form.querySelectorAll("[data-field]")) {
    const name = input.dataset.field;
    const kind = input.dataset.kind;
    if (kind === "boolean") body[name] = input.checked;
    else if (kind === "integer" || kind === "number") {
      const value = numberOr(input.value);
      if (value !== null) body[name] = value;
    } else if (kind === "optional") {
      if (input.value.trim() !== "") body[name] = input.value.trim();
    } else body[name] = input.value;
  }
  body.sources = [...rows.querySelectorAll(".source-row")].map((row) => {
    const kind = row.querySelector("[data-source=kind]").value;
    const source = { label: row.querySelector("[data-source=label]").value, kind };
    if (kind === "policy") source.policy = numberOr(row.querySelector("[data-source=policy]").value);
    if (kind === "bot") source.bot = row.querySelector("[data-source=bot]").value.trim();
    if (kind === "human") source.demos = { source: row.querySelector("[data-source=demos]").value };
    const attention = row.querySelector("[data-source=attention]").value;
    if (attention) source.attention = attention;
    return source;
  });
  body.plan = planInputs();
  return body;
}

function planInputs() {
  const plan = {};
  for (const input of form.querySelectorAll("[data-plan]")) {
    const value = numberOr(input.value);
    if (value !== null) plan[input.dataset.plan] = value;
  }
  return plan;
}

// The planner's question: the study's shape from the form, and the plan's fields.
function planQuery() {
  const body = studyBody();
  const judged = body.sources.filter((source) => !source.attention);
  const params = new URLSearchParams();
  const set = (name, value) => {
    if (value !== undefined && value !== null && value !== "") params.set(name, String(value));
  };
  for (const name of ["design", "clips_per_source", "items_per_source", "target_participants"]) {
    set(name, body[name]);
  }
  set("judged_sources", Math.max(judged.length, 1));
  set("human_sources", judged.filter((source) => source.kind === "human").length);
  set("check_sources", body.sources.length - judged.length);
  for (const [name, value] of Object.entries(body.plan)) set(name, value);
  return params;
}

let planTimer = null;
let planAsked = 0;

function schedulePlan() {
  clearTimeout(planTimer);
  planTimer = setTimeout(updatePlan, 200);
}

function percent(value) {
  return `${Math.round(value * 100)} %`;
}

function rounded(value) {
  return value == null ? "none" : String(Math.round(value * 1000) / 1000);
}

async function updatePlan() {
  const asked = ++planAsked;
  const output = $("plan-output");
  const problem = form.querySelector('[data-error-for="plan"]');
  let data;
  let response;
  try {
    response = await fetch(`/api/studies/plan?${planQuery()}`, { credentials: "same-origin" });
    data = await response.json().catch(() => ({}));
  } catch (error) {
    data = { error: { message: String(error) } };
  }
  if (asked !== planAsked) return; // a newer question is on its way
  problem.hidden = true;
  problem.textContent = "";
  if (!response || !response.ok) {
    for (const id of ["plan-participants", "plan-answers", "plan-per-source", "plan-per-participant"]) {
      $(id).textContent = "—";
    }
    const details = data?.error?.details || [];
    show(problem, details.map((detail) => `${(detail.loc || []).slice(-1)[0]}: ${detail.msg}`).join("; ")
      || data?.error?.message || "the plan could not be made");
    output.dataset.state = "error";
    return;
  }
  $("plan-participants").textContent = String(data.participants);
  $("plan-answers").textContent = String(data.answers);
  $("plan-per-source").textContent = String(data.answers_per_source);
  $("plan-per-participant").textContent = String(data.answers_per_participant);
  const [first, second] = data.rates.map(rounded);
  $("plan-test").textContent = data.design === "paired"
    ? `A machine picked as the human at ${first} against chance (0.5), a one-sample test at ${percent(data.power)} power, α = ${data.alpha}.`
    : `Judged-human rates ${first} against ${second}, a two-sample test at ${percent(data.power)} power, α = ${data.alpha}.`;
  const detectable = data.detectable_difference;
  $("plan-detectable").textContent = detectable == null
    ? "set target_participants"
    : data.design === "paired"
      ? rounded(detectable.below)
      : `${rounded(detectable.below)} below the reference rate, ${rounded(detectable.above)} above`;
  output.dataset.state = "ready";
}

function clearErrors() {
  for (const element of form.querySelectorAll("[data-error-for]")) {
    element.hidden = true;
    element.textContent = "";
  }
  for (const element of form.querySelectorAll(".invalid")) element.classList.remove("invalid");
  $("study-error").hidden = true;
}

function show(element, message) {
  element.textContent = element.textContent ? `${element.textContent}; ${message}` : message;
  element.hidden = false;
  element.closest(".field")?.classList.add("invalid");
}

// Where a problem's `loc` (["body", "sources", 1, "policy"]) is shown: the field's error line,
// a source row's line for its field (or the row's own line), else the form's.
function errorPlace(loc) {
  const path = loc.slice(loc[0] === "body" ? 1 : 0).map(String);
  if (path[0] === "sources" && path.length > 1) {
    const row = rows.querySelectorAll(".source-row")[Number(path[1])];
    if (row) {
      return row.querySelector(`[data-error-for="${CSS.escape(path[2] || "")}"]`)
        || row.querySelector('[data-error-for=""]');
    }
  }
  if (path.length) return form.querySelector(`:scope > fieldset [data-error-for="${CSS.escape(path[0])}"]`);
  return null;
}

function showProblems(data, response) {
  const details = data?.error?.details || [];
  let shown = false;
  for (const problem of details) {
    const place = errorPlace(problem.loc || []);
    if (place) {
      show(place, problem.msg);
      shown = true;
    } else {
      show($("study-error"), problem.msg);
      shown = true;
    }
  }
  if (data?.error?.code === "slug_taken") {
    show(form.querySelector('[data-error-for="slug"]'), data.error.message);
  } else if (!shown) {
    show($("study-error"), data?.error?.message || `request failed (${response.status})`);
  }
}

async function submit(event) {
  event.preventDefault();
  clearErrors();
  const button = form.querySelector("button[type=submit]");
  button.disabled = true;
  try {
    const response = await fetch("/api/studies", {
      method: "POST",
      headers: { "Content-Type": "application/json", "X-CSRF-Token": csrfToken() },
      body: JSON.stringify(studyBody()),
      credentials: "same-origin",
    });
    const data = await response.json().catch(() => ({}));
    if (response.status === 201) {
      window.location.assign(`/experimenter/studies/${encodeURIComponent(data.slug)}`);
      return;
    }
    showProblems(data, response);
  } catch (error) {
    show($("study-error"), String(error));
  } finally {
    button.disabled = false;
  }
}

async function loadTemplates() {
  const select = $("study-template");
  const response = await fetch("/api/studies/templates", { credentials: "same-origin" });
  if (!response.ok) return;
  templates = (await response.json()).templates || {};
  for (const name of Object.keys(templates)) {
    const option = document.createElement("option");
    option.value = name;
    option.textContent = `${name}: ${templates[name].title || templates[name].slug}`;
    select.append(option);
  }
  select.dataset.loaded = "true";
}

$("study-template").addEventListener("change", (event) => {
  const template = templates[event.target.value];
  if (template) fillFrom(template);
});
$("add-source").addEventListener("click", () => addSource());
form.addEventListener("submit", submit);
form.addEventListener("input", schedulePlan);
form.addEventListener("change", schedulePlan);
addSource({ label: "Human", kind: "human" });
loadTemplates();
