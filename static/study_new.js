// The new-study form (app/web/routes/studies.py, /experimenter/studies/new): the study JSON's
// fields and a list of sources, optionally started from a template of GET /api/studies/templates,
// posted to POST /api/studies; a 422's problems are shown next to the fields they name, a 201
// goes on to the study's page. A source may be an attention check (its `attention`: the answer
// its items must get), as in the study file.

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
  row.querySelector(".remove-source").addEventListener("click", () => row.remove());
  showKind(row);
  rows.append(row);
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
  return body;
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
addSource({ label: "Human", kind: "human" });
loadTemplates();
