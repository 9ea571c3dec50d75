"""The machine judge: separates a clearly different source, cannot tell people from people, and
never scores a window of an episode it trained on."""

from __future__ import annotations

from functools import cache

import gymnasium as gym
import numpy as np
import pytest

from agents.demonstrations import Demonstrations, Episode, record, record_bot
from agents.judge import (
    LogisticJudge,
    judge_sources,
    make_windows,
    window_features,
)
from games import GAMES
from games.racer import dynamics as racer


@cache
def bot(name: str, episodes: int, seed: int) -> Demonstrations:
    return record_bot(GAMES["apple"], name, num_episodes=episodes, seed=seed)


@cache
def random_player(episodes: int, seed: int) -> Demonstrations:
    """A synthetic source: uniformly random Apple actions."""
    env = gym.make("humanlike/Apple-v0")
    rng = np.random.default_rng(seed)
    try:
        return record(
            env,
            "apple",
            "policy",
            lambda episode: lambda observation, info: int(rng.integers(9)),
            num_episodes=episodes,
            seed=seed,
            seed_every_episode=True,
            id_prefix=f"random-{seed}",
        )
    finally:
        env.close()


@cache
def report():  # type: ignore[no-untyped-def]
    human = bot("humanlike", 8, 0)
    # Each machine kind twice (other seeds): a judge learns machine play only from the other
    # sources, so the kind of the scored one must be among them (docs/judge.md, "Limits").
    sources = {
        "optimal": bot("optimal", 5, 100),
        "optimal-b": bot("optimal", 5, 400),
        "random": random_player(5, 200),
        "random-b": random_player(5, 500),
        "humanlike-bot": bot("humanlike", 5, 300),
    }
    return judge_sources(human, sources, folds=2, bootstrap=100, seed=0)


def test_windows_are_the_studys_length_and_consecutive() -> None:
    windows = make_windows(bot("humanlike", 2, 0), "human")
    # 900 steps of 30 s at 30 steps/s: two 15 s windows of 450 steps per episode.
    assert len(windows) == 4 and windows.starts.tolist() == [0, 450, 0, 450]
    assert len(set(windows.episodes)) == 2
    assert len(make_windows(bot("humanlike", 2, 0), "human", window_s=10.0)) == 6
    with pytest.raises(ValueError, match="no episode is as long"):
        make_windows(bot("humanlike", 2, 0), "human", window_s=31.0)


def test_the_judge_separates_a_clearly_different_source() -> None:
    judgements = report().judgements
    for name in ("optimal", "random"):
        judgement = judgements[name]
        assert judgement.rate <= 0.2, judgement
        assert judgement.pairwise <= 0.2 and judgement.mean_probability < 0.3
        assert judgement.interval[0] <= judgement.rate <= judgement.interval[1]
        assert judgement.human_rate >= 0.7


def test_the_judge_scores_people_against_people_near_chance() -> None:
    judgement = report().judgements["humanlike-bot"]
    assert 0.25 <= judgement.pairwise <= 0.75, judgement
    assert judgement.rate >= 0.6 and judgement.windows == 10 and judgement.episodes == 5


def test_no_scored_window_comes_from_an_episode_the_judge_trained_on() -> None:
    result = report()
    assert len(result.records) == 5 * 2
    for record_ in result.records:
        assert not record_.trained_on & record_.scored
        assert all(source != record_.scored_source for source, _ in record_.trained_on)
        assert any(source == record_.scored_source for source, _ in record_.scored)
    for name, judgement in result.judgements.items():
        assert name not in judgement.trained_against
        assert set(judgement.trained_against) == set(result.judgements) - {name}
    # Every human episode is held out by exactly one fold of each scored source.
    human_scored = [
        key
        for r in result.records
        if r.scored_source == "optimal"
        for key in r.scored
        if key[0] == "human"
    ]
    assert len(human_scored) == len(set(human_scored)) == 8


def test_the_judge_is_seeded() -> None:
    human = bot("humanlike", 4, 0)
    sources = {"optimal": bot("optimal", 3, 100), "random": random_player(3, 200)}
    first = judge_sources(human, sources, bootstrap=20, seed=3)
    assert first == judge_sources(human, sources, bootstrap=20, seed=3)


