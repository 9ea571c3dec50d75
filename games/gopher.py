"""Gopher: Atari 2600 Gopher through ale-py (work in progress)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym

from games import GameSpec, register_game

FPS = 60


def _make_play_env(**kwargs: Any) -> gym.Env:
    raise NotImplementedError("gopher is being built")


def _not_ready(*args: Any, **kwargs: Any) -> Any:
    raise NotImplementedError("gopher is being built")


def score(rewards: Sequence[float], infos: Sequence[Mapping[str, Any]]) -> float:
    return float(sum(rewards))


register_game(
    GameSpec(
        name="gopher",
        env_id="humanlike/Gopher-v0",
        version="0",
        fps=FPS,
        duration_s=0.0,
        make_play_env=_make_play_env,
        make_key_map=_not_ready,
        bots={},
        score=score,
    ),
    entry_point="games.gopher:GopherEnv",
)
