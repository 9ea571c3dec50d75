"""The one way agents get environments: batched, with one autoreset policy.

`make_vector_env` returns `num_envs` games of `env_id` as a Gymnasium vector env: the game's own
NumPy vector env where it registers a `vector_entry_point` (Apple, the racer), else a
`SyncVectorEnv` of single envs (Gopher through ALE, where `env_kwargs` may hold
`max_episode_steps`; the classic-control envs the tests use).

Every trainer and evaluator steps it through `VectorStepper`, in Gymnasium's NEXT_STEP autoreset
mode (its default, and the mode of every game here): the step that ends an episode returns the
true final observation; the *next* step ignores its action, resets that sub-env, and is no
transition at all. `VectorStepper` marks those rows invalid and keeps terminations (a crash,
never bootstrapped) and truncations (a time limit) apart, so no learner mistakes a reset for a
transition. Any other autoreset mode is refused here rather than silently wrong later.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

import games  # noqa: F401  (registers the humanlike/* env ids)


def make_vector_env(
    env_id: str, num_envs: int, env_kwargs: Mapping[str, Any] | None = None
) -> gym.vector.VectorEnv:
    """`num_envs` copies of `env_id`, batched, in NEXT_STEP autoreset mode."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    mode = "vector_entry_point" if gym.spec(env_id).vector_entry_point is not None else "sync"
    envs = gym.make_vec(
        env_id, num_envs=num_envs, vectorization_mode=mode, **dict(env_kwargs or {})
    )
    try:
        check_autoreset(envs)
    except ValueError:
        envs.close()
        raise
    return envs


def check_autoreset(envs: gym.vector.VectorEnv) -> None:
    mode = envs.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    if mode != AutoresetMode.NEXT_STEP:
        name = envs.spec.id if envs.spec else type(envs).__name__
        raise ValueError(f"{name}: agents need NEXT_STEP autoreset, the env uses {mode}")


def env_state(envs: gym.vector.VectorEnv) -> bytes:
    """The whole environment, pickled (cloudpickle: Gymnasium's vector envs hold closures)."""
    return cloudpickle.dumps(envs)


def restore_envs(state: bytes) -> gym.vector.VectorEnv:
    envs: gym.vector.VectorEnv = cloudpickle.loads(state)
    return envs


@dataclass
class VectorStep:
    """One step of every sub-env, as transitions."""

    obs: np.ndarray
    """What each sub-env shows now: the observation to act on at the next step, and the true
    next observation of the transition just made (in NEXT_STEP mode the step that ends an
    episode returns its final observation; the reset comes one step later)."""
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    valid: np.ndarray
    """False for rows that were an automatic reset, not a transition (NEXT_STEP mode only)."""
    infos: dict[str, Any]


class VectorStepper:
    """Steps a NEXT_STEP vector env and reports transitions, leaving out the reset steps.

    `observation_dtype` casts the observations the env returns (the continuous agents read
    float32), `reward_dtype` its rewards (float32 for learners, None to keep the env's own: the
    scores sum the racer's float64 distances)."""

    def __init__(
        self,
        envs: gym.vector.VectorEnv,
        observation_dtype: type | None = None,
        reward_dtype: type | None = np.float32,
    ) -> None:
        check_autoreset(envs)
        self.envs = envs
        self.observation_dtype = observation_dtype
        self.reward_dtype = reward_dtype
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
        return np.asarray(obs, dtype=self.observation_dtype)

    def state(self) -> dict[str, Any]:
        """The envs it drives, pickled whole, and which of them reset at the next step: what a
        checkpoint needs to go on exactly where it stopped."""
        return {"envs": env_state(self.envs), "resetting": self._resetting.copy()}

    @classmethod
    def restore(
        cls, state: Mapping[str, Any], observation_dtype: type | None = None
    ) -> VectorStepper:
        stepper = cls(restore_envs(state["envs"]), observation_dtype)
        stepper._resetting[:] = state["resetting"]
        return stepper

    def step(self, actions: np.ndarray) -> VectorStep:
        obs, rewards, terminated, truncated, infos = self.envs.step(actions)
        obs = np.asarray(obs, dtype=self.observation_dtype)
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        valid = ~self._resetting
        self._resetting = terminated | truncated
        return VectorStep(
            obs=obs,
            rewards=np.asarray(rewards, dtype=self.reward_dtype),
            terminated=terminated & valid,
            truncated=truncated & valid,
            valid=valid,
            infos=infos,
        )
