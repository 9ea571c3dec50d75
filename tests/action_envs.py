"""Tiny envs in which only the actions matter, shared by the agents' tests.

Nothing to see (the observation is constant) and episodes of a fixed length: a student can only
imitate the actions themselves, and a test can read what was executed from what the env reports.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from agents.policy import Policy
from agents.trpo import TRPO, TRPOConfig


class ActionMatchingEnv(gym.Env[np.ndarray, np.ndarray]):
    """Nothing to see and nothing to win: a student can only imitate the actions themselves."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    episode_steps = 50

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.steps = 0
        return np.zeros(2, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.steps += 1
        return np.zeros(2, np.float32), 0.0, False, self.steps >= self.episode_steps, {}


class ActionEchoEnv(ActionMatchingEnv):
    """Shows the agent the action it executed last, so a test can see what was executed."""

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        _, reward, terminated, truncated, info = super().step(action)
        return np.array([action[0], 0.0], np.float32), reward, terminated, truncated, info


class ActionRewardEnv(ActionMatchingEnv):
    """Pays the action executed: an episode's return is the sum of its 100 actions."""

    episode_steps = 100

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        observation, _, terminated, truncated, info = super().step(action)
        return observation, float(action[0]), terminated, truncated, info


ACTION_MATCHING_ID = "tests/ActionMatching-v0"
ACTION_ECHO_ID = "tests/ActionEcho-v0"
ACTION_REWARD_ID = "tests/ActionReward-v0"
for env_id, entry_point in (
    (ACTION_MATCHING_ID, ActionMatchingEnv),
    (ACTION_ECHO_ID, ActionEchoEnv),
    (ACTION_REWARD_ID, ActionRewardEnv),
):
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=entry_point)


def untrained_gaussian_policy(env_id: str) -> Policy:
    """The mean action of a fresh TRPO policy (seeded): a teacher whose actions are known."""
    torch.manual_seed(0)
    env = gym.make(env_id)
    learner = TRPO(
        TRPOConfig(env_id=env_id, hidden_sizes=(8,), device="cpu"),
        env.observation_space,
        env.action_space,
    )
    return learner.as_policy(env_id, env.observation_space, env.action_space, "trpo", {})
