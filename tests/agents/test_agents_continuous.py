"""What DDPG, TRPO and GAIL share: unit-box actions, flat Box envs, staggered cars."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents import ddpg, gail
from agents.continuous import action_to_unit, make_box_vector_env, unit_to_action
from agents.ddpg import DDPGConfig
from agents.demonstrations import Demonstrations, Episode
from agents.gail import GAILConfig
from agents.trpo import TRPOConfig
from agents.trpo import train as trpo_train


def test_unit_box_round_trip_and_clipping() -> None:
    low, high = np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32)
    space = gym.spaces.Box(low=low, high=high, dtype=np.float32)
    unit = np.array([[-1.0, 1.0], [0.5, 0.0], [3.0, -9.0]], dtype=np.float32)
    actions = unit_to_action(unit, space)
    np.testing.assert_allclose(actions, [[-2.0, 1.0], [1.0, 0.5], [2.0, 0.0]])
    np.testing.assert_allclose(action_to_unit(actions, space), np.clip(unit, -1, 1))


def test_box_vector_env_rejects_other_spaces() -> None:
    with pytest.raises(ValueError, match="action space must be a flat Box"):
        make_box_vector_env("CartPole-v1", 2)


def _train_racer_briefly(trainer: str, stagger: bool) -> list[float]:
    """The episode returns of 1,000 steps of 2 cars with each trainer (no learning needed)."""
    trpo = TRPOConfig(
        num_envs=2,
        steps_per_iteration=2_000,
        total_steps=2_000,
        hidden_sizes=(8,),
        stagger_episodes=stagger,
        device="cpu",
    )
    if trainer == "ddpg":
        config = DDPGConfig(
            num_envs=2,
            total_steps=2_000,
            learning_starts=2_000,
            hidden_sizes=(8,),
            stagger_episodes=stagger,
            device="cpu",
        )
        return ddpg.train(config).metrics["episode_returns"]
    if trainer == "trpo":
        return trpo_train(trpo).metrics["episode_returns"]
    envs = make_box_vector_env("humanlike/Racer-v0", 1)
    obs_dim = envs.single_observation_space.shape[0]
    envs.close()
    episode = Episode(
        id="racer-still",
        game="racer",
        source="bot",
        observations=np.zeros((65, obs_dim), np.float32),
        actions=np.zeros((64, 2), np.float32),
        rewards=np.zeros(64),
        terminations=np.zeros(64, bool),
        truncations=np.zeros(64, bool),
    )
    result = gail.train(GAILConfig(alpha=0.0, trpo=trpo), Demonstrations((episode,)))
    return result.metrics["episode_returns"]


@pytest.mark.parametrize("trainer", ["ddpg", "trpo", "gail"])
def test_trainers_stagger_the_racers_cars_when_asked(trainer: str) -> None:
    # The racer's episodes all last 1,800 steps: in lockstep neither car has finished one after
    # 1,000 steps; staggered, the second car's first episode ends after 900.
    assert _train_racer_briefly(trainer, stagger=False) == []
    assert len(_train_racer_briefly(trainer, stagger=True)) == 1
