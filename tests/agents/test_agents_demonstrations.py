"""The one demonstrations type: Minari's layout, its checks, and the bot and policy recorders."""

from __future__ import annotations

import numpy as np
import pytest

from agents.demonstrations import Demonstrations, Episode, concatenate, record_bot, record_policy
from games import GAMES
from tests.action_envs import ACTION_ECHO_ID, untrained_gaussian_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _episode(
    steps: int, *, episode_id: str = "e", game: str = "apple", terminated: bool = True
) -> Episode:
    terminations = np.zeros(steps, bool)
    truncations = np.zeros(steps, bool)
    (terminations if terminated else truncations)[-1] = True
    return Episode(
        id=episode_id,
        game=game,
        source="human",
        observations=np.arange((steps + 1) * 2, dtype=np.float32).reshape(steps + 1, 2),
        actions=np.arange(steps),
        rewards=np.ones(steps),
        terminations=terminations,
        truncations=truncations,
        score=float(steps),
    )


def test_an_episode_has_one_observation_more_than_steps_and_names_what_is_wrong() -> None:
    good = _episode(3)
    assert len(good) == 3 and good.complete
    with pytest.raises(ValueError, match="3 steps need 4 observations, got 3"):
        Episode(**{**good.__dict__, "observations": good.observations[:3]})
    with pytest.raises(ValueError, match="rewards has shape"):
        Episode(**{**good.__dict__, "rewards": np.ones(2)})
    with pytest.raises(ValueError, match="source 'robot'"):
        Episode(**{**good.__dict__, "source": "robot"})
    with pytest.raises(ValueError, match="extra 'input_ids' has 2 entries"):
        Episode(**{**good.__dict__, "extras": {"input_ids": np.zeros(2)}})
    with pytest.raises(ValueError, match="at least one step"):
        Episode(**{**good.__dict__, "actions": np.zeros(0), "observations": good.observations[:1]})


def test_transitions_pair_each_action_with_what_was_seen_before_and_after() -> None:
    demos = Demonstrations((_episode(2, episode_id="a"), _episode(3, episode_id="b")))
    transitions = demos.transitions()
    assert demos.num_steps == 5 and demos.episode_ids == ["a", "b"]
    np.testing.assert_array_equal(transitions.observations[:2], demos[0].observations[:2])
    np.testing.assert_array_equal(transitions.next_observations[:2], demos[0].observations[1:])
    np.testing.assert_array_equal(transitions.observations[2:], demos[1].observations[:3])
    np.testing.assert_array_equal(transitions.actions, [0, 1, 0, 1, 2])
    np.testing.assert_array_equal(transitions.terminated, [False, True, False, False, True])
    np.testing.assert_array_equal(transitions.episode_index, [0, 0, 1, 1, 1])


def test_demonstrations_hold_one_game_and_score_only_whole_episodes() -> None:
    with pytest.raises(ValueError, match="hold one game"):
        Demonstrations((_episode(2), _episode(2, game="racer")))
    with pytest.raises(ValueError, match="no episode"):
        Demonstrations(())
    cut_short = _episode(4, episode_id="cut")
    cut_short = Episode(**{**cut_short.__dict__, "terminations": np.zeros(4, bool)})
    demos = concatenate([Demonstrations((_episode(2),)), Demonstrations((cut_short,))])
    assert len(demos) == 2 and demos.scores() == [2.0]


def test_bot_recordings_play_through_the_key_map_and_keep_the_score() -> None:
    apple = GAMES["apple"]
    demos = record_bot(apple, "humanlike", num_episodes=2, seed=3)
    assert [episode.source for episode in demos] == ["bot", "bot"]
    assert demos.episode_ids == ["apple-humanlike-seed3-episode0", "apple-humanlike-seed3-episode1"]
    for episode in demos:
        assert episode.complete and episode.metadata == {"bot": "humanlike"}
        assert episode.score == apple.score(episode.rewards, episode.infos)
    # The same seed is the same play; the first episode is reset with it.
    again = record_bot(apple, "humanlike", num_episodes=1, seed=3)
    np.testing.assert_array_equal(again[0].actions, demos[0].actions)
    assert again[0].seed == 3
    # A step budget cuts the last episode short, and it carries no score.
    budget = record_bot(apple, "humanlike", num_steps=len(demos[0]) + 10, seed=3)
    assert [len(episode) for episode in budget] == [len(demos[0]), 10]
    assert budget[1].score is None and not budget[1].complete
    with pytest.raises(ValueError, match="exactly one of num_steps and num_episodes"):
        record_bot(apple, "humanlike", num_steps=10, num_episodes=1)
    with pytest.raises(ValueError, match="has no bot 'nobody'"):
        record_bot(apple, "nobody", num_episodes=1)


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_policy_recordings_record_the_noisy_actions_they_execute(noise: float) -> None:
    teacher = untrained_gaussian_policy(ACTION_ECHO_ID)
    demos = record_policy(teacher, ACTION_ECHO_ID, 4, action_noise=noise, policy_id=7)
    assert len(demos) == 4 and all(len(episode) == 50 for episode in demos)
    assert [episode.seed for episode in demos] == [0, 1, 2, 3]
    assert demos[0].metadata["policy"] == 7 and demos[0].source == "policy"
    for episode in demos:
        # Each observation echoes the action executed before it: the recorded one.
        np.testing.assert_allclose(episode.observations[1:, 0], episode.actions[:, 0], atol=1e-6)
    transitions = demos.transitions()
    residuals = transitions.actions[:, 0] - teacher.act(transitions.observations)[:, 0]
    if noise == 0.0:
        np.testing.assert_allclose(residuals, 0.0, atol=1e-6)
    else:
        assert residuals.std() == pytest.approx(noise, rel=0.15)
        assert abs(residuals.mean()) < 0.1
        assert np.all(np.abs(transitions.actions) <= 1.0)
    again = record_policy(teacher, ACTION_ECHO_ID, 4, action_noise=noise)
    np.testing.assert_array_equal(again.transitions().actions, transitions.actions)


def test_policy_recordings_refuse_negative_noise_and_no_episodes() -> None:
    teacher = untrained_gaussian_policy(ACTION_ECHO_ID)
    with pytest.raises(ValueError, match="action_noise"):
        record_policy(teacher, ACTION_ECHO_ID, 1, action_noise=-0.1)
    with pytest.raises(ValueError, match="num_episodes"):
        record_policy(teacher, ACTION_ECHO_ID, 0)
