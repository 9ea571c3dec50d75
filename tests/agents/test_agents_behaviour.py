"""Behaviour statistics on hand-made episodes with known answers, and their distances."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy.stats import wasserstein_distance

from agents.behaviour import (
    behaviour,
    behaviour_distances,
    episode_statistics,
    jensen_shannon,
    steps_per_second,
    timing_histograms,
)
from agents.demonstrations import Demonstrations, Episode, record, record_bot
from games import GAMES, gopher
from games.racer import dynamics as racer


def episode(
    game: str,
    observations: np.ndarray,
    actions: np.ndarray,
    *,
    rewards: np.ndarray | None = None,
    source: str = "human",
    episode_id: str = "e",
) -> Episode:
    steps = len(actions)
    truncations = np.zeros(steps, bool)
    truncations[-1] = True
    return Episode(
        id=episode_id,
        game=game,
        source=source,
        observations=observations,
        actions=actions,
        rewards=np.zeros(steps) if rewards is None else rewards,
        terminations=np.zeros(steps, bool),
        truncations=truncations,
    )


def apple_observations(avatar: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Observations of avatar and apple positions in pixels, one row per observation."""
    observations = np.zeros((len(avatar), 8), np.float32)
    observations[:, 0:2] = avatar / 256
    observations[:, 2:4] = target / 256
    observations[:, 6:8] = (target - avatar) / 256
    return observations


def test_an_apple_episode_of_diagonal_moves_only_has_diagonal_share_one() -> None:
    steps = 30
    avatar = np.array([[100.0 + 5 * t, 100.0 + 5 * t] for t in range(steps + 1)])
    stats = episode_statistics(
        episode(
            "apple", apple_observations(avatar, np.full((steps + 1, 2), 250.0)), np.full(steps, 8)
        )
    )
    assert stats["diagonal_share"].tolist() == [1.0]
    assert stats["idle_share"].tolist() == [0.0]
    assert stats["action_changes_per_s"].tolist() == [0.0]
    assert stats["reaction_s"].tolist() == [0.0]


def test_apple_reaction_path_efficiency_and_idle_share_are_known() -> None:
    # Still for 6 steps after the apple appears to the right, then straight right for 10 steps,
    # collecting it on the last one; a new apple appears at observation 16.
    actions = np.array([4] * 6 + [5] * 10 + [4] * 4)
    avatar = np.zeros((21, 2)) + 100.0
    for t in range(1, 21):
        avatar[t] = avatar[t - 1] + (5.0 * (actions[t - 1] == 5), 0.0)
    target = np.array([[160.0, 100.0]] * 16 + [[30.0, 30.0]] * 5)
    rewards = np.zeros(20)
    rewards[15] = 1.0
    stats = episode_statistics(
        episode("apple", apple_observations(avatar, target), actions, rewards=rewards)
    )
    assert stats["reaction_s"][0] == pytest.approx(6 / 30)
    assert stats["path_efficiency"].tolist() == [pytest.approx(1.0)]
    assert stats["idle_share"].tolist() == [pytest.approx(10 / 20)]
    assert stats["action_changes_per_s"].tolist() == [pytest.approx(2 / (20 / 30))]
    # The second apple (up-left) is never moved toward: censored, not a reaction.
    assert len(stats["reaction_s"]) == 1


def racer_observations(steps: int) -> np.ndarray:
    observations = np.zeros((steps + 1, racer.OBSERVATION_SIZE), np.float32)
    observations[:, racer.OBS_OBSTACLE_SECTORS] = 1.0
    return observations


def test_a_constant_steering_racer_episode_has_no_jerk_and_no_side_change() -> None:
    steps = 60
    observations = racer_observations(steps)
    observations[:, racer.OBS_SPEED_FORWARD] = 0.4
    observations[:30, racer.OBS_CURVATURE.start] = 0.5
    stats = episode_statistics(
        episode("racer", observations, np.tile(np.float32([1.0, 0.5]), (steps, 1)))
    )
    assert np.all(stats["steering_jerk"] == 0.0) and len(stats["steering_jerk"]) == steps - 2
    assert stats["steering_side_changes_per_s"].tolist() == [0.0]
    assert stats["full_lock_share"].tolist() == [1.0]
    assert stats["speed_in_turns_mps"] == pytest.approx(np.full(30, 20.0))
    assert stats["speed_on_straights_mps"] == pytest.approx(np.full(30, 20.0))
    assert len(stats["passing_distance_m"]) == 0


