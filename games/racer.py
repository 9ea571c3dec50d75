"""Racer: a top-down circuit racing game, the project's stand-in for TORCS (work in progress)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym

from games import GameSpec, register_game

FPS = 30
DURATION_S = 60.0


def _make_play_env(**kwargs: Any) -> gym.Env:
    return gym.make("humanlike/Racer-v0", render_mode="rgb_array", **kwargs)


def _not_ready(*args: Any, **kwargs: Any) -> Any:
    raise NotImplementedError("the racer is being built")


def score(rewards: Sequence[float], infos: Sequence[Mapping[str, Any]]) -> float:
    raise NotImplementedError("the racer is being built")


register_game(
    GameSpec(
        name="racer",
        env_id="humanlike/Racer-v0",
        version="0",
        fps=FPS,
        duration_s=DURATION_S,
        make_play_env=_make_play_env,
        make_key_map=_not_ready,
        bots={},
        score=score,
        info_keys=("incident",),
    ),
    entry_point="games.racer:RacerEnv",
)
