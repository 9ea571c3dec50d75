"""What the continuous-action agents (DDPG, TRPO, GAIL) share: batched envs and their actions.

`make_vector_env` builds `num_envs` copies of a game: the game's own NumPy vector env where it
registers a `vector_entry_point` (the racer does), otherwise Gymnasium's `SyncVectorEnv` (Pendulum
and the other classic-control envs the unit tests use).

Gymnasium 1.x vector envs reset a finished sub-env by themselves, in one of two modes, and the
learning code must not mistake a reset for a transition:

- `SAME_STEP`: the step that ends an episode returns the *reset* observation; the true final
  observation is in `info["final_obs"]`.
- `NEXT_STEP` (Gymnasium's default): the step that ends an episode returns the true final
  observation; the *next* step ignores its action, resets, and is no transition at all.

`VectorStepper` hides the difference: every step gives, per sub-env, the observation to act on
next, the true next observation of the transition just made, terminations and truncations kept
apart (a crash is not a time limit: only the latter is bootstrapped), and a mask of the rows that
are real transitions.

The networks of these agents act in the unit box [-1, 1]^n (a tanh actor, a Gaussian policy's
mean); `unit_to_action` rescales to the env's bounds, as `agents.policy.Policy.act` does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from games import GAMES


def make_vector_env(
    env_id: str, num_envs: int, env_kwargs: dict[str, Any] | None = None
) -> gym.vector.VectorEnv:
    """`num_envs` copies of `env_id` with Box observations and Box actions, batched."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    spec = gym.spec(env_id)
    kwargs = dict(env_kwargs or {})
    if spec.vector_entry_point is not None:
        envs = gym.make_vec(
            env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs
        )
    else:
        envs = gym.make_vec(
            env_id,
            num_envs=num_envs,
            vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
            **kwargs,
        )
    for name, space in (
        ("observation", envs.single_observation_space),
        ("action", envs.single_action_space),
    ):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{env_id}: the {name} space must be a flat Box, got {space}")
    return envs


@dataclass
class VectorStep:
    """One step of every sub-env, as transitions."""

    obs: np.ndarray
    """What each sub-env shows now: the observation to act on at the next step."""
    next_obs: np.ndarray
    """The true next observation of the transition just made (the final one when it ended)."""
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    valid: np.ndarray
    """False for rows that were an automatic reset, not a transition (NEXT_STEP mode only)."""
    infos: dict[str, Any]


class VectorStepper:
    """Steps a vector env and reports transitions whatever its autoreset mode."""

    def __init__(self, envs: gym.vector.VectorEnv) -> None:
        mode = envs.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"unsupported autoreset mode {mode}: episodes must reset themselves")
        self.envs = envs
        self.same_step = mode == AutoresetMode.SAME_STEP
        self._resetting = np.zeros(envs.num_envs, dtype=bool)

    def reset(self, seed: int | None = None, stagger: bool = False) -> np.ndarray:
        """Reset every env; with `stagger`, spread their episodes' clocks (the racer's
        `staggered_reset`) so that a batch of steps covers every moment of an episode rather
        than the same one N times: an env whose episodes all last as long, and that resets all
        its cars together, otherwise keeps them in lockstep."""
        if stagger and not self.envs.metadata.get("staggered_reset", False):
            raise ValueError(
                f"{self.envs.spec.id if self.envs.spec else self.envs} cannot stagger its "
                "episodes (its metadata has no 'staggered_reset')"
            )
        obs, _ = self.envs.reset(seed=seed, options={"stagger": True} if stagger else None)
        self._resetting[:] = False
        return np.asarray(obs, dtype=np.float32)

    def step(self, actions: np.ndarray) -> VectorStep:
        obs, rewards, terminated, truncated, infos = self.envs.step(actions)
        obs = np.asarray(obs, dtype=np.float32)
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        next_obs = obs.copy()
        if self.same_step:
            valid = np.ones(self.envs.num_envs, dtype=bool)
            ended = infos.get("_final_obs")
            if ended is not None and np.any(ended):
                for i in np.flatnonzero(ended):
                    next_obs[i] = infos["final_obs"][i]
        else:
            valid = ~self._resetting
            self._resetting = terminated | truncated
        return VectorStep(
            obs=obs,
            next_obs=next_obs,
            rewards=np.asarray(rewards, dtype=np.float32),
            terminated=terminated & valid,
            truncated=truncated & valid,
            valid=valid,
            infos=infos,
        )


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
    return next((spec.name for spec in GAMES.values() if spec.env_id == env_id), env_id)
