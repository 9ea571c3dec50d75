"""Continuous students that carry time (`agents.timing`, "Continuous students"): the racer's
GAIL student that sees its previous action. The context of flat demonstrations and of a vector
env, the discriminator's inputs, the policy file's round trip, and a smooth scripted
demonstrator that the timed student reproduces smoothly where the Markov one jitters."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from sqlalchemy import Engine

import agents.gail
from agents.demonstrations import Demonstrations, Episode, record_policy
from agents.envs import make_vector_env
from agents.gail import GAILConfig, demonstration_pairs, train
from agents.policy import load_policy, save_policy
from agents.timing import PreviousActionVectorEnv, previous_actions, with_previous_actions
from agents.trpo import TRPOConfig
from app.db import make_session_factory
from app.policies import load_stored_policy
from app.settings import get_settings
from tests.action_envs import ACTION_MATCHING_ID
from tests.jobs_support import jobs_run

pytestmark = pytest.mark.usefixtures("one_torch_thread")

NOISY_TARGET_ID = "tests/NoisyTarget-v0"
SMOOTHING = 0.9
"""The scripted driver's steering: a_t = 0.9 a_{t-1} + 0.1 · (what it sees)."""


class NoisyTargetEnv(gym.Env[np.ndarray, np.ndarray]):
    """A slowly moving target seen through heavy noise, 100 steps an episode: a driver who
    steers smoothly toward it filters what it sees over time, which its last steering holds."""

    observation_space = gym.spaces.Box(-3.0, 3.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    episode_steps = 100

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.steps = 0
        self.phase = float(self.np_random.uniform(0, 2 * np.pi))
        return self._observation(), {}

    def _observation(self) -> np.ndarray:
        target = 0.7 * np.sin(self.phase + 2 * np.pi * self.steps / self.episode_steps)
        seen = target + self.np_random.normal(0.0, 0.5)
        return np.array([np.clip(seen, -3, 3), 0.0], np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.steps += 1
        return self._observation(), 0.0, False, self.steps >= self.episode_steps, {}


if NOISY_TARGET_ID not in gym.registry:
    gym.register(NOISY_TARGET_ID, entry_point=NoisyTargetEnv)


def smooth_driver_demos(episodes: int, seed: int) -> Demonstrations:
    env = NoisyTargetEnv()
    recorded = []
    for index in range(episodes):
        observation, _ = env.reset(seed=seed + index)
        observations, actions, steering = [observation], [], 0.0
        for _ in range(env.episode_steps):
            steering = SMOOTHING * steering + (1 - SMOOTHING) * float(observation[0])
            actions.append([np.clip(steering, -1, 1)])
            observation, *_ = env.step(np.asarray(actions[-1], np.float32))
            observations.append(observation)
        truncations = np.zeros(env.episode_steps, bool)
        truncations[-1] = True
        recorded.append(
            Episode(
                id=f"smooth-{seed + index}",
                game=NOISY_TARGET_ID,
                source="bot",
                observations=np.stack(observations),
                actions=np.asarray(actions, np.float32),
                rewards=np.zeros(env.episode_steps),
                terminations=np.zeros(env.episode_steps, bool),
                truncations=truncations,
                seed=seed + index,
            )
        )
    return Demonstrations(tuple(recorded))


def steering_change(demos: Demonstrations) -> float:
    """The mean |a_t − a_{t−1}| within episodes."""
    return float(np.mean([np.abs(np.diff(e.actions[:, 0])).mean() for e in demos]))


def config(timing: str, total_steps: int = 800, env_id: str = NOISY_TARGET_ID) -> GAILConfig:
    return GAILConfig(
        timing=timing,
        bc_warm_start_steps=1_500,
        trpo=TRPOConfig(
            env_id=env_id,
            num_envs=4,
            steps_per_iteration=400,
            total_steps=total_steps,
            hidden_sizes=(32,),
            seed=0,
            device="cpu",
        ),
    )


def test_the_previous_action_of_flat_demonstrations_is_zero_at_each_episodes_start() -> None:
    actions = np.array([[0.1], [0.2], [0.3], [0.4], [0.5]], np.float32)
    previous = previous_actions(actions, np.array([0, 0, 0, 1, 1]))
    assert previous[:, 0].tolist() == pytest.approx([0.0, 0.1, 0.2, 0.0, 0.4])
    inputs = with_previous_actions(np.ones((5, 2)), previous)
    assert inputs.shape == (5, 3) and inputs.dtype == np.float32
    assert inputs[:, 2].tolist() == pytest.approx(previous[:, 0].tolist())


def test_a_wrapped_env_shows_the_action_just_taken_and_zeros_after_a_reset() -> None:
    envs = PreviousActionVectorEnv(make_vector_env(ACTION_MATCHING_ID, 2))
    assert envs.single_observation_space.shape == (3,)
    obs, _ = envs.reset(seed=0)
    assert (obs[:, 2] == 0).all()
    ends = 0
    for step in range(51):
        actions = np.array([[0.5], [-0.25]], np.float32) * (1 if step % 2 else -1)
        obs, _, _, truncated, _ = envs.step(actions)
        if step < 50:
            assert obs[:, 2].tolist() == pytest.approx(actions[:, 0].tolist())
        ends += int(truncated.sum())
    # Step 50 resets both cars (NEXT_STEP): their new episodes have no previous action.
    assert ends == 2 and (obs[:, 2] == 0).all()
    envs.close()


def test_the_discriminator_reads_the_previous_action_of_student_and_demonstrator(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    demos = smooth_driver_demos(4, seed=0)
    pairs = demonstration_pairs(demos, NoisyTargetEnv.action_space, "previous_action")
    flat = demos.transitions()
    assert pairs.obs.shape[1] == 3
    expected = previous_actions(flat.actions, flat.episode_index)[:, 0]
    assert pairs.obs[: len(expected), 2].numpy() == pytest.approx(expected, abs=1e-6)
    assert demonstration_pairs(demos, NoisyTargetEnv.action_space).obs.shape[1] == 2

    seen: list[Any] = []
    update = agents.gail.update_discriminator

    def spy(discriminator: Any, optimizer: Any, policy: Any, *rest: Any) -> float:
        seen.append((discriminator, policy))
        return update(discriminator, optimizer, policy, *rest)

    monkeypatch.setattr(agents.gail, "update_discriminator", spy)
    result = train(config("previous_action", total_steps=400), demos)
    discriminator, policy_pairs = seen[0]
    assert discriminator.obs_dim == 3
    # The student's pairs carry the action it took at the step before, clipped to the unit box.
    assert policy_pairs.obs.shape[1] == 3
    assert np.abs(policy_pairs.obs[:, 2].numpy()).max() <= 1.0
    assert np.abs(policy_pairs.obs[1:, 2].numpy()).max() > 0

    # The policy file round-trips and acts with its context.
    path = save_policy(result.policy, tmp_path / "timed.pt")
    policy = load_policy(path)
    assert policy.timing == {"design": "previous_action"}
    assert policy.metadata["observation_space"]["shape"] == [2]
    batch = np.array([[0.3, 0.0], [-0.6, 0.0]], np.float32)
    network = policy.network

    def by_hand(previous: np.ndarray) -> np.ndarray:
        inputs = torch.as_tensor(with_previous_actions(batch, previous))
        with torch.no_grad():
            return network(inputs).clamp(-1, 1).numpy()

    first = policy.act(batch)
    assert first == pytest.approx(by_hand(np.zeros((2, 1), np.float32)))
    second = policy.act(batch)
    assert second == pytest.approx(by_hand(first))
    policy.start_episodes(np.array([True, False]))
    third = policy.act(batch)
    assert third[0] == pytest.approx(first[0]) and third[1] == pytest.approx(by_hand(second)[1])
    policy.reset()
    assert policy.act(batch) == pytest.approx(first)
    with pytest.raises(ValueError, match="timed student"):
        policy.outputs(batch)


def test_a_smooth_driver_is_reproduced_smoothly_by_the_timed_student_not_the_markov_one() -> None:
    """The scripted driver filters a noisy view of its target: its steering moves 0.04 a step.
    The Markov student can only map each noisy view to a steering, so it steers with the noise;
    the timed student, which sees its last steering, keeps the driver's smoothness."""
    demos = smooth_driver_demos(40, seed=0)
    demonstrator = steering_change(demos)
    changes = {}
    for timing in ("markov", "previous_action"):
        policy = train(config(timing), demos).policy
        rollouts = record_policy(policy, NOISY_TARGET_ID, 10, seed=1_000)
        changes[timing] = steering_change(rollouts)
    assert 0.5 * demonstrator < changes["previous_action"] < 2 * demonstrator, changes
    assert changes["markov"] > 3 * demonstrator, (demonstrator, changes)


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_train_gail_trains_the_timed_racer_student_that_evaluate_then_plays(
    configured: Engine, capsys: pytest.CaptureFixture[str]
) -> None:
    status, recorded = jobs_run(capsys, "record_demos", game="racer", bot="humanlike", episodes=1)
    assert status == 0, recorded
    tiny = {"total_steps": 256, "num_envs": 2, "steps_per_iteration": 128, "bc_steps": 4}
    status, student = jobs_run(
        capsys, "train_gail", demos__source="bot", eval_every=0, timing_episodes=1,
        timing="previous_action", **tiny,
    )  # fmt: skip
    assert status == 0, student
    assert student["timing"] == "previous_action"
    with make_session_factory(configured)() as session:
        policy = load_stored_policy(session, get_settings(), student["policy"])
    assert policy.timing == {"design": "previous_action"}
    assert policy.metadata["hyperparameters"]["timing"] == "previous_action"
    status, scored = jobs_run(
        capsys, "evaluate", game="racer", policy=student["policy"], episodes=1
    )
    assert status == 0 and scored["episodes"] == 1, scored
    status, refused = jobs_run(capsys, "train_gail", demos__source="bot", timing="hold", **tiny)
    assert status == 2 and "timing" in str(refused)
    get_settings.cache_clear()