def test_the_judge_refuses_what_leave_one_source_out_cannot_do() -> None:
    human = bot("humanlike", 2, 0)
    with pytest.raises(ValueError, match="at least two sources"):
        judge_sources(human, {"optimal": bot("optimal", 2, 100)})
    with pytest.raises(ValueError, match="may be called"):
        judge_sources(human, {"human": human, "optimal": bot("optimal", 2, 100)})
    with pytest.raises(ValueError, match="folds need"):
        judge_sources(human, {"a": human, "b": human}, folds=3)


def test_the_logistic_judge_learns_a_separable_problem_and_imputes_missing_values() -> None:
    rng = np.random.default_rng(0)
    features = np.concatenate([rng.normal(1, 1, (50, 3)), rng.normal(-1, 1, (150, 3))])
    labels = np.concatenate([np.ones(50), np.zeros(150)])
    features[::7, 2] = np.nan
    judge = LogisticJudge().fit(features, labels)
    p = judge.probability(features)
    assert np.all(np.isfinite(p))
    assert ((p >= 0.5) == (labels == 1)).mean() > 0.85
    # Class-balanced: the minority class is not swamped.
    assert (p[:50] >= 0.5).mean() > 0.75
    with pytest.raises(ValueError, match="both classes"):
        LogisticJudge().fit(features, np.ones(200))


def test_racer_window_features_describe_steering_and_pedal() -> None:
    steps = 40
    observations = np.zeros((steps + 1, racer.OBSERVATION_SIZE), np.float32)
    observations[:, racer.OBS_OBSTACLE_SECTORS] = 1.0
    actions = np.tile(np.float32([0.25, 1.0]), (steps, 1))
    episode = Episode(
        id="r",
        game="racer",
        source="human",
        observations=observations,
        actions=actions,
        rewards=np.zeros(steps),
        terminations=np.zeros(steps, bool),
        truncations=np.zeros(steps, bool),
    )
    features = window_features(episode, 0, steps)
    # 6 statistics × (mean, std) + 2 action dims × (mean, std, mean |change|).
    assert features.shape == (18,)
    assert features[12:14].tolist() == [0.25, 1.0] and features[14:].tolist() == [0.0] * 4


@cache
def optimal_against_humanlike():  # type: ignore[no-untyped-def]
    """The `optimal` bot against `humanlike` stand-ins; a second optimal recording is what the
    judge of each learns machine play from (leave-one-source-out)."""
    human = bot("humanlike", 8, 0)
    sources = {"optimal": bot("optimal", 5, 100), "optimal-b": bot("optimal", 5, 400)}
    return judge_sources(human, sources, folds=2, bootstrap=200, seed=0)


@cache
def halves_of_one_source():  # type: ignore[no-untyped-def]
    """One recording of the `humanlike` bot (18 episodes) cut into the human side (the first 8)
    and two sources (5 each): to score one half, the judge learns the other as machine play."""
    recording = bot("humanlike", 18, 700)
    human = Demonstrations(recording.episodes[:8])
    sources = {
        "half a": Demonstrations(recording.episodes[8:13]),
        "half b": Demonstrations(recording.episodes[13:]),
    }
    return judge_sources(human, sources, folds=2, bootstrap=200, seed=0)


def test_the_judge_tells_the_optimal_bot_from_the_humanlike_one_held_out() -> None:
    for name, judgement in optimal_against_humanlike().judgements.items():
        # Held-out: the scored windows' episodes were never trained on (records, above).
        assert judgement.accuracy >= 0.9, (name, judgement)
        low, high = judgement.accuracy_interval
        assert 0.5 < low <= judgement.accuracy <= high, (name, judgement)


def test_the_judge_cannot_tell_two_halves_of_one_source_apart() -> None:
    separable = optimal_against_humanlike().judgements["optimal"]
    for name, judgement in halves_of_one_source().judgements.items():
        low, high = judgement.accuracy_interval
        # ≈ 0.5: chance lies inside the 95 % bootstrap interval over episodes, and that interval
        # is narrow enough to exclude the accuracy the judge reaches on a separable pair.
        assert low <= 0.5 <= high, (name, judgement)
        assert high < separable.accuracy_interval[0], (name, judgement, separable)
        assert 0.25 <= judgement.pairwise <= 0.75, (name, judgement)
