"""Apple: the paper's 2D apple-collecting game (work in progress)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym

from games import GameSpec, register_game

FPS = 30
DURATION_S = 30.0


def _make_play_env(**kwargs: Any) -> gym.Env:
    return gym.make("humanlike/Apple-v0", render_mode="rgb_array", **kwargs)


def _not_ready(*args: Any, **kwargs: Any) -> Any:
    raise NotImplementedError("apple is being built")


def score(rewards: Sequence[float], infos: Sequence[Mapping[str, Any]]) -> float:
    return float(sum(1 for reward in rewards if reward > 0))


register_game(
    GameSpec(
        name="apple",
        env_id="humanlike/Apple-v0",
        version="0",
        fps=FPS,
        duration_s=DURATION_S,
        make_play_env=_make_play_env,
        make_key_map=_not_ready,
        bots={},
        score=score,
    ),
    entry_point="games.apple:AppleEnv",
    vector_entry_point="games.apple:AppleVectorEnv",
)
