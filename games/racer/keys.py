"""The racer's key map: held arrow keys (or WASD) ramped smoothly into analog `[steering, pedal]`,
and gamepad axes passed through.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from games.racer.dynamics import STEP_S
from games.spec import ARROW_KEYS

KEY_STEER_RAMP = 4.0
KEY_STEER_RETURN = 6.0
KEY_THROTTLE_RAMP = 3.0
KEY_BRAKE_RAMP = 6.0
KEY_PEDAL_RETURN = 5.0


def _ramp(value: float, target: float, rate_held: float, rate_released: float) -> float:
    """Move `value` toward `target` at `rate_held` per second, or `rate_released` toward 0."""
    step = (rate_held if target != 0.0 else rate_released) * STEP_S
    return value + float(np.clip(target - value, -step, step))


class RacerKeyMap:
    """Held keys → `[steering, pedal]`, ramped smoothly; gamepad axes pass through unchanged.

    ArrowLeft/ArrowRight (or A/D) steer, ArrowUp (W) is throttle, ArrowDown (S) brakes and
    reverses. Steering ramps toward ±1 at `KEY_STEER_RAMP`/s and returns to 0 at
    `KEY_STEER_RETURN`/s; the pedal ramps to +1 at `KEY_THROTTLE_RAMP`/s, to −1 at
    `KEY_BRAKE_RAMP`/s, and returns at `KEY_PEDAL_RETURN`/s. Opposite keys held together cancel.
    Called once per env step (30 Hz). Axes `[steering, pedal]`, when given, are clipped to
    [−1, 1] and become the ramp's state, so switching back to keys is smooth.
    """

    keys = frozenset(ARROW_KEYS)

    def __init__(self) -> None:
        self.steering = 0.0
        self.pedal = 0.0

    def reset(self) -> None:
        self.steering = 0.0
        self.pedal = 0.0

    def __call__(self, held: frozenset[str], axes: Sequence[float] | None = None) -> np.ndarray:
        unknown = sorted(set(held) - self.keys)
        if unknown:
            raise ValueError(f"unknown racer key(s) {unknown}; known keys: {sorted(self.keys)}")
        if axes is not None:
            values = np.asarray(axes, dtype=np.float64)
            if values.shape != (2,) or not np.all(np.isfinite(values)):
                raise ValueError(
                    f"racer axes must be 2 finite numbers [steering, pedal], got {axes!r}"
                )
            self.steering, self.pedal = (float(v) for v in np.clip(values, -1.0, 1.0))
            return np.array([self.steering, self.pedal], np.float32)
        pressed = {ARROW_KEYS[key] for key in held}
        steer_target = float(("ArrowRight" in pressed) - ("ArrowLeft" in pressed))
        pedal_target = float(("ArrowUp" in pressed) - ("ArrowDown" in pressed))
        self.steering = _ramp(self.steering, steer_target, KEY_STEER_RAMP, KEY_STEER_RETURN)
        pedal_rate = KEY_THROTTLE_RAMP if pedal_target > 0 else KEY_BRAKE_RAMP
        self.pedal = _ramp(self.pedal, pedal_target, pedal_rate, KEY_PEDAL_RETURN)
        return np.array([self.steering, self.pedal], np.float32)
