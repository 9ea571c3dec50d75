"""Score tables (agents.evaluate) of live policies and of recorded bot demonstrations."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents.demonstrations import record_bot
from agents.evaluate import (
    evaluate_policy,
    run_episodes,
    summarize_demonstrations,
    summarize_scores,
)
from games import GAMES, apple


def _episode_length(rewards: list[float], infos: list[dict]) -> float:
    return float(len(rewards))


class ConstantActor:
    def __init__(self, action: int) -> None:
        self.action = action

    def act(self, observations: np.ndarray) -> np.ndarray:
        return np.full(len(observations), self.action)


class ObservationOptimalApple:
    """The Apple `optimal` bot's rule, read from the vector observation instead of the info."""

    def act(self, observations: np.ndarray) -> np.ndarray:
        offsets = observations[:, 6:8] * np.array([apple.WIDTH, apple.HEIGHT])
        direction = np.where(np.abs(offsets) > apple.SPEED / 2, np.sign(offsets), 0).astype(int)
        return (direction[:, 1] + 1) * 3 + direction[:, 0] + 1


def test_summary_columns() -> None:
    summary = summarize_scores([3.0, 1.0, 2.0, 6.0])
    assert (summary.episodes, summary.max, summary.min) == (4, 6.0, 1.0)
    assert summary.average == pytest.approx(3.0)
    assert summary.std == pytest.approx(np.sqrt((0 + 4 + 1 + 9) / 4))
    assert set(summary.as_row()) == {"episodes", "max", "min", "average", "std"}
    with pytest.raises(ValueError, match="no episodes"):
        summarize_scores([])


def test_batched_episodes_match_single_env_rollouts() -> None:
    """Game i of the batch plays seed + i; each whole episode is scored once."""
    actor = ObservationOptimalApple()
    env_id, score = "humanlike/Apple-v0", GAMES["apple"].score
    scores = run_episodes(actor, env_id, num_episodes=3, score=score, num_envs=3, seed=7)
    expected = []
    for game in range(3):
        env = gym.make(env_id)
        observation, _ = env.reset(seed=7 + game)
        rewards, done = [], False
        while not done:
            observation, reward, terminated, truncated, _ = env.step(
                actor.act(observation[None])[0]
            )
            rewards.append(reward)
            done = terminated or truncated
        expected.append(score(rewards, []))
    assert sorted(scores) == sorted(expected)


def test_reset_steps_are_not_counted() -> None:
    lengths = run_episodes(
        ConstantActor(4), "humanlike/Apple-v0", num_episodes=4, score=_episode_length, num_envs=2
    )
    assert lengths == [900.0] * 4


def test_episode_count_is_exact_when_not_a_multiple_of_envs() -> None:
    scores = run_episodes(
        ConstantActor(0), "CartPole-v1", num_episodes=7, score=_episode_length, num_envs=3
    )
    assert len(scores) == 7


def test_apple_evaluation_equals_the_recorded_bot_episodes() -> None:
    """Scoring a policy live and scoring recorded episodes agree: the observation version of the
    optimal bot, evaluated on seed 0's first episodes, scores what the recorded bot scored."""
    live = evaluate_policy(ObservationOptimalApple(), "apple", num_episodes=3, num_envs=1)
    demos = record_bot(GAMES["apple"], "optimal", num_episodes=3, seed=0)
    recorded = summarize_demonstrations(demos)
    assert live == recorded
    assert recorded.average > 20  # the optimal bot collects many apples in 30 s


def test_bot_demos_are_cut_at_the_step_budget_and_only_whole_episodes_are_scored() -> None:
    demos = record_bot(GAMES["apple"], "humanlike", num_steps=2_000, seed=3)
    frames = demos.transitions()
    assert frames.observations.shape == (2_000, 8) and frames.actions.shape == (2_000,)
    assert len(demos.episode_ids) == 3 and [e.complete for e in demos] == [True, True, False]
    assert np.bincount(frames.episode_index).tolist() == [900, 900, 200]
    assert set(np.unique(frames.actions)) <= set(range(9)) and len(np.unique(frames.actions)) > 3
    assert summarize_demonstrations(demos).episodes == 2


def test_the_racer_is_scored_on_its_own_float64_distances() -> None:
    spec = GAMES["racer"]

    class Straight:
        def act(self, observations: np.ndarray) -> np.ndarray:
            return np.tile(np.array([0.0, 1.0], dtype=np.float32), (len(observations), 1))

    (live,) = run_episodes(Straight(), spec.env_id, 1, spec.score, spec.info_keys, num_envs=1)
    env = gym.make(spec.env_id)
    env.reset(seed=0)
    rewards, infos, done = [], [], False
    while not done:
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
        rewards.append(float(reward))
        infos.append({key: info[key] for key in spec.info_keys})
        done = terminated or truncated
    assert live == spec.score(rewards, infos)


def test_bad_requests_are_rejected() -> None:
    with pytest.raises(ValueError, match="unknown game 'chess'"):
        evaluate_policy(ConstantActor(0), "chess", 1)
    with pytest.raises(ValueError, match="has no bot 'perfect'"):
        record_bot(GAMES["apple"], "perfect", num_steps=10)
    with pytest.raises(ValueError, match="exactly one of"):
        record_bot(GAMES["apple"], "optimal", num_steps=10, num_episodes=1)