def test_racer_side_changes_jerk_and_passing_distance_are_known() -> None:
    steps = 60
    # Steering alternates +0.5 / -0.5 every 15 steps: 3 side changes in 2 s.
    steering = np.repeat([0.5, -0.5, 0.5, -0.5], 15)
    actions = np.stack([steering, np.zeros(steps)], axis=1).astype(np.float32)
    observations = racer_observations(steps)
    observations[10:20, racer.OBS_OBSTACLE_SECTORS.start + 9] = 0.02  # 4 m
    observations[14, racer.OBS_OBSTACLE_SECTORS.start + 27] = 0.015  # 3 m
    observations[40:44, racer.OBS_OBSTACLE_SECTORS.start] = 0.05  # 10 m
    stats = episode_statistics(episode("racer", observations, actions))
    assert stats["steering_side_changes_per_s"].tolist() == [pytest.approx(3 / 2)]
    assert stats["full_lock_share"].tolist() == [0.0]
    jerk = stats["steering_jerk"]
    assert np.count_nonzero(jerk) == 6 and jerk.max() == pytest.approx(1.0 * 30**2)
    assert stats["passing_distance_m"] == pytest.approx([3.0, 10.0])


def test_gopher_reaction_movement_shares_runs_and_fire_rate_are_known() -> None:
    steps = 60
    ram = np.zeros((steps + 1, 128), np.uint8)
    ram[:, gopher.FARMER_X_RAM] = 50
    ram[:, gopher.GOPHER_X_RAM] = 80  # to the right from the start
    ram[30:, gopher.GOPHER_X_RAM] = 20  # to the left from observation 30
    # NOOP 3, RIGHT 27, FIRE 5, LEFTFIRE 5 (one press spanning both), LEFT 20.
    actions = np.array([0] * 3 + [3] * 27 + [1] * 5 + [7] * 5 + [4] * 20)
    stats = episode_statistics(episode("gopher", ram, actions))
    assert stats["reaction_s"] == pytest.approx([3 / 60, 5 / 60])
    assert stats["right_share"].tolist() == [pytest.approx(27 / 60)]
    assert stats["left_share"].tolist() == [pytest.approx(25 / 60)]
    assert stats["idle_share"].tolist() == [pytest.approx(8 / 60)]
    assert sorted(stats["run_length_s"] * 60) == pytest.approx([3, 5, 25, 27])
    assert stats["fire_per_s"].tolist() == [pytest.approx(1 / 1.0)]


def test_gopher_policies_act_at_the_agent_rate_and_metadata_overrides_it() -> None:
    ram = np.zeros((3, 128), np.uint8)
    assert steps_per_second(episode("gopher", ram, np.zeros(2, int))) == 60
    assert steps_per_second(episode("gopher", ram, np.zeros(2, int), source="policy")) == 15
    special = Episode(
        **{**episode("apple", np.zeros((3, 8)), np.zeros(2, int)).__dict__, "metadata": {"fps": 10}}
    )
    assert steps_per_second(special) == 10


def test_distributions_keep_every_value_with_its_episode_and_summarise_it() -> None:
    demos = record_bot(GAMES["apple"], "humanlike", num_episodes=2)
    reaction = behaviour(demos)["reaction_s"]
    assert set(reaction.episode_index.tolist()) == {0, 1} and reaction.episodes == 2
    counts, edges = reaction.histogram()
    assert counts.sum() == len(reaction.values) and len(edges) == len(counts) + 1
    quantiles = reaction.quantiles
    assert quantiles[0.05] <= quantiles[0.5] <= quantiles[0.95]
    # The bot waits 200-300 ms after an apple appears.
    assert 0.15 < quantiles[0.5] < 0.35


def test_distances_are_zero_to_itself_seeded_and_larger_for_the_optimal_player() -> None:
    human = record_bot(GAMES["apple"], "humanlike", num_episodes=3, seed=0)
    like = record_bot(GAMES["apple"], "humanlike", num_episodes=3, seed=10)
    optimal = record_bot(GAMES["apple"], "optimal", num_episodes=3)
    itself = behaviour_distances(human, human, bootstrap=20)
    assert all(d.wasserstein == 0.0 and d.jensen_shannon == 0.0 for d in itself.values())
    first = behaviour_distances(optimal, human, bootstrap=30, seed=1)
    again = behaviour_distances(optimal, human, bootstrap=30, seed=1)
    assert first == again
    near = behaviour_distances(like, human, bootstrap=30)
    for name in ("reaction_s", "path_efficiency"):
        low, high = first[name].wasserstein_interval
        assert low <= first[name].wasserstein <= high
        assert first[name].wasserstein > 3 * near[name].wasserstein
    assert first["reaction_s"].source_mean < 0.05 < first["reaction_s"].human_mean


