// The racer's gamepad, read once an animation frame by the play page (static/play.js) and the
// study's practice game (static/practice.js): left stick x steers, right trigger minus left
// trigger drives, each clamped to [-1, 1] and rounded to hundredths.

const clamp = (value) => Math.max(-1, Math.min(1, value));

// The axes to send now that the last ones sent were `sent` (null: none, the pad idle), or
// undefined when there is nothing new to send: no pad, a move under 0.02 on both axes, or a pad
// still idle (both under 0.05). A pad going idle sends null once.
export function changedGamepadAxes(sent) {
  const pad = [...(navigator.getGamepads ? navigator.getGamepads() : [])].find(Boolean);
  if (!pad) return undefined;
  const steer = pad.axes[0] ?? 0;
  const drive = (pad.buttons[7]?.value ?? 0) - (pad.buttons[6]?.value ?? 0);
  const next = [clamp(steer), clamp(drive)].map((value) => Math.round(value * 100) / 100);
  const moved = sent === null || next.some((value, i) => Math.abs(value - sent[i]) >= 0.02);
  const idle = next.every((value) => Math.abs(value) < 0.05);
  if (!moved || (idle && sent === null)) return undefined;
  return idle ? null : next;
}
