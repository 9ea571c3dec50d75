"""What every game in `games.GAMES` promises: registration, the Gymnasium checks, fixed even-size
frames, determinism, a key map that rejects unknown keys, and bots that play through it."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from games import GAMES, GameSpec, spec_for_env
from tests.conftest import PROJECT_ROOT

STEPS = 240
BOT_STEPS = 600


@pytest.fixture(params=sorted(GAMES))
def spec(request: pytest.FixtureRequest) -> GameSpec:
    return GAMES[request.param]


@pytest.fixture
def play_env(spec: GameSpec) -> Iterator[gym.Env]:
    env = spec.make_play_env()
    yield env
    env.close()


def _assert_same(first: Any, second: Any) -> None:
    if isinstance(first, dict):
        assert first.keys() == second.keys()
        for key in first:
            _assert_same(first[key], second[key])
    else:
        np.testing.assert_array_equal(first, second)


def test_all_three_games_are_registered_on_import() -> None:
    assert sorted(GAMES) == ["apple", "gopher", "racer"]
    for name, spec in GAMES.items():
        assert spec.name == name
        assert spec.env_id == f"humanlike/{name.capitalize()}-v{spec.version}"
        assert spec.env_id in gym.registry
        assert spec.fps > 0 and spec.duration_s > 0
    # In a fresh interpreter nothing is registered before `import games`, all three after.
    probe = (
        "import json, gymnasium as gym\n"
        "before = sorted(i for i in gym.registry if i.startswith('humanlike/'))\n"
        "import games\n"
        "after = sorted(i for i in gym.registry if i.startswith('humanlike/'))\n"
        "print(json.dumps([before, after, sorted(games.GAMES)]))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    before, after, names = json.loads(result.stdout.strip().splitlines()[-1])
    assert before == []
    assert after == sorted(spec.env_id for spec in GAMES.values())
    assert names == ["apple", "gopher", "racer"]


def test_spec_for_env_finds_each_game_by_its_env_id() -> None:
    for spec in GAMES.values():
        assert spec_for_env(spec.env_id) is spec
    assert spec_for_env("humanlike/NoSuchGame-v0") is None
    assert spec_for_env("CartPole-v1") is None


@pytest.mark.filterwarnings("ignore:.*not in the possible render_modes")
def test_render_mode_outside_the_envs_modes_is_refused(spec: GameSpec) -> None:
    with pytest.raises(ValueError, match="render_mode"):
        gym.make(spec.env_id, render_mode="human-eyes")


def test_env_passes_gymnasium_check(spec: GameSpec) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(spec.env_id).unwrapped, skip_render_check=True)


def test_play_env_passes_gymnasium_check_and_ticks_at_the_games_rate(
    spec: GameSpec, play_env: gym.Env
) -> None:
    assert play_env.render_mode == "rgb_array"
    assert play_env.metadata["render_fps"] == spec.fps
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Rendering is checked by the frame tests below: ALE's play env lists a "human" mode
        # that would open a window, and has no spec to build the alternative modes from.
        check_env(play_env.unwrapped, skip_render_check=True)


def test_frames_have_a_fixed_even_size(play_env: gym.Env) -> None:
    play_env.reset(seed=0)
    first = play_env.render()
    height, width, channels = first.shape
    assert first.dtype == np.uint8 and channels == 3
    assert height % 2 == 0 and width % 2 == 0
    play_env.action_space.seed(0)
    for _ in range(30):
        play_env.step(play_env.action_space.sample())
        assert play_env.render().shape == first.shape


def _rollout(spec: GameSpec, seed: int) -> list[tuple[Any, ...]]:
    env = spec.make_play_env()
    observation, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    record = [(observation, 0.0, False, False, env.render())]
    for _ in range(STEPS):
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        record.append((observation, reward, terminated, truncated, env.render()))
        if terminated or truncated:
            break
    env.close()
    return record


def test_same_seed_and_actions_give_the_same_observations_rewards_and_frames(
    spec: GameSpec,
) -> None:
    first, second = _rollout(spec, seed=42), _rollout(spec, seed=42)
    assert len(first) == len(second)
    for step_first, step_second in zip(first, second, strict=True):
        for value_first, value_second in zip(step_first, step_second, strict=True):
            _assert_same(value_first, value_second)
    other = _rollout(spec, seed=43)
    assert any(
        not np.array_equal(a[0], b[0]) or not np.array_equal(a[4], b[4])
        for a, b in zip(first, other, strict=False)
    )


def test_key_map_rejects_unknown_keys_by_name(spec: GameSpec) -> None:
    key_map = spec.make_key_map()
    with pytest.raises(ValueError, match="NoSuchKey"):
        key_map(frozenset({"NoSuchKey"}))
    with pytest.raises(ValueError, match="Enter"):
        key_map(frozenset({next(iter(key_map.keys)), "Enter"}))


def test_every_key_gives_an_action_of_the_play_env(spec: GameSpec, play_env: gym.Env) -> None:
    key_map = spec.make_key_map()
    actions = [key_map(frozenset())] + [key_map(frozenset({key})) for key in sorted(key_map.keys)]
    for action in actions:
        assert play_env.action_space.contains(action)
    assert len({np.asarray(action).tobytes() for action in actions}) > 1


def test_bots_play_through_the_key_map_and_are_seedable(spec: GameSpec) -> None:
    assert spec.bots, f"{spec.name} has no scripted demonstrator"
    for bot_name, make_bot in spec.bots.items():
        runs = []
        for _ in range(2):
            env, bot, key_map = spec.make_play_env(), make_bot(), spec.make_key_map()
            observation, info = env.reset(seed=7)
            bot.reset(seed=7)
            key_map.reset()
            held_keys, rewards, infos = [], [], []
            for _ in range(BOT_STEPS):
                held = bot.held_keys(observation, info)
                assert held <= key_map.keys, f"{bot_name} holds keys a person cannot: {held}"
                held_keys.append(held)
                observation, reward, terminated, truncated, info = env.step(key_map(held))
                rewards.append(reward)
                infos.append({key: info[key] for key in spec.info_keys})
                if terminated or truncated:
                    break
            runs.append((held_keys, spec.score(rewards, infos)))
            env.close()
        assert runs[0] == runs[1]
        assert len(set(runs[0][0])) > 1, f"{bot_name} never changes the keys it holds"
