"""The batched-env plumbing shared by DDPG, TRPO and GAIL: resets are never transitions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from agents import ddpg, gail
from agents.continuous import VectorStepper, action_to_unit, make_vector_env, unit_to_action
from agents.ddpg import DDPGConfig
from agents.gail import Demonstrations, GAILConfig
from agents.trpo import TRPOConfig
from agents.trpo import train as trpo_train


def _pendulum_envs(mode: AutoresetMode) -> gym.vector.VectorEnv:
    return gym.make_vec(
        "Pendulum-v1",
        num_envs=2,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": mode},
        max_episode_steps=3,
    )


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_stepper_reports_true_final_observations_and_masks_resets(mode: AutoresetMode) -> None:
    reference = gym.make("Pendulum-v1", max_episode_steps=3)
    expected_obs, _ = reference.reset(seed=7)
    stepper = VectorStepper(_pendulum_envs(mode))
    obs = stepper.reset(seed=7)
    np.testing.assert_allclose(obs[0], expected_obs, rtol=1e-6)
    action = np.zeros((2, 1), dtype=np.float32)
    valid_rows = []
    for step_index in range(3):
        expected_next, _, _, truncated, _ = reference.step(action[0])
        step = stepper.step(action)
        np.testing.assert_allclose(step.next_obs[0], expected_next, rtol=1e-6)
        valid_rows.append(bool(step.valid[0]))
        assert bool(step.truncated[0]) == truncated == (step_index == 2)
        assert not step.terminated.any()
    step = stepper.step(action)  # the step after the time limit
    valid_rows.append(bool(step.valid[0]))
    assert valid_rows == [True, True, True, mode == AutoresetMode.SAME_STEP]
    assert not step.truncated.any()


def test_unit_box_round_trip_and_clipping() -> None:
    low, high = np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32)
    space = gym.spaces.Box(low=low, high=high, dtype=np.float32)
    unit = np.array([[-1.0, 1.0], [0.5, 0.0], [3.0, -9.0]], dtype=np.float32)
    actions = unit_to_action(unit, space)
    np.testing.assert_allclose(actions, [[-2.0, 1.0], [1.0, 0.5], [2.0, 0.0]])
    np.testing.assert_allclose(action_to_unit(actions, space), np.clip(unit, -1, 1))


def test_make_vector_env_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="num_envs"):
        make_vector_env("Pendulum-v1", 0)
    with pytest.raises(ValueError, match="action space must be a flat Box"):
        make_vector_env("CartPole-v1", 2)


def test_stepper_staggers_only_envs_that_can() -> None:
    stepper = VectorStepper(make_vector_env("humanlike/Racer-v0", 2))
    stepper.reset(seed=0, stagger=True)
    steps_to_truncation = []
    for step in range(1, 2_000):
        truncated = stepper.step(np.zeros((2, 2), np.float32)).truncated
        steps_to_truncation += [step] * int(truncated.sum())
        if len(steps_to_truncation) == 2:
            break
    assert steps_to_truncation == [900, 1_800]
    with pytest.raises(ValueError, match="Pendulum-v1 cannot stagger its episodes"):
        VectorStepper(_pendulum_envs(AutoresetMode.NEXT_STEP)).reset(seed=0, stagger=True)


def _train_racer_briefly(trainer: str, stagger: bool) -> list[float]:
    """The episode returns of 1,000 steps of 2 cars with each trainer (no learning needed)."""
    trpo = TRPOConfig(
        num_envs=2, steps_per_iteration=2_000, total_steps=2_000, hidden_sizes=(8,),
        stagger_episodes=stagger, device="cpu",
    )  # fmt: skip
    if trainer == "ddpg":
        config = DDPGConfig(
            num_envs=2, total_steps=2_000, learning_starts=2_000, hidden_sizes=(8,),
            stagger_episodes=stagger, device="cpu",
        )  # fmt: skip
        return ddpg.train(config)[1]["episode_returns"]
    if trainer == "trpo":
        return trpo_train(trpo)[1]["episode_returns"]
    obs_dim = make_vector_env("humanlike/Racer-v0", 1).single_observation_space.shape[0]
    human = Demonstrations(
        observations=np.zeros((64, obs_dim), np.float32),
        actions=np.zeros((64, 2), np.float32),
        terminated=np.zeros(64, bool),
    )
    return gail.train(GAILConfig(alpha=0.0, trpo=trpo), human=human)[1]["episode_returns"]


@pytest.mark.parametrize("trainer", ["ddpg", "trpo", "gail"])
def test_trainers_stagger_the_racers_cars_when_asked(trainer: str) -> None:
    # The racer's episodes all last 1,800 steps: in lockstep neither car has finished one after
    # 1,000 steps; staggered, the second car's first episode ends after 900.
    assert _train_racer_briefly(trainer, stagger=False) == []
    assert len(_train_racer_briefly(trainer, stagger=True)) == 1
