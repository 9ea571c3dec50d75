"""Apple's scripted players: `optimal` (straight for the apple) and `humanlike` (the paper's
participants as they described themselves), both holding keys as a person would; and two other
settings of the `humanlike` bot's habits (`DEMONSTRATOR_STYLES`), the demonstrators of the
data-size curves."""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from games.apple.env import SPEED


def _keys_toward(delta_x: float, delta_y: float, dead_zone: float) -> frozenset[str]:
    keys = set()
    if delta_x > dead_zone:
        keys.add("ArrowRight")
    elif delta_x < -dead_zone:
        keys.add("ArrowLeft")
    if delta_y > dead_zone:
        keys.add("ArrowDown")
    elif delta_y < -dead_zone:
        keys.add("ArrowUp")
    return frozenset(keys)


class OptimalBot:
    """Heads straight for the apple at full speed on both axes (the shortest path with these
    moves); deterministic, so its seed is ignored."""

    def reset(self, seed: int | None = None) -> None:
        """Stateless: nothing to reset."""

    def held_keys(self, observation: Any, info: Mapping[str, Any]) -> frozenset[str]:
        (avatar_x, avatar_y), (apple_x, apple_y) = info["avatar"], info["apple"]
        return _keys_toward(apple_x - avatar_x, apple_y - avatar_y, SPEED / 2)


class HumanlikeBot:
    """Plays like the paper's participants described themselves.

    - Reaction: after an apple appears it keeps doing what it did for 200-300 ms
      (`REACTION_STEPS`) before it turns to the new apple.
    - Perception: it steers by where it saw the avatar `PERCEPTION_LAG_STEPS` ago, so it
      overshoots a little and corrects.
    - Aim noise: it aims at a point off the apple (`AIM_NOISE_PX`), re-aimed when it arrives
      and misses, after a shorter reaction.
    - Hesitation: now and then it lets go of every key for a moment.
    - One axis, then the other: on some apples it closes the longer axis first.
    """

    REACTION_STEPS = (6, 10)
    """Range (low inclusive, high exclusive) of the reaction delay in steps: 200-300 ms."""
    CORRECTION_STEPS = (3, 6)
    PERCEPTION_LAG_STEPS = 3
    AIM_NOISE_PX = 8.0
    HESITATION_PROBABILITY = 0.02
    HESITATION_STEPS = (4, 12)
    ONE_AXIS_FIRST_PROBABILITY = 0.35
    DEAD_ZONE_PX = 3.0

    def __init__(self) -> None:
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)
        self._apple_index = -1
        self._wait = 0
        self._aim = (0.0, 0.0)
        self._first_axis: int | None = None
        self._held: frozenset[str] = frozenset()
        self._seen_avatar: deque[tuple[int, int]] = deque(maxlen=self.PERCEPTION_LAG_STEPS + 1)

    def held_keys(self, observation: Any, info: Mapping[str, Any]) -> frozenset[str]:
        rng = self._rng
        self._seen_avatar.append(info["avatar"])
        avatar_x, avatar_y = self._seen_avatar[0]
        apple_x, apple_y = info["apple"]
        if info["apple_index"] != self._apple_index:
            self._apple_index = info["apple_index"]
            self._wait = int(rng.integers(*self.REACTION_STEPS))
            self._aim = tuple(rng.normal(0.0, self.AIM_NOISE_PX, 2))
            longer_axis = int(abs(apple_y - avatar_y) > abs(apple_x - avatar_x))
            one_axis_first = rng.random() < self.ONE_AXIS_FIRST_PROBABILITY
            self._first_axis = longer_axis if one_axis_first else None
        elif self._wait == 0 and rng.random() < self.HESITATION_PROBABILITY:
            self._wait = int(rng.integers(*self.HESITATION_STEPS))
            self._held = frozenset()
        if self._wait > 0:
            self._wait -= 1
            return self._held
        delta_x = apple_x + self._aim[0] - avatar_x
        delta_y = apple_y + self._aim[1] - avatar_y
        if self._first_axis is not None:
            if abs((delta_x, delta_y)[self._first_axis]) > self.DEAD_ZONE_PX:
                delta_x, delta_y = (delta_x, 0.0) if self._first_axis == 0 else (0.0, delta_y)
            else:
                self._first_axis = None
        keys = _keys_toward(delta_x, delta_y, self.DEAD_ZONE_PX)
        if not keys:
            # Arrived at the aim point but the apple is still there: look again, aim closer.
            self._wait = int(rng.integers(*self.CORRECTION_STEPS))
            self._aim = tuple(rng.normal(0.0, self.AIM_NOISE_PX / 3, 2))
        self._held = keys
        return keys


class HesitantBot(HumanlikeBot):
    """Slow to react (400-600 ms), closes one axis first on nine apples of ten, a wide dead
    zone, hesitates twice as often."""

    REACTION_STEPS = (12, 18)
    ONE_AXIS_FIRST_PROBABILITY = 0.9
    DEAD_ZONE_PX = 6.0
    HESITATION_PROBABILITY = 0.04


class JitteryBot(HumanlikeBot):
    """Quick (100-200 ms) but imprecise: twice the aim noise, no axis habit, never hesitates."""

    REACTION_STEPS = (3, 6)
    AIM_NOISE_PX = 16.0
    ONE_AXIS_FIRST_PROBABILITY = 0.0
    HESITATION_PROBABILITY = 0.0


DEMONSTRATOR_STYLES: dict[str, type[HumanlikeBot]] = {
    "humanlike": HumanlikeBot,
    "hesitant": HesitantBot,
    "jittery": JitteryBot,
}
"""The `humanlike` bot and two other settings of its parameters: the demonstrators of the
data-size curves (`agents.pipelines.data_size_curves`), people differing in their habits. Not
among the game's bots (`GameSpec.bots`): a recording names one of those."""
