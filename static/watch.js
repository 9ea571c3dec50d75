// Staff watch pages: a trained policy playing live, or a recorded episode replayed, through the
// staff socket /ws/watch/{game} (docs/protocol.md: the `watch` and `replay` messages). Frames
// are drawn by `FrameSocket` (static/stream.js), the same code the play page draws with.
// Nothing is recorded; nobody sends input.

import { FrameSocket } from "/static/stream.js";

const config = JSON.parse(document.getElementById("watch-config").textContent);
const $ = (id) => document.getElementById(id);

// Read by the browser tests.
const stats = { framesDrawn: 0, framesReceived: 0, episode: null, ended: null, errors: [] };
window.watchStats = stats;

let running = false;
let wantStart = false;

function startMessage() {
  if (config.mode === "watch") return { type: "watch", policy: config.policy, seed: null };
  return { type: "replay", episode: config.episode };
}

function setRunning(value) {
  running = value;
  $("watch-start").disabled = value;
  $("watch-stop").disabled = !value;
}

const stream = new FrameSocket({
  path: `/ws/watch/${encodeURIComponent(config.game)}`,
  canvas: $("frame"),
  stats,
  onOpen: () => {
    if (wantStart) {
      wantStart = false;
      stream.send(startMessage());
    }
  },
  onClose: (event) => {
    setRunning(false);
    if (event.code !== 1000 && event.code !== 1005) {
      $("watch-status").textContent = `Connection closed (${event.code} ${event.reason || ""}).`;
    }
  },
  onText: (message) => {
    switch (message.type) {
      case "episode":
        stats.episode = message.episode;
        stats.ended = null;
        stream.resetFrames(message.width, message.height);
        $("watch-status").textContent = config.mode === "watch" ? "Playing live…" : "Replaying…";
        setRunning(true);
        break;
      case "hud":
        $("score").textContent = String(message.score);
        $("time-left").textContent = message.time_left.toFixed(1);
        break;
      case "end":
        stats.ended = message;
        setRunning(false);
        $("score").textContent = String(message.score);
        $("watch-status").textContent =
          `Ended (${message.status}) after ${message.steps} steps, score ${message.score}.`;
        break;
      case "error":
        stats.errors.push(message.code);
        $("watch-status").textContent = `${message.code}: ${message.message}`;
        break;
    }
  },
});

$("watch-start").addEventListener("click", () => {
  if (running) return;
  $("watch-status").textContent = "Starting…";
  if (stream.open) stream.send(startMessage());
  else {
    wantStart = true;
    if (!stream.connected) stream.connect();
  }
});
$("watch-stop").addEventListener("click", () => stream.send({ type: "stop" }));
document.addEventListener("visibilitychange", () => {
  if (running) stream.send({ type: "visibility", hidden: document.hidden });
});
setRunning(false);
