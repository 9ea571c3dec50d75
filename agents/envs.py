"""Batched environments for training and evaluation.

`make_batched_env` returns a Gymnasium vector env of `num_envs` games of `env_id`: the game's own
NumPy vector env where it registers a `vector_entry_point` (Apple, CartPole), else a
`SyncVectorEnv` of single envs (Gopher through ALE, where `env_kwargs` may hold
`max_episode_steps`). Agents rely on Gymnasium's NEXT_STEP autoreset, so any other mode is an
error here rather than silently wrong transitions later.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
from gymnasium.vector import AutoresetMode

import games  # noqa: F401  (registers the humanlike/* env ids)


def make_batched_env(
    env_id: str, num_envs: int, env_kwargs: Mapping[str, Any] | None = None
) -> gym.vector.VectorEnv:
    mode = "vector_entry_point" if gym.spec(env_id).vector_entry_point is not None else "sync"
    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, **(env_kwargs or {}))
    autoreset_mode = envs.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    if autoreset_mode != AutoresetMode.NEXT_STEP:
        envs.close()
        raise ValueError(
            f"{env_id}: agents need NEXT_STEP autoreset, the env uses {autoreset_mode}"
        )
    return envs
