"""The one env factory and its stepper: NEXT_STEP autoreset, and resets are never transitions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from agents.envs import VectorStepper, make_vector_env
from games.apple import AppleVectorEnv
from games.racer import RacerVectorEnv


def _pendulum_envs(mode: AutoresetMode = AutoresetMode.NEXT_STEP) -> gym.vector.VectorEnv:
    return gym.make_vec(
        "Pendulum-v1",
        num_envs=2,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": mode},
        max_episode_steps=3,
    )


def test_stepper_reports_true_final_observations_and_masks_resets() -> None:
    reference = gym.make("Pendulum-v1", max_episode_steps=3)
    expected_obs, _ = reference.reset(seed=7)
    stepper = VectorStepper(_pendulum_envs(), np.float32)
    obs = stepper.reset(seed=7)
    assert obs.dtype == np.float32
    np.testing.assert_allclose(obs[0], expected_obs, rtol=1e-6)
    action = np.zeros((2, 1), dtype=np.float32)
    valid_rows = []
    for step_index in range(3):
        expected_next, _, _, truncated, _ = reference.step(action[0])
        step = stepper.step(action)
        np.testing.assert_allclose(step.obs[0], expected_next, rtol=1e-6)
        valid_rows.append(bool(step.valid[0]))
        assert bool(step.truncated[0]) == truncated == (step_index == 2)
        assert not step.terminated.any()
    step = stepper.step(action)  # the step after the time limit resets: no transition
    valid_rows.append(bool(step.valid[0]))
    assert valid_rows == [True, True, True, False]
    assert not step.truncated.any()


def test_stepper_keeps_the_envs_dtype_unless_asked() -> None:
    envs = make_vector_env("humanlike/Gopher-v0", 1)
    try:
        assert VectorStepper(envs).reset(seed=0).dtype == envs.single_observation_space.dtype
    finally:
        envs.close()


def test_other_autoreset_modes_are_refused() -> None:
    with pytest.raises(ValueError, match="NEXT_STEP autoreset, the env uses"):
        VectorStepper(_pendulum_envs(AutoresetMode.SAME_STEP))


def test_make_vector_env_uses_the_games_own_batched_env() -> None:
    assert isinstance(make_vector_env("humanlike/Apple-v0", 3).unwrapped, AppleVectorEnv)
    assert isinstance(make_vector_env("humanlike/Racer-v0", 2).unwrapped, RacerVectorEnv)
    assert isinstance(make_vector_env("Pendulum-v1", 2), gym.vector.SyncVectorEnv)
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        make_vector_env("Pendulum-v1", 0)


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
        VectorStepper(_pendulum_envs()).reset(seed=0, stagger=True)
