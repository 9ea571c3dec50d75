"""Demonstrations from a game's scripted bot, the stand-in for human demos in reproductions.

The bot plays exactly as a person does: it sees what the env returns, answers with the keys it
holds, and the game's key map turns the keys into the action (`games.GameSpec.make_key_map`).
The result has the arrays the student trains on (what was seen before each action, the action)
and, per episode, the rewards and info entries the game's `score` needs, so the demonstrator's
score row comes from the same recorded episodes (`agents.evaluate.summarize_episodes`).

Example (the paper's 16,000 Apple frames)::

    demos = play_bot(games.GAMES["apple"], "humanlike", num_frames=16_000)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from games import GameSpec


@dataclass
class Demos:
    observations: np.ndarray
    """(frames, *observation shape): what the player saw before each action."""
    actions: np.ndarray
    """(frames,): the action the key map made of the held keys."""
    episode_of_frame: np.ndarray
    """(frames,): index into the episode lists below."""
    episode_ids: list[str]
    episode_rewards: list[np.ndarray]
    episode_infos: list[list[dict[str, Any]]]
    """Per step, only the entries named in `GameSpec.info_keys`."""
    episode_complete: list[bool]
    """False for an episode cut short by the frame budget."""
    episode_terminated: list[bool]
    """True for an episode the env terminated (rather than truncated at its time limit)."""

    def complete_episodes(self) -> tuple[list[np.ndarray], list[list[dict[str, Any]]]]:
        """Rewards and infos of the episodes that ran to their end, for scoring."""
        kept = [i for i, complete in enumerate(self.episode_complete) if complete]
        return [self.episode_rewards[i] for i in kept], [self.episode_infos[i] for i in kept]


def play_bot(
    game: GameSpec,
    bot_name: str,
    *,
    num_frames: int | None = None,
    num_episodes: int | None = None,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    make_env: Callable[[], gym.Env] | None = None,
) -> Demos:
    """Let the bot play `num_frames` steps (the last episode may be cut short) or
    `num_episodes` whole episodes, whichever is given, on `gym.make(game.env_id, **env_kwargs)`
    or on the env `make_env()` returns (e.g. `game.make_play_env`, the env people play)."""
    if (num_frames is None) == (num_episodes is None):
        raise ValueError("give exactly one of num_frames and num_episodes")
    if (num_frames or num_episodes or 0) <= 0:
        raise ValueError("num_frames / num_episodes must be positive")
    if bot_name not in game.bots:
        raise ValueError(f"{game.name} has no bot {bot_name!r}; it has {sorted(game.bots)}")
    if make_env is not None and env_kwargs:
        raise ValueError("give env_kwargs or make_env, not both")
    env = make_env() if make_env is not None else gym.make(game.env_id, **dict(env_kwargs or {}))
    bot, key_map = game.bots[bot_name](), game.make_key_map()
    observations: list[np.ndarray] = []
    actions: list[Any] = []
    episode_of_frame: list[int] = []
    demos = Demos(np.empty(0), np.empty(0), np.empty(0), [], [], [], [], [])

    def budget_left() -> bool:
        if num_frames is not None:
            return len(actions) < num_frames
        return len(demos.episode_ids) < num_episodes

    episode = 0
    while budget_left():
        observation, info = env.reset(seed=seed if episode == 0 else None)
        bot.reset(seed=seed + episode)
        key_map.reset()
        rewards: list[float] = []
        infos: list[dict[str, Any]] = []
        done = terminated = False
        while not done and (num_frames is None or len(actions) < num_frames):
            action = key_map(bot.held_keys(observation, info))
            observations.append(observation)
            actions.append(action)
            episode_of_frame.append(episode)
            observation, reward, terminated, truncated, info = env.step(action)
            rewards.append(float(reward))
            infos.append({key: info[key] for key in game.info_keys if key in info})
            done = terminated or truncated
        demos.episode_ids.append(f"{game.name}-{bot_name}-seed{seed}-episode{episode}")
        demos.episode_rewards.append(np.asarray(rewards, dtype=np.float64))
        demos.episode_infos.append(infos)
        demos.episode_complete.append(done)
        demos.episode_terminated.append(bool(terminated))
        episode += 1
    env.close()
    demos.observations = np.stack(observations)
    demos.actions = np.asarray(actions)
    demos.episode_of_frame = np.asarray(episode_of_frame)
    return demos