def test_the_wasserstein_distance_is_of_every_value_of_both_sides() -> None:
    """One source episode against three human ones: the humans have more values of a statistic
    than the source, and the distance is of all of them (the first ones alone, as many as the
    source has, would give another distance)."""
    human = record_bot(GAMES["apple"], "humanlike", num_episodes=3, seed=0)
    source = record_bot(GAMES["apple"], "optimal", num_episodes=1, seed=5)
    ours, theirs = behaviour(source), behaviour(human)
    distances = behaviour_distances(source, human, bootstrap=2)
    longer = 0
    for name, estimate in distances.items():
        mine, other = ours[name].values, theirs[name].values
        if len(mine) == 0 or len(other) == 0:
            continue
        assert estimate.wasserstein == pytest.approx(wasserstein_distance(mine, other)), name
        if len(other) > len(mine):
            cut = wasserstein_distance(mine, other[: len(mine)])
            longer += cut != pytest.approx(wasserstein_distance(mine, other))
    assert longer >= 2


def test_jensen_shannon_is_zero_for_one_sample_and_one_for_disjoint_ones() -> None:
    a = np.array([0.0, 0.1, 0.2])
    assert jensen_shannon(a, a) == 0.0
    assert jensen_shannon(a, a + 10) == pytest.approx(1.0)


def test_statistics_refuse_a_game_they_do_not_know_and_demos_of_two_games() -> None:
    with pytest.raises(ValueError, match="no behaviour statistics"):
        episode_statistics(episode("Pendulum-v1", np.zeros((3, 3)), np.zeros((2, 1))))
    apple_demos = Demonstrations((episode("apple", np.zeros((3, 8)), np.zeros(2, int)),))
    racer_demos = Demonstrations(
        (episode("racer", racer_observations(2), np.zeros((2, 2), np.float32)),)
    )
    with pytest.raises(ValueError, match="the source plays"):
        behaviour_distances(apple_demos, racer_demos)


def delayed_player(delay_steps: int) -> Any:
    """A scripted Apple player: after each apple appears (the env's `apple_index` changes) it
    stands still for `delay_steps` steps, then walks 8-way straight at the apple."""

    def choose(episode_number: int) -> Any:
        state = {"apple": -1, "wait": 0}

        def act(observation: Any, info: Any) -> int:
            if info["apple_index"] != state["apple"]:
                state["apple"], state["wait"] = info["apple_index"], delay_steps
            if state["wait"] > 0:
                state["wait"] -= 1
                return 4
            (avatar_x, avatar_y), (apple_x, apple_y) = info["avatar"], info["apple"]
            dx = int(np.sign(apple_x - avatar_x)) if abs(apple_x - avatar_x) > 2 else 0
            dy = int(np.sign(apple_y - avatar_y)) if abs(apple_y - avatar_y) > 2 else 0
            return (dy + 1) * 3 + (dx + 1)

        return act

    return choose


@pytest.mark.parametrize("delay_steps", [10, 3])
def test_a_scripted_reaction_delay_reads_as_that_many_frames(delay_steps: int) -> None:
    env = gym.make("humanlike/Apple-v0")
    try:
        demos = record(env, "apple", "bot", delayed_player(delay_steps), num_episodes=2,
                       seed=5, seed_every_episode=True, id_prefix="delayed")  # fmt: skip
    finally:
        env.close()
    reaction = behaviour(demos)["reaction_s"]
    frames = reaction.values * steps_per_second(demos[0])
    # Every apple it reached: at least a dozen in two 30 s games.
    assert len(frames) >= 12
    assert frames == pytest.approx(np.full(len(frames), float(delay_steps)))


def test_a_stop_then_the_same_move_again_is_a_reaction() -> None:
    # Right for 4 steps onto the first apple (collected on step 3); the next apple appears
    # further right at observation 4; the player stands still for 10 steps, then goes right
    # again: the same move as before the apple appeared, but after a stop, so a reaction.
    actions = np.array([5] * 4 + [4] * 10 + [5] * 6)
    avatar = np.zeros((21, 2)) + 100.0
    for t in range(1, 21):
        avatar[t] = avatar[t - 1] + (5.0 * (actions[t - 1] == 5), 0.0)
    target = np.array([[120.0, 100.0]] * 4 + [[200.0, 100.0]] * 17)
    rewards = np.zeros(20)
    rewards[3] = 1.0
    stats = episode_statistics(
        episode("apple", apple_observations(avatar, target), actions, rewards=rewards)
    )
    assert stats["reaction_s"] * 30 == pytest.approx([0.0, 10.0])


