"""Gopher: agent and play envs, the 60 frames/s demo to frame-skip-4 conversion, key map, bot."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from games import GAMES, gopher
from games.gopher import GopherKeyMap, HeuristicBot, demo_to_agent_steps


def test_agent_env_observes_ram_by_default_and_stacked_frames_on_request() -> None:
    ram_env = gym.make("humanlike/Gopher-v0")
    observation, _ = ram_env.reset(seed=0)
    assert observation.shape == (128,) and observation.dtype == np.uint8
    assert ram_env.action_space == gym.spaces.Discrete(8)
    frames_env = gym.make("humanlike/Gopher-v0", obs_type="frames")
    observation, _ = frames_env.reset(seed=0)
    assert observation.shape == (4, 84, 84) and observation.dtype == np.uint8
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # The frames env is a wrapper stack by design; the checker must see the wrappers.
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        check_env(frames_env, skip_render_check=True)
    with pytest.raises(ValueError, match="obs_type"):
        gopher.make_agent_env(obs_type="rgb")


def test_agent_env_uses_ale_v5_sticky_actions_and_frame_skip_4() -> None:
    unwrapped = gym.make("humanlike/Gopher-v0").unwrapped
    assert unwrapped._frameskip == 4
    assert unwrapped.ale.getFloat("repeat_action_probability") == pytest.approx(0.25)


def test_one_agent_step_is_four_play_frames_of_the_same_action() -> None:
    play = gopher.make_play_env(render_mode=None)
    agent = gopher.make_agent_env()
    play.reset(seed=5)
    agent.reset(seed=5)
    block_actions = np.random.default_rng(0).integers(0, 8, size=200)
    for action in block_actions:
        play_reward = 0.0
        for _ in range(4):
            play_observation, reward, *_ = play.step(int(action))
            play_reward += reward
        agent_observation, agent_reward, *_ = agent.step(int(action))
        np.testing.assert_array_equal(play_observation, agent_observation)
        assert play_reward == agent_reward


def test_play_env_runs_at_60_frames_per_second_with_frame_skip_1() -> None:
    play = GAMES["gopher"].make_play_env()
    assert play.metadata["render_fps"] == 60 == GAMES["gopher"].fps
    assert play.unwrapped._frameskip == 1
    play.reset(seed=0)
    assert play.render().shape == (210, 160, 3)


def _record_demo(seed: int, frames: int) -> dict[str, np.ndarray]:
    """A bot demo on the play env, stored as a recorder would (observations N + 1)."""
    env = gopher.make_play_env(render_mode=None)
    bot, key_map = HeuristicBot(), GopherKeyMap()
    observation, info = env.reset(seed=seed)
    demo: dict[str, list] = {"observations": [observation], "actions": [], "rewards": []}
    demo |= {"terminations": [], "truncations": []}
    for _ in range(frames):
        action = key_map(bot.held_keys(observation, info))
        observation, reward, terminated, truncated, info = env.step(action)
        for key, value in zip(
            demo, (observation, action, reward, terminated, truncated), strict=True
        ):
            demo[key].append(value)
        if terminated or truncated:
            break
    return {key: np.array(values) for key, values in demo.items()}


def test_demo_conversion_blocks_frames_by_four() -> None:
    demo = _record_demo(seed=1, frames=1002)
    steps = demo_to_agent_steps(**demo)
    assert len(steps.actions) == 251 and len(steps.observations) == 252
    np.testing.assert_array_equal(steps.observations[:-1], demo["observations"][0:1002:4])
    np.testing.assert_array_equal(steps.observations[-1], demo["observations"][-1])
    assert steps.rewards.sum() == demo["rewards"].sum()
    np.testing.assert_array_equal(steps.rewards[:3], demo["rewards"][:12].reshape(3, 4).sum(1))


def test_demo_conversion_majority_first_and_ties() -> None:
    actions = np.array([3, 3, 4, 3, 1, 4, 4, 1, 6, 0])
    observations = np.arange(11) * 10
    rewards = np.array([0, 20, 0, 0, 0, 0, 100, 0, 20, 20])
    terminations = np.zeros(10, dtype=bool)
    terminations[-1] = True
    truncations = np.zeros(10, dtype=bool)
    steps = demo_to_agent_steps(observations, actions, rewards, terminations, truncations)
    np.testing.assert_array_equal(steps.actions, [3, 1, 6])
    np.testing.assert_array_equal(steps.observations, [0, 40, 80, 100])
    np.testing.assert_array_equal(steps.rewards, [20, 100, 40])
    np.testing.assert_array_equal(steps.terminations, [False, False, True])
    np.testing.assert_array_equal(steps.truncations, [False, False, False])
    first = demo_to_agent_steps(
        observations, actions, rewards, terminations, truncations, action_rule="first"
    )
    np.testing.assert_array_equal(first.actions, [3, 1, 6])
    late_change = np.array([0, 5, 5, 5, 2, 2, 2, 7, 7, 7])
    for rule, expected in (("majority", [5, 2, 7]), ("first", [0, 2, 7])):
        converted = demo_to_agent_steps(
            observations, late_change, rewards, terminations, truncations, action_rule=rule
        )
        np.testing.assert_array_equal(converted.actions, expected)


def test_converted_demo_replays_on_the_agent_env() -> None:
    """Where the person held one action per block, the agent env reproduces the demo exactly."""
    play = gopher.make_play_env(render_mode=None)
    observation, _ = play.reset(seed=9)
    block_actions = np.random.default_rng(1).integers(0, 8, size=100)
    observations, actions, rewards = [observation], [], []
    for action in np.repeat(block_actions, 4):
        observation, reward, *_ = play.step(int(action))
        observations.append(observation)
        actions.append(action)
        rewards.append(reward)
    no_end = np.zeros(len(actions), dtype=bool)
    steps = demo_to_agent_steps(np.array(observations), np.array(actions), rewards, no_end, no_end)
    agent = gopher.make_agent_env()
    observation, _ = agent.reset(seed=9)
    np.testing.assert_array_equal(observation, steps.observations[0])
    for index, action in enumerate(steps.actions):
        observation, reward, *_ = agent.step(int(action))
        np.testing.assert_array_equal(observation, steps.observations[index + 1])
        assert reward == steps.rewards[index]


def test_demo_conversion_rejects_inconsistent_input() -> None:
    flags = np.zeros(4, dtype=bool)
    with pytest.raises(ValueError, match="expected 5 observations"):
        demo_to_agent_steps(np.zeros(4), np.zeros(4, dtype=int), np.zeros(4), flags, flags)
    with pytest.raises(ValueError, match="rewards"):
        demo_to_agent_steps(np.zeros(5), np.zeros(4, dtype=int), np.zeros(3), flags, flags)
    with pytest.raises(ValueError, match="frame_skip"):
        demo_to_agent_steps(np.zeros(5), np.zeros(4, dtype=int), np.zeros(4), flags, flags, 0)
    with pytest.raises(ValueError, match="no frames"):
        demo_to_agent_steps(np.zeros(1), np.zeros(0, dtype=int), [], [], [])


def test_key_map_follows_the_roms_action_set() -> None:
    meanings = gopher.action_meanings()
    key_map = GopherKeyMap()

    def meaning(*keys: str) -> str:
        return meanings[key_map(frozenset(keys))]

    assert meaning() == "NOOP"
    assert meaning(" ") == meaning("Space") == "FIRE"
    assert meaning("ArrowLeft") == "LEFT"
    assert meaning("ArrowRight", " ") == "RIGHTFIRE"
    assert meaning("ArrowLeft", "Space") == "LEFTFIRE"
    assert meaning("ArrowLeft", "ArrowRight") == "NOOP"
    assert meanings[key_map(frozenset(), axes=[0.8, 0.0])] == "RIGHT"
    with pytest.raises(ValueError, match="'ArrowUp'"):
        key_map(frozenset({"ArrowUp"}))


def test_bot_walks_toward_the_gopher_and_pulses_fire() -> None:
    bot = HeuristicBot()
    ram = np.zeros(128, dtype=np.uint8)
    ram[gopher.FARMER_X_RAM], ram[gopher.GOPHER_X_RAM] = 50, 120
    assert bot.held_keys(ram, {}) == {"ArrowRight"}
    ram[gopher.GOPHER_X_RAM] = 20
    assert bot.held_keys(ram, {}) == {"ArrowLeft"}
    ram[gopher.GOPHER_X_RAM] = 53
    near = [bot.held_keys(ram, {}) for _ in range(8)]
    assert {" ", "ArrowRight"} in near and {"ArrowRight"} in near
    with pytest.raises(ValueError, match="128 bytes"):
        bot.held_keys(np.zeros((4, 84, 84)), {})


def _episode_score(policy: str, seed: int, frames: int) -> float:
    env = gopher.make_play_env(render_mode=None)
    bot, key_map = HeuristicBot(), GopherKeyMap()
    rng = np.random.default_rng(seed)
    observation, info = env.reset(seed=seed)
    rewards = []
    for _ in range(frames):
        if policy == "bot":
            action = key_map(bot.held_keys(observation, info))
        else:
            action = int(rng.integers(8))
        observation, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        if terminated or truncated:
            break
    return gopher.score(rewards, [])


def test_heuristic_bot_beats_random_play() -> None:
    bot = sum(_episode_score("bot", seed, 3600) for seed in range(2))
    random = sum(_episode_score("random", seed, 3600) for seed in range(2))
    assert bot > random


def test_score_is_the_game_score() -> None:
    assert gopher.score([20.0, 0.0, 100.0], [{}, {}, {}]) == 120.0
