// The play page: a client of the play protocol v1 (docs/protocol.md).
//
// Frames are drawn and acknowledged by `FrameSocket` (static/stream.js), so the server never has
// more than two frames in flight to us. Input messages carry the whole held-key set after every
// change and the seq of the newest frame on screen (the latency stamp). Keys are released when
// the window loses focus; a hidden tab pauses the game (the server records the pause). A dropped
// socket is reopened and the episode resumed where it stopped.

import { FrameSocket } from "/static/stream.js";

const config = JSON.parse(document.getElementById("play-config").textContent);
const knownKeys = new Set(config.keys);
const $ = (id) => document.getElementById(id);
const canvas = $("frame");

// Read by the browser test as well as by people debugging a session.
const stats = { framesDrawn: 0, framesReceived: 0, inputsSent: 0, episode: null, errors: [] };
window.playStats = stats;

let episodeId = null;
let playing = false; // an episode is running (or paused) on the server
let inputId = 0;
let held = new Set();
let axes = null;
let reconnectDelay = 250;
let wantStart = false;

const stream = new FrameSocket({
  path: `/ws/play/${encodeURIComponent(config.game)}`,
  canvas,
  stats,
  onText,
  onOpen: () => {
    reconnectDelay = 250;
    if (playing && episodeId) {
      $("status").textContent = "Reconnected, resuming…";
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
}

function send(message) {
  stream.send(message);
}

function connect() {
  stream.connect();
}

function onText(message) {
  switch (message.type) {
    case "episode":
      episodeId = message.episode;
      stats.episode = episodeId;
      playing = true;
      canvas.width = message.width;
      canvas.height = message.height;
      $("status").textContent = "";
      show("stage");
      break;
    case "hud":
      $("score").textContent = String(message.score);
      $("time-left").textContent = message.time_left.toFixed(1);
      $("paused").hidden = !message.paused;
      break;
    case "end":
      playing = false;
      releaseKeys();
      $("final-score").textContent = String(message.score);
      $("end-note").textContent =
        message.status === "completed" ? "" : "The game ended early.";
      show("end");
      break;
    case "error":
      stats.errors.push(message.code);
      $("status").textContent = `${message.code}: ${message.message}`;
      if (message.code === "unknown_episode") {
        playing = false;
        $("end-note").textContent = "The game could not be resumed.";
        show("end");
      }
      break;
  }
}

function sendInput() {
  if (!playing) return;
  inputId += 1;
  stats.inputsSent += 1;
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

// Gamepad (the racer): left stick x steers, right trigger minus left trigger drives.
function pollGamepad() {
  const pad = [...(navigator.getGamepads ? navigator.getGamepads() : [])].find(Boolean);
  if (pad && playing) {
    const steer = pad.axes[0] ?? 0;
    const drive = (pad.buttons[7]?.value ?? 0) - (pad.buttons[6]?.value ?? 0);
    const next = [clamp(steer), clamp(drive)].map((value) => Math.round(value * 100) / 100);
    const moved = axes === null || next.some((value, i) => Math.abs(value - axes[i]) >= 0.02);
    const idle = next.every((value) => Math.abs(value) < 0.05);
    if (moved && !(idle && axes === null)) {
      axes = idle ? null : next;
      sendInput();
    }
  }
  requestAnimationFrame(pollGamepad);
}

function clamp(value) {
  return Math.max(-1, Math.min(1, value));
}

function countdownThenStart() {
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
if (config.gamepad) requestAnimationFrame(pollGamepad);
show(config.consented ? "intro" : "consent");