def test_holds_and_action_changes_are_the_runs_of_one_action() -> None:
    # Apple: 5 × right, 10 × still, 3 × right: holds of 5, 10 and 3 steps, two changes.
    actions = np.array([5] * 5 + [4] * 10 + [5] * 3)
    stats = episode_statistics(episode("apple", np.zeros((19, 8), np.float32), actions))
    assert sorted(stats["hold_s"] * 30) == pytest.approx([3.0, 5.0, 10.0])
    assert stats["action_changes_per_s"].tolist() == [pytest.approx(2 / (18 / 30))]
    # Gopher: a hold of each action, whichever way it walks (FIRE then UPFIRE is a change).
    gopher_actions = np.array([1] * 6 + [5] * 2 + [3] * 4)
    stats = episode_statistics(episode("gopher", np.zeros((13, 128), np.uint8), gopher_actions))
    assert sorted(stats["hold_s"] * 60) == pytest.approx([2.0, 4.0, 6.0])
    assert stats["action_changes_per_s"].tolist() == [pytest.approx(2 / (12 / 60))]
    # A window cuts a hold where it ends.
    window = episode_statistics(episode("apple", np.zeros((19, 8), np.float32), actions), stop=8)
    assert sorted(window["hold_s"] * 30) == pytest.approx([3.0, 5.0])


def test_racer_steering_rate_reaction_and_speed_into_turns_are_known() -> None:
    steps = 90
    observations = racer_observations(steps)
    # A car comes into range (50 m) at observation 20 and stays until 40; the driver keeps the
    # wheel straight for 6 steps, then steers 0.03 a step to 0.3 and holds it.
    observations[20:40, racer.OBS_OBSTACLE_SECTORS.start + 3] = 0.25
    steering = np.zeros(steps)
    steering[26:] = np.minimum(0.3, 0.03 * np.arange(1, steps - 25))
    # Speed 30 m/s until step 50, then 20 m/s; a turn starts at observation 60.
    observations[:50, racer.OBS_SPEED_FORWARD] = 0.6
    observations[50:, racer.OBS_SPEED_FORWARD] = 0.4
    observations[60:80, racer.OBS_CURVATURE.start] = 0.2
    actions = np.stack([steering, np.ones(steps)], axis=1).astype(np.float32)
    stats = episode_statistics(episode("racer", observations, actions))
    # The steering first differs from its value at the car's appearance by > 0.1 at step 29.
    assert stats["reaction_s"] * 30 == pytest.approx([9.0])
    assert stats["steering_rate"].max() == pytest.approx(0.03 * 30)
    assert np.count_nonzero(stats["steering_rate"]) == 10
    # Into the turn at observation 60: 20 m/s there, 30 m/s a second (30 steps) before.
    assert stats["speed_into_turns_mps"] == pytest.approx([-10.0])


def test_timing_histograms_share_their_bins_and_count_every_value_of_each_side() -> None:
    # At 30 steps/s the policy holds every action 1 step (1/30 s), its demonstrators 6 steps
    # (0.2 s) nineteen times and 30 steps (1 s) once.
    jitter = np.array([5, 3] * 18)
    steady = np.concatenate([np.full(6, 5 if k % 2 else 3) for k in range(19)] + [np.full(30, 5)])
    policy = Demonstrations((episode("apple", np.zeros((37, 8), np.float32), jitter),))
    people = Demonstrations((episode("apple", np.zeros((145, 8), np.float32), steady),))
    histograms = timing_histograms(policy, people, bins=4)
    assert set(histograms) == {"hold_s", "reaction_s", "action_changes_per_s"}
    hold = histograms["hold_s"]
    assert hold["unit"] == "s" and len(hold["edges"]) == 5
    # The bins run from the shortest hold to the larger of the two sides' 95th percentiles.
    assert hold["edges"][0] == pytest.approx(1 / 30)
    assert hold["edges"][-1] == pytest.approx(0.2 + 0.05 * 0.8)
    assert hold["policy"]["counts"] == [36, 0, 0, 0]
    # The 1 s hold lies beyond the top edge: the last bin counts it.
    assert hold["demonstrators"]["counts"] == [0, 0, 0, 20]
    assert hold["policy"]["median"] == pytest.approx(1 / 30)
    assert hold["demonstrators"]["median"] == pytest.approx(0.2)
    assert hold["policy"]["values"] == 36 and hold["demonstrators"]["episodes"] == 1
    # No move toward the apple: neither side has a reaction, and there is nothing to bin.
    reaction = histograms["reaction_s"]
    assert reaction["edges"] == [] and reaction["policy"]["counts"] == []
    assert np.isnan(reaction["policy"]["median"])
    still = Demonstrations((episode("racer", racer_observations(10), np.zeros((10, 2))),))
    assert set(timing_histograms(still, still)) == {"steering_rate", "reaction_s"}
    with pytest.raises(ValueError, match="apple.*racer"):
        timing_histograms(policy, still)
