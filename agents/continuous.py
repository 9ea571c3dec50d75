"""What the continuous-action agents (DDPG, TRPO, GAIL) share: flat Box spaces, unit actions,
and the pieces of their training loops (saving state at a unit boundary, the end-of-run metrics).

The networks of these agents act in the unit box [-1, 1]^n (a tanh actor, a Gaussian policy's
mean); `unit_to_action` rescales to the env's bounds, as `agents.policy.Policy.act` does, and
`action_to_unit` is its inverse (demonstrations store actions as the env takes them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.envs import VectorStepper, make_vector_env
from agents.training import (
    Checkpoint,
    StopCallback,
    env_state,
    generator_states,
    restore_envs,
    restore_generators,
    stop_requested,
)
from games import GAMES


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
    return next((spec.name for spec in GAMES.values() if spec.env_id == env_id), env_id)


def training_metrics(
    env_steps: int, wall_s: float, episode_returns: list[float], **extra: Any
) -> dict[str, Any]:
    """The summary every continuous trainer returns: env steps, wall seconds (training only),
    steps/s, the returns of the episodes its cars finished, and what the trainer adds."""
    return {
        "env_steps": env_steps,
        "wall_s": wall_s,
        "steps_per_second": env_steps / wall_s if wall_s > 0 else float("nan"),
        "episode_returns": episode_returns,
        **extra,
    }


def stepper_state(stepper: VectorStepper) -> dict[str, Any]:
    """The envs a stepper drives (pickled whole) and which of them reset at the next step."""
    return {"envs": env_state(stepper.envs), "resetting": stepper._resetting.copy()}


def restore_stepper(state: Mapping[str, Any], observation_dtype: type | None) -> VectorStepper:
    stepper = VectorStepper(restore_envs(state["envs"]), observation_dtype)
    stepper._resetting[:] = state["resetting"]
    return stepper


def random_states(
    device: torch.device,
    rng: np.random.Generator | None = None,
    generator: torch.Generator | None = None,
) -> dict[str, Any]:
    """`agents.training.generator_states`, plus the CUDA generator when training on CUDA (where
    the replay buffer's and the policy's samples are drawn)."""
    states = generator_states(rng, generator)
    states["cuda"] = torch.cuda.get_rng_state(device) if device.type == "cuda" else None
    return states


def restore_random_states(
    states: Mapping[str, Any],
    device: torch.device,
    rng: np.random.Generator | None = None,
    generator: torch.Generator | None = None,
) -> None:
    restore_generators(states, rng, generator)
    if states.get("cuda") is not None:
        torch.cuda.set_rng_state(states["cuda"], device)


def load_checkpoint(checkpoint: Checkpoint | None, config: Any) -> dict[str, Any] | None:
    """The saved state to resume from, if any; refused when it was saved by another config."""
    if checkpoint is None:
        return None
    state = checkpoint.load()
    if state is not None and state["config"] != config_dict(config):
        raise ValueError(f"{checkpoint.path} was saved by a run of another configuration")
    return state


def config_dict(config: Any) -> dict[str, Any]:
    """A trainer's config as the dict its checkpoints are checked against."""
    return dataclasses.asdict(config)


def end_of_unit(
    checkpoint: Checkpoint | None,
    should_stop: StopCallback | None,
    state: Callable[[], dict[str, Any]],
) -> bool:
    """At a boundary between units of work: save `state()` when the checkpoint is due or the run
    is asked to stop; True when it is asked to stop."""
    stop = stop_requested(should_stop)
    if checkpoint is not None and (stop or checkpoint.due()):
        checkpoint.save(state())
    return stop
