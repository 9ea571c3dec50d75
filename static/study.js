// The study page: consent, instructions, the items one at a time, the completion code.
// Every clip is fetched whole (fetch -> Blob -> object URL) before it plays, muted, inline,
// without controls; the answer buttons come on when it has ended. H / M (or ← / →) answer.
// While an item plays, the next item's clips are fetched (preloaded) so that it starts at once;
// the bar (role=progressbar) counts the items answered. An answer the server refuses as not
// watched to the end (`not_watched`, docs/study.md) plays the clip again and may then be given.
// A participant whose link carries no attempt id (Prolific's SESSION_ID, MTurk's assignmentId)
// is shown the assignment's resume code on each item; entered on another device's consent step
// (with the consent ticked), it goes on with the same assignment there.
// A study with practice shows its game after the instructions (static/practice.js, on the play
// socket, recorded as the assignment's practice); it may be skipped, and says so on a phone.
"use strict";
(function () {
  const root = document.getElementById("study");
  if (!root) return;
  const slug = root.dataset.slug;
  const api = "/api/s/" + encodeURIComponent(slug);
  const $ = (id) => document.getElementById(id);
  // Shows one step and moves the focus into it, so that a keyboard or a screen reader goes on
  // there: to its first enabled control, else to its heading (or, on an item, to "Item k of n":
  // the answer buttons are off until the clip has ended, and then take the focus themselves).
  const show = (id) => {
    for (const step of ["step-consent", "step-instructions", "step-practice", "step-item", "step-done"]) {
      $(step).hidden = step !== id;
    }
    const step = $(id);
    const control = id === "step-item" ? null : [...step.querySelectorAll("button, a[href], input")]
      .find((element) => !element.disabled && element.offsetParent !== null);
    (control || step.querySelector("[tabindex='-1']") || step).focus();
  };
  let assignment = null;
  let endedAt = null;
  let startedAt = null;
  let busy = false;

  async function call(method, path, body) {
    const response = await fetch(api + path, {
      method,
      credentials: "same-origin",
      headers: body ? { "Content-Type": "application/json" } : {},
      body: body ? JSON.stringify(body) : undefined,
    });
    const data = await response.json().catch(() => ({}));
    if (!response.ok) throw Object.assign(new Error(data.error ? data.error.message : "error"), { data });
    return data;
  }

  function identifiers() {
    const fields = {};
    for (const [key, value] of Object.entries(root.dataset)) {
      if (key.startsWith("id")) {
        const name = key.slice(2).replace(/[A-Z]/g, (c) => "_" + c.toLowerCase()).replace(/^_/, "");
        fields[name] = value;
      }
    }
    return fields;
  }

  async function loadClip(url) {
    const response = await fetch(url, { credentials: "same-origin" });
    if (!response.ok) throw new Error("the clip did not load");
    return URL.createObjectURL(await response.blob());
  }

  // Item token -> the promise of its clips' object URLs, fetched ahead while another item plays.
  const preloaded = new Map();
  let shownSources = [];

  function itemSources(item) {
    const ahead = preloaded.get(item.item);
    preloaded.delete(item.item);
    return ahead || Promise.all(item.clips.map(loadClip));
  }

  // The first unanswered item after `index`, fetched now; a failed fetch is forgotten, so that
  // the item loads again (and says so) when it comes.
  function preloadAfter(index) {
    const item = assignment.items.slice(index + 1).find((entry) => !entry.answered);
    if (!item || preloaded.has(item.item)) return;
    const loading = Promise.all(item.clips.map(loadClip));
    loading.catch(() => preloaded.delete(item.item));
    preloaded.set(item.item, loading);
  }

  function video(src) {
    const element = document.createElement("video");
    element.muted = true;
    element.playsInline = true;
    element.setAttribute("playsinline", "");
    element.setAttribute("muted", "");
    element.disablePictureInPicture = true;
    element.setAttribute("disablepictureinpicture", "");
    element.controls = false;
    element.preload = "auto";
    element.src = src;
    element.addEventListener("contextmenu", (event) => event.preventDefault());
    return element;
  }

  async function nextItem() {
    if (assignment.completion || assignment.next >= assignment.items.length) return finish();
    const index = assignment.next;
    const item = assignment.items[index];
    show("step-item");
    $("item-progress").textContent = "Item " + (index + 1) + " of " + assignment.items.length;
    const answered = assignment.items.filter((entry) => entry.answered).length;
    const bar = $("item-bar");
    bar.setAttribute("aria-valuenow", String(answered));
    bar.setAttribute("aria-valuemax", String(assignment.items.length));
    bar.setAttribute("aria-valuetext", answered + " of " + assignment.items.length + " answered");
    bar.firstElementChild.style.width = (100 * answered / assignment.items.length) + "%";
    $("item-question").textContent = assignment.question;
    $("item-comment").value = "";
    $("item-error").hidden = true;
    const ids = identifiers();
    $("resume-line").hidden = Boolean(ids.session_id || ids.assignment_id) || !assignment.resume_code;
    $("resume-shown").textContent = assignment.resume_code || "";
    $("item-hint").textContent = "Loading the clip…";
    const answers = $("item-answers");
    answers.replaceChildren();
    for (const answer of assignment.answers) {
      const button = document.createElement("button");
      button.type = "button";
      button.dataset.answer = answer;
      button.textContent = answer === "human" ? "Human (H)" : answer === "machine" ? "Machine (M)"
        : answer === "left" ? "Left (←)" : "Right (→)";
      button.disabled = true;
      button.addEventListener("click", () => submit(item, answer));
      answers.append(button);
    }
    const clips = $("item-clips");
    clips.replaceChildren();
    endedAt = null;
    for (const source of shownSources) URL.revokeObjectURL(source);
    shownSources = [];
    let sources;
    try {
      sources = await itemSources(item);
    } catch (error) {
      $("item-hint").textContent = "The clip did not load; reload the page to try again.";
      return;
    }
    shownSources = sources;
    clips.append(...sources.map(video));
    play();
    preloadAfter(index);
  }

  // Plays the item's clips from their start; the answer buttons come on once all have ended.
  function play() {
    const videos = [...$("item-clips").querySelectorAll("video")];
    const buttons = $("item-answers").querySelectorAll("button");
    for (const button of buttons) button.disabled = true;
    endedAt = null;
    let left = videos.length;
    startedAt = performance.now();
    for (const element of videos) {
      element.addEventListener("ended", () => {
        left -= 1;
        if (left === 0) {
          endedAt = performance.now();
          $("item-hint").textContent = "Your answer?";
          for (const button of buttons) button.disabled = false;
          // The first answer takes the focus, unless the person is writing a comment.
          if (buttons.length && document.activeElement !== $("item-comment")) buttons[0].focus();
        }
      }, { once: true });
      element.currentTime = 0;
    }
    $("item-hint").textContent = "Watch the clip.";
    for (const element of videos) element.play().catch(() => {});
  }

  async function submit(item, answer) {
    if (busy || endedAt === null) return;
    busy = true;
    const now = performance.now();
    try {
      assignment.next = (await call("POST", "/answers", {
        item: item.item,
        answer,
        comment: $("item-comment").value.slice(0, 2000),
        response_ms: Math.round(now - endedAt),
        watched_ms: Math.round(endedAt - startedAt),
      })).next;
      assignment = await call("GET", "/assignment");
    } catch (error) {
      const code = error.data && error.data.error && error.data.error.code;
      if (code === "already_answered") {
        assignment = await call("GET", "/assignment");
      } else if (code === "not_watched") {
        $("item-error").textContent = "The clip has to be watched to its end: it plays again.";
        $("item-error").hidden = false;
        busy = false;
        play();
        return;
      } else {
        $("item-error").textContent = error.message;
        $("item-error").hidden = false;
        busy = false;
        return;
      }
    }
    busy = false;
    nextItem();
  }

  function finish() {
    show("step-done");
    const completion = assignment.completion;
    if (!completion) return;
    if (completion.code) {
      $("done-code").textContent = completion.code;
      $("done-code-line").hidden = false;
    }
    if (completion.redirect) {
      const back = $("done-back");
      back.href = completion.redirect;
      back.hidden = false;
      $("done-forward").hidden = false;
      setTimeout(() => { window.location.assign(completion.redirect); }, 5000);
    }
  }

  document.addEventListener("keydown", (event) => {
    const typing = ["TEXTAREA", "INPUT"].includes(event.target.tagName);
    if (["ArrowLeft", "ArrowRight", " ", "Home", "End"].includes(event.key) && !typing) {
      event.preventDefault();
    }
    if ($("step-item").hidden || typing) return;
    const keys = { h: "human", m: "machine", ArrowLeft: "left", ArrowRight: "right" };
    const answer = keys[event.key.length === 1 ? event.key.toLowerCase() : event.key];
    const button = answer && $("item-answers").querySelector('button[data-answer="' + answer + '"]');
    if (button && !button.disabled) button.click();
  });

  const box = $("consent-box");
  if (box) {
    const code = $("resume-code");
    const enable = () => {
      $("consent-go").disabled = !box.checked;
      $("resume-go").disabled = !box.checked || !code.value.trim();
    };
    box.addEventListener("change", enable);
    code.addEventListener("input", enable);
    $("consent-go").addEventListener("click", () => join({}));
    $("resume-go").addEventListener("click", () => join({ resume_code: code.value.trim() }));
  }
  // Consent (and, with `extra.resume_code`, the resume of an assignment begun elsewhere).
  async function join(extra) {
    $("consent-error").hidden = true;
    try {
      const body = { consent: true, ...identifiers(), ...extra };
      assignment = (await call("POST", "/join", body)).assignment;
    } catch (error) {
      if (error.data && error.data.error && error.data.error.code === "study_full") {
        // Filled since the page was loaded: the page now says so, with the way back.
        window.location.reload();
        return;
      }
      $("consent-error").textContent = error.message;
      $("consent-error").hidden = false;
      return;
    }
    if (assignment.next > 0 || assignment.completion) nextItem();
    else show("step-instructions");
  }
  $("instructions-go").addEventListener("click", () => {
    if (assignment && assignment.practice && !assignment.practice.done) practice();
    else nextItem();
  });

  let practiceModule = null;
  let practiceRun = null;
  async function practice() {
    show("step-practice");
    const phone = window.matchMedia("(hover: none) and (pointer: coarse)").matches;
    $("practice-phone").hidden = !phone;
    $("practice-needs").hidden = phone;
    try {
      practiceModule = practiceModule || await import("/static/practice.js");
    } catch (error) {
      $("practice-status").textContent = "The practice game did not load; you can skip it.";
      $("practice-go").hidden = true;
    }
  }

  $("practice-go").addEventListener("click", () => {
    if (!practiceModule) return;
    $("practice-go").hidden = true;
    $("practice-stage").hidden = false;
    $("practice-status").textContent = "";
    $("practice-skip").textContent = "Stop and continue to the clips";
    practiceRun = practiceModule.playPractice({
      game: root.dataset.game,
      assignment: assignment.assignment,
      keys: (root.dataset.keys || "").split(" ").filter(Boolean),
      gamepad: root.dataset.gamepad === "true",
      canvas: $("practice-frame"),
      onHud: (hud) => {
        $("practice-score").textContent = String(hud.score);
        $("practice-time").textContent = hud.time_left.toFixed(1);
      },
      onEnd: async (end) => {
        practiceRun = null;
        $("practice-status").textContent = "Practice over: you scored " + end.score + ".";
        $("practice-skip").hidden = true;
        $("practice-next").hidden = false;
        if (!$("step-practice").hidden) {
          assignment = await call("GET", "/assignment").catch(() => assignment);
        }
      },
      onError: (error) => {
        practiceRun = null;
        $("practice-skip").textContent = "Skip the practice";
        $("practice-status").textContent = error.message;
        $("practice-go").hidden = false;
      },
    });
  });
  $("practice-next").addEventListener("click", () => nextItem());
  // Skipping a game under way stops it (the server ends and records it as the practice).
  $("practice-skip").addEventListener("click", () => {
    if (practiceRun) practiceRun.stop();
    practiceRun = null;
    nextItem();
  });

  // A reload resumes: a participant who has joined goes straight back to their next item.
  call("GET", "/assignment").then((data) => {
    assignment = data;
    if (data.next > 0 || data.completion) nextItem();
    else show("step-instructions");
  }).catch(() => {});
})();
