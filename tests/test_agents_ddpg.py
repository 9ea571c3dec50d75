"""DDPG: soft target updates, the replay ring, and a short run that learns Pendulum."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from agents.ddpg import DDPGConfig, ReplayBuffer, soft_update, train
from agents.policy import Policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_soft_update_moves_targets_a_fraction_tau_towards_the_source() -> None:
    source, target = nn.Linear(3, 2), nn.Linear(3, 2)
    before = [param.detach().clone() for param in target.parameters()]
    soft_update(target, source, tau=0.1)
    for old, new, learned in zip(before, target.parameters(), source.parameters(), strict=True):
        torch.testing.assert_close(new, 0.1 * learned + 0.9 * old)
    soft_update(target, source, tau=1.0)
    for new, learned in zip(target.parameters(), source.parameters(), strict=True):
        torch.testing.assert_close(new, learned)


def test_replay_buffer_overwrites_the_oldest_transitions() -> None:
    buffer = ReplayBuffer(capacity=5, obs_dim=1, act_dim=1, device=torch.device("cpu"))
    for start in (0, 3, 6):
        values = np.arange(start, start + 3, dtype=np.float32)
        buffer.add(values[:, None], values[:, None], values, values[:, None], values > 7)
    assert buffer.size == 5
    assert sorted(buffer.rewards.tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]
    obs, actions, rewards, next_obs, terminated = buffer.sample(64)
    torch.testing.assert_close(obs[:, 0], rewards)
    torch.testing.assert_close(terminated, (rewards > 7).float())


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="tau"):
        DDPGConfig(tau=0.0)
    with pytest.raises(ValueError, match="batch_size"):
        DDPGConfig(batch_size=0)
    with pytest.raises(ValueError, match="exploration_bias"):
        DDPGConfig(exploration_bias=(0.0, 1.5))


def _mean_return(policy: Policy, episodes: int = 4) -> float:
    env = gym.make("Pendulum-v1")
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=100 + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy.act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def test_short_training_run_learns_to_swing_up_the_pendulum() -> None:
    config = DDPGConfig(
        env_id="Pendulum-v1",
        num_envs=4,
        total_steps=6_000,
        learning_starts=1_000,
        batch_size=128,
        gradient_steps=4,
        hidden_sizes=(64, 64),
        critic_lr=1e-3,
        device="cpu",
    )
    untrained, _ = train(DDPGConfig(**{**config.__dict__, "total_steps": 4}))
    policy, metrics = train(config)
    assert metrics["env_steps"] == 6_000
    assert metrics["gradient_updates"] == 4 * (6_000 - 1_000) // 4
    assert policy.metadata["algorithm"] == "ddpg" and policy.metadata["outputs"] == "actions"
    untrained_return, trained_return = _mean_return(untrained), _mean_return(policy)
    assert trained_return > untrained_return + 300, (untrained_return, trained_return)
    assert trained_return > -700
