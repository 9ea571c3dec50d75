// The play page: a client of the play protocol v1 (docs/protocol.md).
//
// Frames are drawn and acknowledged by `FrameSocket` (static/stream.js), so the server never has
// more than two frames in flight to us. Input messages carry the whole held-key set after every
// change and the seq of the newest frame on screen (the latency stamp). Keys are released when
// the window loses focus; a hidden tab pauses the game (the server records the pause). A dropped
// socket is reopened and the episode resumed where it stopped; so is a reloaded page: the tab's
// sessionStorage keeps the running episode's id and the last input id, and the page sends
// `resume` when it loads. The frame is shown at its own aspect ratio, in whole multiples of its
// size wherever one fits the window. Stop ends the game early; a refused start (another tab
// plays already, the server is full) is said in words on the start panel.

import { changedGamepadAxes } from "/static/gamepad.js";
import { FrameSocket } from "/static/stream.js";

const config = JSON.parse(document.getElementById("play-config").textContent);
const knownKeys = new Set(config.keys);
const $ = (id) => document.getElementById(id);
const canvas = $("frame");

// Read by the browser test as well as by people debugging a session.
const stats = {
  framesDrawn: 0,
  framesReceived: 0,
  inputsSent: 0,
  episode: null,
  errors: [],
  resumeRetries: 0,
};
window.playStats = stats;

let episodeId = null;
let playing = false; // an episode is running (or paused) on the server
let inputId = 0;
let held = new Set();
let axes = null;
let reconnectDelay = 250;
let wantStart = false;
let resumeRetries = 0;
let stopped = false; // this page asked the server to stop the episode

// What a person is told when the server refuses, in words (docs/protocol.md, "Errors"). A
// refused start goes back to the start panel with the sentence; the other codes (an input a
// moment stale, an unknown key) are the page's own business and are not shown.
const REFUSED_START = {
  already_playing: "You are already playing in another tab or window. Finish or stop that game first, then press Start here.",
  server_busy: "The server is running as many games as it can just now. Please try again in a minute.",
  recording_stalled: "Games cannot be saved just now. Please try again in a few minutes.",
};
const ENDED_BY = {
  rate_limited: "The connection was closed: too many messages. Reload the page to play again.",
  too_many_errors: "The connection was closed after too many errors. Reload the page to play again.",
};

// The running episode of this tab, kept across reloads (never across tabs or browser restarts).
const storageKey = `humanlike.play.${config.game}`;
// A reloaded page may ask before the server saw the old socket drop, and a game whose process
// died on another host is taken over only once that process's heartbeat is 5 s old
// (app.play.instances.STALE_AFTER_S, refreshed every second): 8 s of asking covers both.
const RESUME_RETRIES = 32;
const RESUME_RETRY_MS = 250;

function remember() {
  try {
    sessionStorage.setItem(storageKey, JSON.stringify({ episode: episodeId, inputId }));
  } catch (error) {
    // Storage may be off (private modes): a reload then starts a new game.
  }
}

function forget() {
  try {
    sessionStorage.removeItem(storageKey);
  } catch (error) {
    // as above
  }
}

function remembered() {
  try {
    const saved = JSON.parse(sessionStorage.getItem(storageKey) || "null");
    if (saved && typeof saved.episode === "string" && Number.isInteger(saved.inputId)) return saved;
  } catch (error) {
    // unreadable: start afresh
  }
  return null;
}

const stream = new FrameSocket({
  path: `/ws/play/${encodeURIComponent(config.game)}`,
  canvas,
  stats,
  onText,
  onOpen: () => {
    reconnectDelay = 250;
    if (playing && episodeId) {
      if (!$("status").textContent) $("status").textContent = "Reconnected, resuming your game…";
      send({ type: "resume", episode: episodeId });
    } else if (wantStart) {
      wantStart = false;
      send({ type: "start", seed: null });
    }
  },
  onClose: () => {
    if (playing) {
      $("status").textContent = "Connection lost, reconnecting…";
      setTimeout(connect, reconnectDelay);
      reconnectDelay = Math.min(reconnectDelay * 2, 4000);
    }
  },
});

function show(section) {
  for (const id of ["consent", "intro", "stage", "end"]) $(id).hidden = id !== section;
  if (section === "stage") fitFrame();
}

// The frame at its own aspect ratio, as large as the window allows: a whole multiple of its size
// when at least one fits (pixels stay square and sharp), else scaled down to fit.
function fitFrame() {
  const stage = $("stage");
  if (stage.hidden) return;
  const hud = stage.querySelector(".hud");
  const stacked = getComputedStyle(stage).flexDirection === "column";
  const gap = 24;
  const margin = 16;
  const top = stage.getBoundingClientRect().top + window.scrollY;
  const roomWidth = stacked ? stage.clientWidth : stage.clientWidth - hud.offsetWidth - gap;
  const roomHeight =
    window.innerHeight - top - margin - (stacked ? hud.offsetHeight + gap : 0);
  let scale = Math.min(roomWidth / canvas.width, roomHeight / canvas.height);
  scale = scale >= 1 ? Math.floor(scale) : Math.max(scale, 0.1);
  const width = Math.round(canvas.width * scale);
  canvas.style.width = `${width}px`;
  canvas.style.height = `${Math.round((width * canvas.height) / canvas.width)}px`;
}

