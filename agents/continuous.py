"""What the continuous-action agents (DDPG, TRPO, GAIL) share: flat Box spaces and unit actions.

The networks of these agents act in the unit box [-1, 1]^n (a tanh actor, a Gaussian policy's
mean); `unit_to_action` rescales to the env's bounds, as `agents.policy.Policy.act` does, and
`action_to_unit` is its inverse (demonstrations store actions as the env takes them).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from agents.envs import make_vector_env
from games import spec_for_env


def make_box_vector_env(
    env_id: str, num_envs: int, env_kwargs: Mapping[str, Any] | None = None
) -> gym.vector.VectorEnv:
    """`agents.envs.make_vector_env`, refusing anything but flat Box observations and actions."""
    envs = make_vector_env(env_id, num_envs, env_kwargs)
    for name, space in (
        ("observation", envs.single_observation_space),
        ("action", envs.single_action_space),
    ):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            envs.close()
            raise ValueError(f"{env_id}: the {name} space must be a flat Box, got {space}")
    return envs


def box_spaces(envs: gym.vector.VectorEnv) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The single observation and action spaces of a `make_box_vector_env` env."""
    obs_space, act_space = envs.single_observation_space, envs.single_action_space
    if not isinstance(obs_space, gym.spaces.Box) or not isinstance(act_space, gym.spaces.Box):
        raise ValueError(f"expected Box spaces, got {obs_space} and {act_space}")
    return obs_space, act_space


def unit_to_action(unit: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """Actions in [-1, 1] (clipped first) rescaled to the bounds of `space`."""
    unit = np.clip(unit, -1.0, 1.0)
    return (space.low + (unit + 1.0) * (space.high - space.low) / 2).astype(space.dtype)


def action_to_unit(action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """The inverse of `unit_to_action`: env actions (clipped to the bounds) in [-1, 1]."""
    action = np.clip(action, space.low, space.high)
    return (2.0 * (action - space.low) / (space.high - space.low) - 1.0).astype(np.float32)


def game_name(env_id: str) -> str:
    """The `games.GAMES` name of an env id; other envs (the unit tests' Pendulum) go by their id."""
    spec = spec_for_env(env_id)
    return spec.name if spec is not None else env_id
