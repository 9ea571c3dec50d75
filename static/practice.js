// The study page's practice game: one game of the study's game on the play socket (protocol v1,
// docs/protocol.md), its `start` naming the participant's assignment so the server records it
// as their practice. Frames are drawn and acknowledged by `FrameSocket` (static/stream.js), as
// on the play page; input messages carry the whole held-key set after every change (and, for
// the racer, a gamepad's axes). Imported by static/study.js.

import { changedGamepadAxes } from "/static/gamepad.js";
import { FrameSocket } from "/static/stream.js";

// A phone or tablet: no hover and a coarse pointer; the game needs a keyboard or a gamepad.
export function looksLikePhone() {
  return window.matchMedia("(hover: none) and (pointer: coarse)").matches;
}

export function playPractice({ game, assignment, keys, gamepad, canvas, onHud, onEnd, onError }) {
  const knownKeys = new Set(keys);
  const stats = { framesDrawn: 0, framesReceived: 0, inputsSent: 0, episode: null };
  window.practiceStats = stats;
  let playing = false;
  let inputId = 0;
  let held = new Set();
  let axes = null;

  const stream = new FrameSocket({
    path: `/ws/play/${encodeURIComponent(game)}`,
    canvas,
    stats,
    onOpen: () => stream.send({ type: "start", seed: null, assignment }),
    onText: (message) => {
      if (message.type === "episode") {
        playing = true;
        stats.episode = message.episode;
        canvas.width = message.width;
        canvas.height = message.height;
        if (gamepad) requestAnimationFrame(pollGamepad);
      } else if (message.type === "hud") {
        onHud(message);
      } else if (message.type === "end") {
        finish();
        onEnd(message);
      } else if (message.type === "error" && !playing) {
        // Refused before the game started: this try is over (the page may offer another).
        finish();
        onError(message);
      }
    },
    onClose: () => {
      if (playing) {
        finish();
        onError({ code: "disconnected", message: "The connection was lost." });
      }
    },
  });

  function send() {
    if (!playing) return;
    inputId += 1;
    stats.inputsSent += 1;
    stream.send({ type: "input", id: inputId, keys: [...held], axes, seen: stream.shownSeq });
  }

  function release() {
    if (held.size === 0 && axes === null) return;
    held = new Set();
    axes = null;
    send();
  }

  function down(event) {
    if (!knownKeys.has(event.key)) return;
    event.preventDefault();
    if (held.has(event.key)) return;
    held.add(event.key);
    send();
  }

  function up(event) {
    if (!knownKeys.has(event.key)) return;
    event.preventDefault();
    if (held.delete(event.key)) send();
  }

  function visibility() {
    if (document.hidden) release();
    if (playing) stream.send({ type: "visibility", hidden: document.hidden });
  }

  // Gamepad (the racer): static/gamepad.js reads it.
  function pollGamepad() {
    if (!playing) return;
    const next = changedGamepadAxes(axes);
    if (next !== undefined) {
      axes = next;
      send();
    }
    requestAnimationFrame(pollGamepad);
  }

  function finish() {
    playing = false;
    window.removeEventListener("keydown", down);
    window.removeEventListener("keyup", up);
    window.removeEventListener("blur", release);
    document.removeEventListener("visibilitychange", visibility);
    stream.close();
  }

  window.addEventListener("keydown", down);
  window.addEventListener("keyup", up);
  window.addEventListener("blur", release);
  document.addEventListener("visibilitychange", visibility);
  stream.resetFrames();
  stream.connect();
  return { stop: () => stream.send({ type: "stop" }) };
}
