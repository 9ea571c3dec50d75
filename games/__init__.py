"""The games people play and agents learn: Apple, Gopher and Racer as Gymnasium environments.

Importing this package registers `humanlike/Apple-v0`, `humanlike/Gopher-v0` and
`humanlike/Racer-v0` with Gymnasium and fills `GAMES`, the one table the service, the recorder,
the bots and the agents read a game's facts from.

Contracts shared by every game module:

- `KeyMap`: turns the set of keys a person holds (browser `KeyboardEvent.key` names, e.g.
  "ArrowUp") plus optional gamepad axes in [-1, 1] into one action of the env's action space.
  It may carry state (the racer ramps held keys smoothly), hence `reset()`.
- `Bot`: a scripted demonstrator. It sees what the env returns and answers with the keys it
  holds, so every bot action passes through the same `KeyMap` a person uses.
- `score(rewards, infos)`: the paper's metric of the game, from one episode's per-step rewards
  and info dicts (only the keys named in `GameSpec.info_keys` are ever needed, so a recorder
  need keep only those).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym


class KeyMap(Protocol):
    keys: frozenset[str]

    def reset(self) -> None: ...

    def __call__(self, held: frozenset[str], axes: Sequence[float] | None = None) -> Any: ...


class Bot(Protocol):
    def reset(self, seed: int | None = None) -> None: ...

    def held_keys(self, observation: Any, info: Mapping[str, Any]) -> frozenset[str]: ...


@dataclass(frozen=True)
class GameSpec:
    """What the rest of the product needs to know about one game."""

    name: str
    env_id: str
    version: str
    fps: int
    """Tick rate at which people play (and frames are streamed)."""
    duration_s: float
    """Length of a played episode in seconds; an upper bound where the game can end sooner
    (Gopher ends when the carrots are gone)."""
    make_play_env: Callable[..., gym.Env]
    """The env a person plays, at `fps`, with `render_mode="rgb_array"`."""
    make_key_map: Callable[[], KeyMap]
    bots: Mapping[str, Callable[[], Bot]]
    score: Callable[[Sequence[float], Sequence[Mapping[str, Any]]], float]
    info_keys: tuple[str, ...] = ()
    """Per-step info keys a recording must keep so that `score` can be recomputed."""


GAMES: dict[str, GameSpec] = {}


def register_game(spec: GameSpec, **gym_kwargs: Any) -> None:
    GAMES[spec.name] = spec
    if spec.env_id not in gym.registry:
        gym.register(id=spec.env_id, **gym_kwargs)


# Each game module calls register_game(...) at import time.
from games import apple, gopher, racer  # noqa: E402, F401
