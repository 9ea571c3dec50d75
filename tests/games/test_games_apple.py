"""Apple: rules, observations, seeding, the batched env's equivalence, key map, bots and score."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import games
from games import apple
from games.apple import (
    APPLE_LIFETIME_STEPS,
    EPISODE_STEPS,
    MIN_SPAWN_DISTANCE,
    SPEED,
    AppleEnv,
    AppleKeyMap,
    AppleVectorEnv,
    HumanlikeBot,
    OptimalBot,
)
from games.apple import env as apple_env


def _place(env: AppleEnv, avatar: tuple[int, int], apple_at: tuple[int, int]) -> None:
    games_state = env._games
    games_state.avatar_x[0], games_state.avatar_y[0] = avatar
    games_state.apple_x[0], games_state.apple_y[0] = apple_at


def _play(bot_name: str, seed: int) -> float:
    env = AppleEnv()
    bot = games.GAMES["apple"].bots[bot_name]()
    key_map = AppleKeyMap()
    observation, info = env.reset(seed=seed)
    bot.reset(seed=seed)
    rewards, infos = [], []
    truncated = False
    while not truncated:
        action = key_map(bot.held_keys(observation, info))
        observation, reward, terminated, truncated, info = env.step(action)
        assert not terminated
        rewards.append(reward)
        infos.append(info)
    return apple.score(rewards, infos)


@pytest.mark.parametrize(
    ("action", "move"),
    [(0, (-1, -1)), (1, (0, -1)), (2, (1, -1)), (3, (-1, 0)), (4, (0, 0)), (5, (1, 0))]
    + [(6, (-1, 1)), (7, (0, 1)), (8, (1, 1))],
)
def test_actions_move_in_the_papers_order(action: int, move: tuple[int, int]) -> None:
    env = AppleEnv()
    _, info = env.reset(seed=0)
    _place(env, (128, 128), (20, 20))
    _, _, _, _, info = env.step(action)
    assert info["avatar"] == (128 + SPEED * move[0], 128 + SPEED * move[1])


def test_avatar_stops_at_the_edge() -> None:
    env = AppleEnv()
    env.reset(seed=0)
    _place(env, (128, 128), (240, 240))
    for _ in range(100):
        _, _, _, _, info = env.step(0)
    assert info["avatar"] == (apple.AVATAR_RADIUS, apple.AVATAR_RADIUS)


def test_touching_the_apple_scores_and_a_new_one_spawns_far_away() -> None:
    env = AppleEnv()
    env.reset(seed=3)
    _place(env, (100, 100), (100 + SPEED + apple.PICKUP_DISTANCE, 100))
    _, reward, _, _, info = env.step(5)
    assert reward == 1.0 and info["collected"] and info["apples"] == 1
    assert info["apple_index"] == 1
    assert info["apple_time_left"] == APPLE_LIFETIME_STEPS
    distance = max(abs(a - b) for a, b in zip(info["apple"], info["avatar"], strict=True))
    assert distance >= MIN_SPAWN_DISTANCE


def test_an_apple_left_alone_expires_without_reward() -> None:
    env = AppleEnv()
    _, info = env.reset(seed=4)
    first_apple = info["apple"]
    rewards = []
    for _ in range(APPLE_LIFETIME_STEPS - 1):
        _, reward, _, _, info = env.step(4)
        rewards.append(reward)
    assert info["apple"] == first_apple and info["apple_time_left"] == 1
    _, reward, _, _, info = env.step(4)
    assert sum(rewards) + reward == 0.0
    assert info["apple_index"] == 1 and info["apple"] != first_apple


def test_spawns_never_land_near_the_avatar() -> None:
    env = AppleEnv()
    for seed in range(200):
        _, info = env.reset(seed=seed)
        distance = max(abs(a - b) for a, b in zip(info["apple"], info["avatar"], strict=True))
        assert distance >= MIN_SPAWN_DISTANCE
        assert all(apple.APPLE_MARGIN <= c <= 256 - apple.APPLE_MARGIN for c in info["apple"])


def test_episode_is_truncated_after_900_steps() -> None:
    env = AppleEnv()
    env.reset(seed=0)
    for _ in range(EPISODE_STEPS - 1):
        observation, _, terminated, truncated, _ = env.step(4)
        assert not (terminated or truncated)
    observation, _, terminated, truncated, _ = env.step(4)
    assert truncated and not terminated and observation[5] == 0.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step(4)


def test_observation_matches_the_documented_layout() -> None:
    env = AppleEnv()
    env.reset(seed=1)
    for _ in range(10):
        observation, _, _, _, info = env.step(8)
    (ax, ay), (px, py) = info["avatar"], info["apple"]
    expected = [ax / 256, ay / 256, px / 256, py / 256]
    expected += [info["apple_time_left"] / APPLE_LIFETIME_STEPS, (EPISODE_STEPS - 10) / 900]
    expected += [(px - ax) / 256, (py - ay) / 256]
    assert observation.dtype == np.float32
    np.testing.assert_allclose(observation, expected, rtol=1e-6)
    assert observation in env.observation_space


def test_pixel_observations_are_the_rendered_frame() -> None:
    env = AppleEnv(render_mode="rgb_array", obs_type="pixels")
    observation, _ = env.reset(seed=2)
    assert observation.shape == (256, 256, 3) and observation.dtype == np.uint8
    np.testing.assert_array_equal(observation, env.render())


def test_frame_shows_apple_and_avatar_where_the_info_says() -> None:
    env = AppleEnv(render_mode="rgb_array")
    _, info = env.reset(seed=5)
    frame = env.render()
    (ax, ay), (px, py) = info["avatar"], info["apple"]
    assert tuple(frame[py, px]) == apple_env._APPLE_COLOUR
    assert tuple(frame[ay, ax]) == apple_env._AVATAR_COLOUR
    assert tuple(frame[2, 2]) == apple_env._BACKGROUND


@pytest.mark.parametrize("obs_type", ["vector", "pixels"])
def test_passes_gymnasium_check_with_rendering(obs_type: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make("humanlike/Apple-v0", render_mode="rgb_array", obs_type=obs_type)
        check_env(env.unwrapped)


def test_bad_arguments_are_rejected_with_clear_errors() -> None:
    with pytest.raises(ValueError, match="obs_type"):
        AppleEnv(obs_type="ram")
    with pytest.raises(ValueError, match="render_mode"):
        AppleEnv(render_mode="human")
    env = AppleEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(9)


def test_reset_without_seed_starts_the_next_episode_of_the_seed() -> None:
    env = AppleEnv()
    first, _ = env.reset(seed=11)
    second, _ = env.reset()
    again_first, _ = env.reset(seed=11)
    again_second, _ = env.reset()
    np.testing.assert_array_equal(first, again_first)
    np.testing.assert_array_equal(second, again_second)
    assert not np.array_equal(first, second)


def _random_actions(num_envs: int, steps: int) -> np.ndarray:
    return np.random.default_rng(7).integers(0, 9, size=(steps, num_envs))


def test_vector_env_is_registered_and_matches_single_envs_across_autoresets() -> None:
    num_envs, steps = 4, 2 * EPISODE_STEPS + 5
    vector = gym.make_vec(
        "humanlike/Apple-v0", num_envs=num_envs, vectorization_mode="vector_entry_point"
    )
    assert isinstance(vector.unwrapped, AppleVectorEnv)
    assert vector.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    sync = gym.vector.SyncVectorEnv([AppleEnv for _ in range(num_envs)])
    observations, _ = vector.reset(seed=100)
    expected, _ = sync.reset(seed=100)
    np.testing.assert_array_equal(observations, expected)
    total_rewards = 0.0
    for actions in _random_actions(num_envs, steps):
        observations, rewards, terminated, truncated, _ = vector.step(actions)
        expected, expected_rewards, expected_terminated, expected_truncated, _ = sync.step(actions)
        np.testing.assert_array_equal(observations, expected)
        np.testing.assert_array_equal(rewards, expected_rewards)
        np.testing.assert_array_equal(terminated, expected_terminated)
        np.testing.assert_array_equal(truncated, expected_truncated)
        total_rewards += rewards.sum()
    assert total_rewards > 0


def test_vector_env_takes_a_list_of_seeds_and_a_reset_mask() -> None:
    vector = AppleVectorEnv(num_envs=3)
    observations, _ = vector.reset(seed=[5, 9, 5])
    np.testing.assert_array_equal(observations[0], observations[2])
    single, _ = AppleEnv().reset(seed=9)
    np.testing.assert_array_equal(observations[1], single)
    for _ in range(20):
        moved, *_ = vector.step(np.array([8, 8, 8]))
    mask = np.array([True, False, False])
    observations, _ = vector.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(observations[1:], moved[1:])
    next_episode_env = AppleEnv()
    next_episode_env.reset(seed=5)
    np.testing.assert_array_equal(observations[0], next_episode_env.reset()[0])


def test_vector_env_rejects_bad_actions_and_options() -> None:
    vector = AppleVectorEnv(num_envs=2)
    vector.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        vector.step(np.array([1, 2, 3]))
    with pytest.raises(ValueError, match=r"\[0, 9\)"):
        vector.step(np.array([1, 9]))
    with pytest.raises(ValueError, match="reset_mask"):
        vector.reset(options={"reset_mask": np.array([1, 0])})
    with pytest.raises(ValueError, match="obs_type"):
        AppleVectorEnv(num_envs=2, obs_type="pixels")


def test_vector_render_draws_every_game() -> None:
    vector = AppleVectorEnv(num_envs=2, render_mode="rgb_array")
    vector.reset(seed=[1, 2])
    frames = vector.render()
    single = AppleEnv(render_mode="rgb_array")
    single.reset(seed=2)
    assert len(frames) == 2
    np.testing.assert_array_equal(frames[1], single.render())


@pytest.mark.parametrize(
    ("held", "action"),
    [
        ([], 4),
        (["ArrowRight"], 5),
        (["ArrowDown"], 7),
        (["ArrowRight", "ArrowDown"], 8),
        (["ArrowUp", "ArrowLeft"], 0),
        (["w"], 1),
        (["A", "s"], 6),
        (["ArrowLeft", "ArrowRight"], 4),
        (["ArrowLeft", "ArrowRight", "ArrowUp"], 1),
        (["d", "ArrowRight"], 5),
    ],
)
def test_key_map(held: list[str], action: int) -> None:
    assert AppleKeyMap()(frozenset(held)) == action


def test_key_map_takes_gamepad_axes_and_rejects_bad_input() -> None:
    key_map = AppleKeyMap()
    assert key_map(frozenset(), axes=[0.9, -0.2]) == 5
    assert key_map(frozenset(), axes=[-0.7, 0.8]) == 6
    with pytest.raises(ValueError, match="'Enter'"):
        key_map(frozenset({"ArrowUp", "Enter"}))
    with pytest.raises(ValueError, match="axes"):
        key_map(frozenset(), axes=[2.0, 0.0])


def test_bots_play_within_the_calibrated_ranges() -> None:
    optimal = [_play("optimal", seed) for seed in range(8)]
    humanlike = [_play("humanlike", seed) for seed in range(8)]
    assert 35 <= np.mean(optimal) <= 55
    assert 15 <= np.mean(humanlike) <= 22
    assert min(optimal) > max(humanlike) - 5


def test_humanlike_bot_is_seedable_and_seeds_differ() -> None:
    assert _play("humanlike", 3) == _play("humanlike", 3)
    env = AppleEnv()

    def keys_for(seed: int) -> list[frozenset[str]]:
        bot = HumanlikeBot()
        bot.reset(seed=seed)
        observation, info = env.reset(seed=0)
        held = []
        for _ in range(300):
            held.append(bot.held_keys(observation, info))
            observation, _, _, _, info = env.step(AppleKeyMap()(held[-1]))
        return held

    assert keys_for(1) == keys_for(1)
    assert keys_for(1) != keys_for(2)


def test_humanlike_bot_reacts_to_a_new_apple_after_200_to_300_ms() -> None:
    env = AppleEnv()
    key_map = AppleKeyMap()
    for seed in range(10):
        bot = HumanlikeBot()
        bot.reset(seed=seed)
        observation, info = env.reset(seed=seed)
        held = [bot.held_keys(observation, info)]
        steps = 0
        while not held[-1]:
            observation, _, _, _, info = env.step(key_map(held[-1]))
            held.append(bot.held_keys(observation, info))
            steps += 1
        assert 6 <= steps <= 9


def test_optimal_bot_heads_straight_for_the_apple() -> None:
    bot = OptimalBot()
    info = {"avatar": (100, 100), "apple": (200, 50)}
    assert bot.held_keys(None, info) == {"ArrowRight", "ArrowUp"}
    info = {"avatar": (100, 100), "apple": (101, 150)}
    assert bot.held_keys(None, info) == {"ArrowDown"}


def test_score_counts_apples() -> None:
    assert apple.score([0.0, 1.0, 0.0, 1.0, 1.0], [{}] * 5) == 3.0
    assert apple.score([], []) == 0.0


def test_vector_env_rejects_negative_seeds() -> None:
    vector = AppleVectorEnv(num_envs=2)
    with pytest.raises(ValueError, match="non-negative"):
        vector.reset(seed=-1)
    with pytest.raises(ValueError, match="non-negative"):
        vector.reset(seed=[1, -2])
    with pytest.raises(ValueError, match="expected 2 seeds"):
        vector.reset(seed=[1, 2, 3])


def _single_axis_share(bot_name: str) -> float:
    """Share of steps, with the apple over 40 px away on both axes, where one axis key is held."""
    env = AppleEnv()
    bot = games.GAMES["apple"].bots[bot_name]()
    observation, info = env.reset(seed=21)
    bot.reset(seed=21)
    single, far = 0, 0
    for _ in range(EPISODE_STEPS):
        held = bot.held_keys(observation, info)
        (ax, ay), (px, py) = info["avatar"], info["apple"]
        if abs(px - ax) > 40 and abs(py - ay) > 40 and held:
            far += 1
            single += len(held) == 1
        observation, _, _, _, info = env.step(AppleKeyMap()(held))
    return single / far


def test_humanlike_bot_sometimes_closes_one_axis_first() -> None:
    assert _single_axis_share("optimal") == 0.0
    # Without the trait the share is about 0.15 (reaction time keeps earlier keys held).
    assert _single_axis_share("humanlike") > 0.4