window.addEventListener("resize", fitFrame);

function send(message) {
  stream.send(message);
}

function connect() {
  stream.connect();
}

function onText(message) {
  switch (message.type) {
    case "episode": {
      const resumed = episodeId === message.episode;
      episodeId = message.episode;
      stats.episode = episodeId;
      playing = true;
      resumeRetries = 0;
      remember();
      canvas.width = message.width;
      canvas.height = message.height;
      stats.frameSize = [message.width, message.height];
      $("status").textContent = resumed ? "Resumed your game." : "";
      if (resumed) {
        setTimeout(() => {
          if ($("status").textContent === "Resumed your game.") $("status").textContent = "";
        }, 3000);
      }
      show("stage");
      break;
    }
    case "hud":
      $("score").textContent = String(message.score);
      $("time-left").textContent = message.time_left.toFixed(1);
      $("paused").hidden = !message.paused;
      break;
    case "end":
      playing = false;
      forget();
      releaseKeys();
      $("final-score").textContent = String(message.score);
      $("end-note").textContent = message.status === "completed" ? ""
        : stopped ? "You stopped the game." : "The game ended early.";
      stopped = false;
      show("end");
      break;
    case "error":
      if (message.code === "unknown_episode" && resumeRetries < RESUME_RETRIES) {
        // The server may not have seen the old socket (of the page before a reload) drop yet.
        resumeRetries += 1;
        stats.resumeRetries += 1;
        setTimeout(() => send({ type: "resume", episode: episodeId }), RESUME_RETRY_MS);
        break;
      }
      stats.errors.push(message.code);
      if (message.code === "consent_required") {
        show("consent");
      } else if (REFUSED_START[message.code] && !playing) {
        $("notice").textContent = REFUSED_START[message.code];
        $("notice").hidden = false;
        show("intro");
      } else if (["unknown_episode", "wrong_game", "not_replayable"].includes(message.code)) {
        playing = false;
        forget();
        $("end-note").textContent = "The game could not be resumed.";
        show("end");
      } else if (ENDED_BY[message.code]) {
        $("status").textContent = ENDED_BY[message.code];
      }
      break;
  }
}

function sendInput() {
  if (!playing) return;
  inputId += 1;
  stats.inputsSent += 1;
  remember();
  send({ type: "input", id: inputId, keys: [...held], axes, seen: stream.shownSeq });
}

function releaseKeys() {
  if (held.size === 0 && axes === null) return;
  held = new Set();
  axes = null;
  sendInput();
}

window.addEventListener("keydown", (event) => {
  if (!knownKeys.has(event.key)) return;
  event.preventDefault();
  if (held.has(event.key)) return; // auto-repeat: the held set did not change
  held.add(event.key);
  sendInput();
});

window.addEventListener("keyup", (event) => {
  if (!knownKeys.has(event.key)) return;
  event.preventDefault();
  if (held.delete(event.key)) sendInput();
});

window.addEventListener("blur", releaseKeys);

document.addEventListener("visibilitychange", () => {
  if (document.hidden) releaseKeys();
  if (playing) send({ type: "visibility", hidden: document.hidden });
});

// Gamepad (the racer): static/gamepad.js reads it.
function pollGamepad() {
  if (playing) {
    const next = changedGamepadAxes(axes);
    if (next !== undefined) {
      axes = next;
      sendInput();
    }
  }
  requestAnimationFrame(pollGamepad);
}

function countdownThenStart() {
  $("notice").hidden = true;
  show("stage");
  const overlay = $("countdown");
  overlay.hidden = false;
  let remaining = 3;
  overlay.textContent = String(remaining);
  const timer = setInterval(() => {
    remaining -= 1;
    if (remaining > 0) {
      overlay.textContent = String(remaining);
      return;
    }
    clearInterval(timer);
    overlay.hidden = true;
    held = new Set();
    stream.resetFrames();
    if (stream.open) send({ type: "start", seed: null });
    else {
      wantStart = true;
      if (!stream.connected) connect();
    }
  }, 1000);
}

async function agree() {
  $("consent-error").hidden = true;
  const response = await fetch("/api/participants", {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ consent: true, ...config.identifiers }),
    credentials: "same-origin",
  });
  if (!response.ok) {
    const body = await response.json().catch(() => ({}));
    $("consent-error").textContent = body.message || `could not register (${response.status})`;
    $("consent-error").hidden = false;
    return;
  }
  show("intro");
}

$("consent-agree").addEventListener("click", agree);
$("start").addEventListener("click", () => {
  connect();
  countdownThenStart();
});
$("again").addEventListener("click", countdownThenStart);
$("stop").addEventListener("click", () => {
  if (!playing) return;
  stopped = true;
  send({ type: "stop" });
});
if (config.gamepad) requestAnimationFrame(pollGamepad);

const saved = config.consented ? remembered() : null;
if (saved) {
  // A reload mid-game: take the same episode up again where it stands.
  episodeId = saved.episode;
  inputId = saved.inputId;
  playing = true;
  show("stage");
  $("status").textContent = "Resuming your game…";
  connect();
} else {
  show(config.consented ? "intro" : "consent");
}
