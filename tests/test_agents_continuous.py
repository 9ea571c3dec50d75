"""The batched-env plumbing shared by DDPG, TRPO and GAIL: resets are never transitions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from agents.continuous import VectorStepper, action_to_unit, make_vector_env, unit_to_action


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
