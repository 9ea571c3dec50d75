"""The machine judge: separates a clearly different source, cannot tell people from people, and
never scores a window of an episode it trained on."""

from __future__ import annotations

from functools import cache

import gymnasium as gym
import numpy as np
import pytest

from agents.behaviour import behaviour
from agents.demonstrations import Demonstrations, Episode, record, record_bot
from agents.judge import (
    SYNTHETIC,
    SYNTHETIC_NO_DELAY,
    SYNTHETIC_RESAMPLED,
    SYNTHETIC_SHUFFLED,
    LogisticJudge,
    judge_sources,
    make_windows,
    synthetic_machines,
    window_features,
)
from games import GAMES
from games.apple import HumanlikeBot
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
        # The synthetic machines share the people's paths, so the judges lean on timing more
        # and on paths less: the optimal bot's mean probability rose from 0.24 to 0.31 with them.
        assert judgement.pairwise <= 0.2 and judgement.mean_probability < 0.35
        assert judgement.interval[0] <= judgement.rate <= judgement.interval[1]
        assert judgement.human_rate >= 0.7


def test_the_judge_scores_people_against_people_near_chance() -> None:
    judgement = report().judgements["humanlike-bot"]
    assert 0.25 <= judgement.pairwise <= 0.75, judgement
    assert judgement.rate >= 0.6 and judgement.windows == 10 and judgement.episodes == 5


def test_no_scored_window_comes_from_an_episode_the_judge_trained_on() -> None:
    result = report()
    assert len(result.records) == (5 + len(SYNTHETIC)) * 2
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
        judge_sources(human, {"optimal": bot("optimal", 2, 100)}, synthetic=False)
    with pytest.raises(ValueError, match="at least two sources"):
        judge_sources(human, {})
    with pytest.raises(ValueError, match="may be called"):
        judge_sources(human, {SYNTHETIC_RESAMPLED: human, "optimal": bot("optimal", 2, 100)})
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
    # 9 statistics × (mean, std) + 2 action dims × (mean, std, mean |change|).
    assert features.shape == (24,)
    assert features[18:20].tolist() == [0.25, 1.0] and features[20:].tolist() == [0.0] * 4


@cache
def optimal_against_humanlike():  # type: ignore[no-untyped-def]
    """The `optimal` bot against `humanlike` stand-ins; a second optimal recording is what the
    judge of each learns machine play from (leave-one-source-out)."""
    human = bot("humanlike", 8, 0)
    sources = {"optimal": bot("optimal", 5, 100), "optimal-b": bot("optimal", 5, 400)}
    return judge_sources(human, sources, folds=2, bootstrap=200, seed=0, synthetic=False)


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
    return judge_sources(human, sources, folds=2, bootstrap=200, seed=0, synthetic=False)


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


@cache
def jittery_player(episodes: int, seed: int) -> Demonstrations:
    """The `humanlike` bot's aim with a Markov student's habit: at each step, with probability
    one half, a move one eighth of a turn off the one it holds (its action changes about ten
    times as often as the bot's, its paths and mix stay near the bot's)."""
    env = gym.make("humanlike/Apple-v0")
    spec, rng = GAMES["apple"], np.random.default_rng(seed)
    neighbours = {0: (1, 3), 1: (0, 2), 2: (1, 5), 3: (0, 6), 5: (2, 8), 6: (3, 7), 7: (6, 8)}
    neighbours[8], neighbours[4] = (5, 7), (4, 4)

    def choose(episode: int):  # type: ignore[no-untyped-def]
        player, key_map = HumanlikeBot(), spec.make_key_map()
        player.reset(seed=seed + episode)

        def act(observation, info):  # type: ignore[no-untyped-def]
            action = key_map(player.held_keys(observation, info))
            return int(rng.choice(neighbours[action])) if rng.random() < 0.5 else action

        return act

    try:
        return record(env, "apple", "policy", choose, num_episodes=episodes, seed=seed,
                      seed_every_episode=True, id_prefix=f"jittery-{seed}")  # fmt: skip
    finally:
        env.close()


def test_a_jittering_source_is_judged_machine_even_when_the_pool_has_no_jittering_machine() -> None:
    human = bot("humanlike", 8, 0)
    sources = {"optimal": bot("optimal", 5, 100), "jittery": jittery_player(5, 800)}
    changes = behaviour(sources["jittery"])["action_changes_per_s"].mean
    assert changes > 3 * behaviour(human)["action_changes_per_s"].mean
    # Judged against the optimal bot alone, the jittering player looks more human than not.
    blind = judge_sources(human, sources, folds=2, bootstrap=50, seed=0, synthetic=False)
    assert blind.judgements["jittery"].rate >= 0.5, blind.judgements["jittery"]
    # With the synthetic machines made of the people's own episodes, it is seen for what it is,
    # while held-out people stay human and each synthetic machine is judged machine.
    seeing = judge_sources(human, sources, folds=2, bootstrap=50, seed=0)
    assert seeing.judgements["jittery"].rate <= 0.2, seeing.judgements["jittery"]
    assert seeing.judgements["jittery"].human_rate >= 0.7
    for name in SYNTHETIC:
        assert name in seeing.judgements["jittery"].trained_against
    # Scored themselves (made of the held-out people): the resampled machine is judged machine,
    # the one without delay mostly; shuffled holds are the hardest to see (docs/judge.md).
    assert seeing.judgements[SYNTHETIC_RESAMPLED].rate <= 0.3, seeing.judgements
    assert seeing.judgements[SYNTHETIC_NO_DELAY].rate < 0.5, seeing.judgements


def test_synthetic_machines_keep_the_peoples_actions_and_break_their_timing() -> None:
    people = bot("humanlike", 4, 0)
    made = synthetic_machines(people, seed=0)
    assert set(made) == set(SYNTHETIC)
    human_stats = behaviour(people)
    for demos in made.values():
        assert [len(e) for e in demos] == [len(e) for e in people]
        for original, copy in zip(people, demos, strict=True):
            assert np.array_equal(copy.observations, original.observations)
            assert copy.id != original.id
    # Holds shuffled: the same actions in the same holds, in another order (two holds of one
    # action that come together read as one).
    for original, copy in zip(people, made[SYNTHETIC_SHUFFLED], strict=True):
        assert sorted(copy.actions.tolist()) == sorted(original.actions.tolist())
        assert not np.array_equal(copy.actions, original.actions)
    shuffled_holds = behaviour(made[SYNTHETIC_SHUFFLED])["hold_s"]
    assert len(shuffled_holds.values) >= 0.75 * len(human_stats["hold_s"].values)
    assert shuffled_holds.quantiles[0.5] == pytest.approx(
        human_stats["hold_s"].quantiles[0.5], abs=1 / 30
    )
    # Resampled: the people's action mix, changing many times as often.
    resampled = behaviour(made[SYNTHETIC_RESAMPLED])
    assert resampled["action_changes_per_s"].mean > 2 * human_stats["action_changes_per_s"].mean
    assert abs(resampled["idle_share"].mean - human_stats["idle_share"].mean) < 0.05
    # No reaction delay: the actions come the people's median reaction (0.27 s) earlier.
    early = behaviour(made[SYNTHETIC_NO_DELAY])["reaction_s"].quantiles[0.5]
    assert early < 0.5 * human_stats["reaction_s"].quantiles[0.5]
    delay = round(human_stats["reaction_s"].quantiles[0.5] * 30)
    first = people[0].actions
    assert np.array_equal(made[SYNTHETIC_NO_DELAY][0].actions[:-delay], first[delay:])
