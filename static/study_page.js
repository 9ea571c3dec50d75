// The experimenter's study page (app/web/routes/studies.py, /experimenter/studies/{slug}):
//
// - each `button[data-copy]` copies the text field it names (the participants' link, the
//   Prolific link) to the clipboard, and says so; where the clipboard cannot be written (a page
//   served over plain HTTP from another host) the field's text is selected for the person to
//   copy;
// - while a draft's opening is under way (`#opening[data-poll-ms]`: its first step queued jobs)
//   the page takes the next step of opening (`POST /api/studies/{slug}/open`) every
//   `data-poll-ms` milliseconds and shows its progress, clips and jobs; it stops when the study
//   is open (and reloads, to show the open study) or when opening failed (and says why), and
//   marks `#opening` `data-polling="stopped"`. A request that did not get through (the network,
//   the server restarting) is tried again at the next tick.

const status = document.getElementById("copy-status");

async function copy(field) {
  try {
    await navigator.clipboard.writeText(field.value);
    status.textContent = "Copied.";
  } catch {
    field.focus();
    field.select();
    status.textContent = "Selected: press Ctrl+C (⌘C on a Mac) to copy it.";
  }
}

for (const button of document.querySelectorAll("button[data-copy]")) {
  const field = document.getElementById(button.dataset.copy);
  button.addEventListener("click", () => copy(field));
}

function csrfToken() {
  return document.querySelector('meta[name="csrf-token"]')?.content || "";
}

function percent(fraction) {
  return `${Math.round(fraction * 100)} %`;
}

function jobItem(slug, job) {
  const item = document.createElement("li");
  const link = document.createElement("a");
  link.href = `/experimenter/studies/${slug}/jobs/${job.id}`;
  link.textContent = `#${job.id}`;
  const error = job.error ? ` — ${job.error}` : "";
  item.append("job ", link, ` ${job.kind}: ${job.status}, ${percent(job.fraction)}${error}`);
  return item;
}

function showProgress(slug, progress) {
  document.getElementById("opening-progress").textContent =
    `Opening: ${progress.clips} of ${progress.clips_needed} clips (${percent(progress.fraction)}).`;
  document
    .getElementById("opening-jobs")
    .replaceChildren(...progress.jobs.map((job) => jobItem(slug, job)));
}

// One step of opening; true to go on polling.
async function step(opening) {
  const slug = opening.dataset.slug;
  let response;
  try {
    response = await fetch(`/api/studies/${encodeURIComponent(slug)}/open`, {
      method: "POST",
      headers: { "X-CSRF-Token": csrfToken() },
    });
  } catch {
    return true;
  }
  const body = await response.json().catch(() => ({}));
  if (response.status === 202) {
    showProgress(slug, body.progress);
    return true;
  }
  if (response.status === 200) {
    window.location.reload();
    return false;
  }
  if (response.status >= 500) {
    return true;
  }
  const message = body.error?.message || `opening stopped (HTTP ${response.status})`;
  document.getElementById("opening-error").textContent = message;
  return false;
}

function poll(opening) {
  const interval = Number(opening.dataset.pollMs);
  const tick = async () => {
    if (await step(opening)) {
      window.setTimeout(tick, interval);
    } else {
      opening.dataset.polling = "stopped";
    }
  };
  window.setTimeout(tick, interval);
}

const opening = document.querySelector("#opening[data-poll-ms]");
if (opening) {
  poll(opening);
}
