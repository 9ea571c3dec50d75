"""The DQN teacher (agents.dqn): schedule, buffer, targets, and a tiny run that learns."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from torch import nn

from agents.dqn import (
    DQNConfig,
    ReplayBuffer,
    apple_config,
    gopher_config,
    linear_schedule,
    td_targets,
    train,
)
from agents.evaluate import evaluate_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _episode_length(rewards: list[float], infos: list[dict]) -> float:
    return float(len(rewards))


def test_linear_epsilon_schedule() -> None:
    assert linear_schedule(1.0, 0.1, 100, 0) == 1.0
    assert linear_schedule(1.0, 0.1, 100, 50) == pytest.approx(0.55)
    assert linear_schedule(1.0, 0.1, 100, 100) == pytest.approx(0.1)
    assert linear_schedule(1.0, 0.1, 100, 10_000) == pytest.approx(0.1)


def test_paper_presets() -> None:
    apple, gopher = apple_config(), gopher_config()
    assert (apple.start_epsilon, apple.end_epsilon, apple.buffer_size) == (1.0, 0.1, 200_000)
    assert (gopher.start_epsilon, gopher.end_epsilon, gopher.buffer_size) == (1.0, 0.01, 10**6)
    assert gopher.env_id == "humanlike/Gopher-v0" and apple.env_id == "humanlike/Apple-v0"


def test_replay_buffer_keeps_the_latest_transitions() -> None:
    space = spaces.Box(0, 255, shape=(2,), dtype=np.uint8)
    buffer = ReplayBuffer(capacity=5, observation_space=space, device=torch.device("cpu"))
    for start in (0, 3):
        count = 3 if start == 0 else 4
        values = np.arange(start, start + count)
        observations = np.stack([values, values], axis=1).astype(np.uint8)
        buffer.add(observations, observations + 1, values, values * 1.0, values % 2)
    assert buffer.size == 5
    assert buffer.observations.dtype == torch.uint8
    assert sorted(buffer.actions.tolist()) == [2, 3, 4, 5, 6]
    sampled = buffer.sample(64, torch.Generator().manual_seed(0))
    observations, actions, rewards, next_observations, terminations = sampled
    torch.testing.assert_close(observations[:, 0].long(), actions)
    torch.testing.assert_close(next_observations[:, 0].long(), actions + 1)
    torch.testing.assert_close(rewards, actions.float())
    torch.testing.assert_close(terminations, (actions % 2).float())


class _ConstantQ(nn.Module):
    def __init__(self, values: list[float]) -> None:
        super().__init__()
        self.values = torch.tensor(values)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.values.expand(len(observations), -1)


def test_td_targets_bootstrap_from_the_target_network_unless_terminated() -> None:
    target = _ConstantQ([1.0, 5.0, 2.0])
    targets = td_targets(
        target,
        rewards=torch.tensor([1.0, 1.0]),
        next_observations=torch.zeros(2, 4),
        terminations=torch.tensor([0.0, 1.0]),
        gamma=0.9,
    )
    torch.testing.assert_close(targets, torch.tensor([1.0 + 0.9 * 5.0, 1.0]))


def test_double_q_targets_value_the_online_networks_choice_with_the_target_network() -> None:
    target, online = _ConstantQ([1.0, 5.0, 2.0]), _ConstantQ([0.0, 1.0, 3.0])
    targets = td_targets(
        target,
        rewards=torch.tensor([1.0, 1.0]),
        next_observations=torch.zeros(2, 4),
        terminations=torch.tensor([0.0, 1.0]),
        gamma=0.9,
        online_network=online,
    )
    # The online network picks action 2; the target network's value of it (2.0) is used,
    # not the target network's own maximum (5.0).
    torch.testing.assert_close(targets, torch.tensor([1.0 + 0.9 * 2.0, 1.0]))


def _cartpole_config(**overrides: object) -> DQNConfig:
    settings: dict = {
        "env_id": "CartPole-v1",
        "game": "cartpole",
        "num_envs": 16,
        "total_steps": 24_000,
        "buffer_size": 24_000,
        "learning_rate": 1e-3,
        "batch_size": 128,
        "end_epsilon": 0.05,
        "exploration_fraction": 0.3,
        "learning_starts": 2_000,
        "target_update_interval": 2_000,
        "log_interval": 4_000,
        "device": "cpu",
    }
    return DQNConfig(**{**settings, **overrides})


def test_tiny_cartpole_run_learns_and_syncs_its_target() -> None:
    config = _cartpole_config()
    policy, history = train(config)

    evaluation = {"env_id": "CartPole-v1", "score": _episode_length, "num_envs": 10}
    trained = evaluate_policy(policy, "cartpole", 20, **evaluation)

    class RandomActor:
        def __init__(self) -> None:
            self.rng = np.random.default_rng(0)

        def act(self, observations: np.ndarray) -> np.ndarray:
            return self.rng.integers(2, size=len(observations))

    random = evaluate_policy(RandomActor(), "cartpole", 20, **evaluation)
    assert trained.average > 3 * random.average, (trained, random)

    # One target sync every target_update_interval env steps once learning has started.
    expected_syncs = (config.total_steps - config.learning_starts) // config.target_update_interval
    assert history[-1]["target_syncs"] == expected_syncs
    assert history[-1]["env_steps"] == config.total_steps
    assert history[-1]["epsilon"] == pytest.approx(config.end_epsilon)
    assert [row["env_steps"] for row in history] == sorted(row["env_steps"] for row in history)
    assert policy.metadata["algorithm"] == "dqn"
    assert policy.metadata["hyperparameters"]["total_steps"] == config.total_steps


def test_callback_can_stop_training_early() -> None:
    seen: list[float] = []

    def stop_after_first_row(row: dict[str, float], policy: object) -> bool:
        seen.append(row["env_steps"])
        return True

    _, history = train(_cartpole_config(total_steps=8_000), callback=stop_after_first_row)
    assert len(history) == 1 and seen == [history[0]["env_steps"]] and seen[0] < 8_000


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"total_steps": 0}, "total_steps must be positive"),
        ({"start_epsilon": 0.1, "end_epsilon": 0.5}, "epsilon must decay"),
        ({"exploration_fraction": 0.0}, "exploration_fraction"),
        ({"gamma": 1.5}, "gamma"),
        ({"device": "tpu"}, "device must be one of"),
    ],
)
def test_bad_configuration_is_rejected(overrides: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _cartpole_config(**overrides)


def test_continuous_actions_are_rejected() -> None:
    def make_envs(config: DQNConfig, num_envs: int) -> gym.vector.VectorEnv:
        return gym.make_vec(config.env_id, num_envs=num_envs, vectorization_mode="sync")

    config = _cartpole_config(env_id="MountainCarContinuous-v0", total_steps=16)
    with pytest.raises(ValueError, match="needs a Discrete action space"):
        train(config, make_envs=make_envs)


def test_gopher_frames_option_trains_a_cnn() -> None:
    config = gopher_config(
        env_kwargs={"obs_type": "frames"},
        num_envs=2,
        total_steps=48,
        buffer_size=48,
        learning_starts=32,
        batch_size=4,
        log_interval=48,
        device="cpu",
    )
    policy, history = train(config)
    assert policy.metadata["network"]["kind"] == "cnn"
    assert policy.observation_space.shape == (4, 84, 84)
    assert np.isfinite(history[-1]["loss"])
    frames = np.zeros((3, 4, 84, 84), dtype=np.uint8)
    assert policy.act(frames).shape == (3,)
