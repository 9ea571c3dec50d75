// The experimenter's study page (app/web/routes/studies.py, /experimenter/studies/{slug}): each
// `button[data-copy]` copies the text field it names (the participants' link, the Prolific
// link) to the clipboard, and says so; where the clipboard cannot be written (a page served
// over plain HTTP from another host) the field's text is selected for the person to copy.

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
