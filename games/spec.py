"""The contracts every game module fulfils, and the table they register themselves in.

This module imports no game, so a game can import it without importing its siblings; the
`games` package imports the games (which registers them) and re-exports what is defined here.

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

import functools
from collections.abc import Callable, Collection, Mapping, Sequence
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
"""Every registered game by name, filled as the game modules are imported."""


def no_such_game(name: str) -> str:
    """What a person is told for a game name that is none of `GAMES` (a mistyped address, a
    study file): the games there are, as a sentence."""
    names = sorted(GAMES)
    listed = ", ".join(names[:-1]) + f" and {names[-1]}" if len(names) > 1 else "".join(names)
    return f"There is no game called “{name[:40]}”. The games are {listed}."


def register_game(spec: GameSpec, **gym_kwargs: Any) -> None:
    """Add `spec` to `GAMES` and register its env id with Gymnasium (once per process)."""
    GAMES[spec.name] = spec
    if spec.env_id not in gym.registry:
        gym.register(id=spec.env_id, **gym_kwargs)


def registered_play_env(env_id: str) -> Callable[..., gym.Env]:
    """The `GameSpec.make_play_env` of a game people play on its own registered env:
    `gym.make(env_id, render_mode="rgb_array", **kwargs)`."""
    return functools.partial(gym.make, env_id, render_mode="rgb_array")


def spec_for_env(env_id: str) -> GameSpec | None:
    """The registered game whose env id is `env_id`, or None if no game has it."""
    return next((spec for spec in GAMES.values() if spec.env_id == env_id), None)


ARROW_KEYS: Mapping[str, str] = {
    "ArrowLeft": "ArrowLeft",
    "ArrowRight": "ArrowRight",
    "ArrowUp": "ArrowUp",
    "ArrowDown": "ArrowDown",
    "a": "ArrowLeft",
    "d": "ArrowRight",
    "w": "ArrowUp",
    "s": "ArrowDown",
    "A": "ArrowLeft",
    "D": "ArrowRight",
    "W": "ArrowUp",
    "S": "ArrowDown",
}
"""Browser `KeyboardEvent.key` names a person steers with, each to the arrow key it stands for:
the arrows themselves and WASD in either case (Shift or Caps Lock changes the reported letter)."""


def check_render_mode(render_mode: str | None, modes: Collection[str] = ("rgb_array",)) -> None:
    """Raise `ValueError` unless `render_mode` is None or one of the env's `modes`."""
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be None or one of {sorted(modes)}, got {render_mode!r}")
