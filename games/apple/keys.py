"""Apple's key map: held arrow keys (and gamepad axes) to one of the nine actions."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from games.spec import ARROW_KEYS

_ARROW_DIRECTIONS = {
    "ArrowLeft": (-1, 0),
    "ArrowRight": (1, 0),
    "ArrowUp": (0, -1),
    "ArrowDown": (0, 1),
}
KEY_DIRECTIONS: dict[str, tuple[int, int]] = {
    key: _ARROW_DIRECTIONS[arrow] for key, arrow in ARROW_KEYS.items()
}
"""Each key a person steers with (`games.spec.ARROW_KEYS`) and the direction it pushes."""


def action_from_direction(dx: int, dy: int) -> int:
    """The action index of a move direction, each component in {-1, 0, 1}."""
    return (dy + 1) * 3 + (dx + 1)


class AppleKeyMap:
    """Held keys (and optionally gamepad axes) to an Apple action.

    Each held key pushes one way; pushes add up per axis and are clipped, so opposite keys cancel.
    A gamepad stick counts as a push where an axis is past `AXIS_DEAD_ZONE`.
    """

    AXIS_DEAD_ZONE = 0.5
    keys = frozenset(KEY_DIRECTIONS)

    def reset(self) -> None:
        """Stateless: nothing to reset."""

    def __call__(self, held: frozenset[str], axes: Sequence[float] | None = None) -> int:
        unknown = sorted(set(held) - self.keys)
        if unknown:
            raise ValueError(f"unknown key(s) for apple: {', '.join(map(repr, unknown))}")
        dx = sum(KEY_DIRECTIONS[key][0] for key in set(held))
        dy = sum(KEY_DIRECTIONS[key][1] for key in set(held))
        if axes is not None:
            if len(axes) < 2 or not all(np.isfinite(a) and -1.0 <= a <= 1.0 for a in axes[:2]):
                raise ValueError(f"axes must hold at least two values in [-1, 1], got {axes!r}")
            dx += int(np.sign(axes[0])) if abs(axes[0]) > self.AXIS_DEAD_ZONE else 0
            dy += int(np.sign(axes[1])) if abs(axes[1]) > self.AXIS_DEAD_ZONE else 0
        return action_from_direction(int(np.clip(dx, -1, 1)), int(np.clip(dy, -1, 1)))
