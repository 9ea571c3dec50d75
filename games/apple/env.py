"""Apple's game core, renderer and Gymnasium envs: the batched NumPy game (`_AppleGames`), its
frame (`_Renderer`), `AppleEnv`, `AppleVectorEnv` and the paper's `score`. The game's rules,
spaces and seeding are described in `games.apple`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
import numpy.typing as npt
import pygame
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from games.spec import check_render_mode

FPS = 30
DURATION_S = 30.0
EPISODE_STEPS = int(FPS * DURATION_S)
WIDTH = 256
HEIGHT = 256
SPEED = 5
"""Pixels per step along each axis."""
AVATAR_RADIUS = 10
APPLE_RADIUS = 7
PICKUP_DISTANCE = AVATAR_RADIUS + APPLE_RADIUS
"""The apple is collected when the centres are at most this far apart (the circles touch)."""
APPLE_LIFETIME_S = 2.0
APPLE_LIFETIME_STEPS = int(FPS * APPLE_LIFETIME_S)
APPLE_MARGIN = APPLE_RADIUS + 4
"""Apples spawn at least this far inside the edges."""
MIN_SPAWN_DISTANCE = 48
"""A new apple spawns at least this far from the avatar along x or y (it cannot exceed a quarter
of the spawn span, see `_AppleGames._spawn_apples`)."""
BLINK_STEPS = FPS
"""An apple blinks during its last second, so a person sees what `obs[4]` tells an agent."""

NUM_ACTIONS = 9
ACTION_DX = np.array([i % 3 - 1 for i in range(NUM_ACTIONS)], dtype=np.int32)
ACTION_DY = np.array([i // 3 - 1 for i in range(NUM_ACTIONS)], dtype=np.int32)
OBS_SIZE = 8

_BACKGROUND = (92, 160, 72)
_APPLE_COLOUR = (214, 38, 38)
_STEM_COLOUR = (96, 60, 20)
_AVATAR_COLOUR = (40, 90, 220)
_AVATAR_EDGE = (250, 250, 250)


def _splitmix64(x: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint64]:
    """One splitmix64 round (Steele, Lea, Flood 2014): a fast, well-mixed 64-bit hash."""
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def apple_hash(
    seed: npt.NDArray[np.uint64], episode: npt.NDArray[np.uint64], index: npt.NDArray[np.uint64]
) -> npt.NDArray[np.uint64]:
    """64 random bits for apple `index` of episode `episode` of seed `seed` (arrays broadcast)."""
    return _splitmix64(_splitmix64(_splitmix64(seed) + episode) + index)


class _AppleGames:
    """The state of N Apple games and their rules, stepped all at once with NumPy.

    Both `AppleEnv` (N = 1) and `AppleVectorEnv` run on this one implementation, so they cannot
    drift apart. Positions are integer pixels, so every run is exact.
    """

    _spawn_low = APPLE_MARGIN
    _spawn_span = WIDTH - 2 * APPLE_MARGIN
    assert WIDTH == HEIGHT and MIN_SPAWN_DISTANCE <= _spawn_span // 4

    def __init__(self, num_games: int) -> None:
        self.num_games = num_games
        self.seed = np.zeros(num_games, dtype=np.uint64)
        self.episode = np.zeros(num_games, dtype=np.uint64)
        self.avatar_x = np.zeros(num_games, dtype=np.int32)
        self.avatar_y = np.zeros(num_games, dtype=np.int32)
        self.apple_x = np.zeros(num_games, dtype=np.int32)
        self.apple_y = np.zeros(num_games, dtype=np.int32)
        self.apple_index = np.zeros(num_games, dtype=np.uint64)
        self.apple_time_left = np.zeros(num_games, dtype=np.int32)
        self.steps = np.zeros(num_games, dtype=np.int32)
        self.apples = np.zeros(num_games, dtype=np.int32)
        self.rewards = np.zeros(num_games, dtype=np.float32)
        self.collected = np.zeros(num_games, dtype=bool)
        self.truncated = np.zeros(num_games, dtype=bool)
        self._move = np.zeros(num_games, dtype=np.int32)
        self._offset_x = np.zeros(num_games, dtype=np.int32)
        self._offset_y = np.zeros(num_games, dtype=np.int32)
        self._respawn = np.zeros(num_games, dtype=bool)

    def start_episodes(self, games: npt.NDArray[np.intp]) -> None:
        """Put `games` at the start of their current (seed, episode)."""
        self.avatar_x[games] = WIDTH // 2
        self.avatar_y[games] = HEIGHT // 2
        self.apple_index[games] = 0
        self.steps[games] = 0
        self.apples[games] = 0
        self.rewards[games] = 0.0
        self.collected[games] = False
        self.truncated[games] = False
        self._spawn_apples(games)

    def _spawn_apples(self, games: npt.NDArray[np.intp]) -> None:
        """Place apple `apple_index` of each game in `games`, away from its avatar.

        A hashed spot within MIN_SPAWN_DISTANCE of the avatar on both axes is moved by half the
        spawn span along each axis (wrapping), which puts it far away without a second draw.
        """
        bits = apple_hash(self.seed[games], self.episode[games], self.apple_index[games])
        span = np.uint64(self._spawn_span)
        x = ((bits & np.uint64(0xFFFFFFFF)) % span).astype(np.int32)
        y = ((bits >> np.uint64(32)) % span).astype(np.int32)
        near = (np.abs(x + self._spawn_low - self.avatar_x[games]) < MIN_SPAWN_DISTANCE) & (
            np.abs(y + self._spawn_low - self.avatar_y[games]) < MIN_SPAWN_DISTANCE
        )
        half = self._spawn_span // 2
        x = np.where(near, (x + half) % self._spawn_span, x) + self._spawn_low
        y = np.where(near, (y + half) % self._spawn_span, y) + self._spawn_low
        self.apple_x[games] = x
        self.apple_y[games] = y
        self.apple_time_left[games] = APPLE_LIFETIME_STEPS

    def step(self, actions: npt.NDArray[np.integer]) -> None:
        """Advance every game by one tick; results land in `rewards`, `collected`, `truncated`."""
        move = self._move
        np.take(ACTION_DX, actions, out=move)
        move *= SPEED
        self.avatar_x += move
        np.clip(self.avatar_x, AVATAR_RADIUS, WIDTH - AVATAR_RADIUS, out=self.avatar_x)
        np.take(ACTION_DY, actions, out=move)
        move *= SPEED
        self.avatar_y += move
        np.clip(self.avatar_y, AVATAR_RADIUS, HEIGHT - AVATAR_RADIUS, out=self.avatar_y)

        offset_x, offset_y = self._offset_x, self._offset_y
        np.subtract(self.apple_x, self.avatar_x, out=offset_x)
        np.subtract(self.apple_y, self.avatar_y, out=offset_y)
        offset_x *= offset_x
        offset_y *= offset_y
        offset_x += offset_y
        np.less_equal(offset_x, PICKUP_DISTANCE * PICKUP_DISTANCE, out=self.collected)
        self.apples += self.collected
        self.rewards[:] = self.collected

        self.apple_time_left -= 1
        np.less_equal(self.apple_time_left, 0, out=self._respawn)
        self._respawn |= self.collected
        if self._respawn.any():
            games = np.flatnonzero(self._respawn)
            self.apple_index[games] += np.uint64(1)
            self._spawn_apples(games)

        self.steps += 1
        np.greater_equal(self.steps, EPISODE_STEPS, out=self.truncated)

    def write_observations(self, out: npt.NDArray[np.float32]) -> None:
        """Write the (N, 8) vector observation described in the module docstring into `out`."""
        out[:, 0] = self.avatar_x
        out[:, 1] = self.avatar_y
        out[:, 2] = self.apple_x
        out[:, 3] = self.apple_y
        out[:, 6] = out[:, 2]
        out[:, 6] -= out[:, 0]
        out[:, 7] = out[:, 3]
        out[:, 7] -= out[:, 1]
        out[:, (0, 2, 6)] *= np.float32(1.0 / WIDTH)
        out[:, (1, 3, 7)] *= np.float32(1.0 / HEIGHT)
        out[:, 4] = self.apple_time_left
        out[:, 4] *= np.float32(1.0 / APPLE_LIFETIME_STEPS)
        out[:, 5] = EPISODE_STEPS - self.steps
        out[:, 5] *= np.float32(1.0 / EPISODE_STEPS)

    def info(self, game: int) -> dict[str, Any]:
        return {
            "avatar": (int(self.avatar_x[game]), int(self.avatar_y[game])),
            "apple": (int(self.apple_x[game]), int(self.apple_y[game])),
            "apple_time_left": int(self.apple_time_left[game]),
            "apple_index": int(self.apple_index[game]),
            "apples": int(self.apples[game]),
            "collected": bool(self.collected[game]),
        }


class _Renderer:
    """Draws one game's frame with pygame (no display needed): field, apple, avatar; no HUD."""

    def __init__(self) -> None:
        self.surface = pygame.Surface((WIDTH, HEIGHT))

    def draw(self, games: _AppleGames, game: int) -> npt.NDArray[np.uint8]:
        surface = self.surface
        surface.fill(_BACKGROUND)
        time_left = int(games.apple_time_left[game])
        blink_off = time_left <= BLINK_STEPS and (time_left // 4) % 2 == 1
        if not blink_off:
            apple = (int(games.apple_x[game]), int(games.apple_y[game]))
            pygame.draw.line(
                surface, _STEM_COLOUR, apple, (apple[0] + 2, apple[1] - APPLE_RADIUS - 3), 2
            )
            pygame.draw.circle(surface, _APPLE_COLOUR, apple, APPLE_RADIUS)
        avatar = (int(games.avatar_x[game]), int(games.avatar_y[game]))
        pygame.draw.circle(surface, _AVATAR_COLOUR, avatar, AVATAR_RADIUS)
        pygame.draw.circle(surface, _AVATAR_EDGE, avatar, AVATAR_RADIUS, 2)
        # "RGBX" is a near-copy of the 32-bit surface; "RGB" converts pixel by pixel, far slower
        # (docs/benchmarks.md).
        rgbx = np.frombuffer(pygame.image.tobytes(surface, "RGBX"), dtype=np.uint8)
        return np.asarray(
            cv2.cvtColor(rgbx.reshape(HEIGHT, WIDTH, 4), cv2.COLOR_RGBA2RGB), np.uint8
        )


def _vector_observation_space() -> spaces.Box:
    low = np.zeros(OBS_SIZE, dtype=np.float32)
    low[6:] = -1.0
    return spaces.Box(low=low, high=np.ones(OBS_SIZE, dtype=np.float32), dtype=np.float32)


def _check_obs_type(obs_type: str) -> None:
    if obs_type not in ("vector", "pixels"):
        raise ValueError(f"obs_type must be 'vector' or 'pixels', got {obs_type!r}")


class AppleEnv(gym.Env[npt.NDArray[Any], np.int64]):
    """One Apple game; see the module docstring for spaces, rewards, start and end."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, render_mode: str | None = None, obs_type: str = "vector") -> None:
        check_render_mode(render_mode)
        _check_obs_type(obs_type)
        self.render_mode = render_mode
        self.obs_type = obs_type
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        if obs_type == "vector":
            self.observation_space = _vector_observation_space()
        else:
            self.observation_space = spaces.Box(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        self._games = _AppleGames(1)
        self._all = np.zeros(1, dtype=np.intp)
        self._actions = np.zeros(1, dtype=np.int64)
        self._obs = np.zeros((1, OBS_SIZE), dtype=np.float32)
        self._renderer: _Renderer | None = None
        self._seeded = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[Any], dict[str, Any]]:
        super().reset(seed=seed)
        games = self._games
        if seed is not None:
            games.seed[0] = seed % 2**64
            games.episode[0] = 0
        elif not self._seeded:
            games.seed[0] = int(self.np_random.integers(2**63))
            games.episode[0] = 0
        else:
            games.episode[0] += np.uint64(1)
        self._seeded = True
        games.start_episodes(self._all)
        return self._observation(), games.info(0)

    def step(
        self, action: int | np.integer
    ) -> tuple[npt.NDArray[Any], float, bool, bool, dict[str, Any]]:
        if not self._seeded:
            raise RuntimeError("call reset() before step()")
        if not (isinstance(action, int | np.integer) and 0 <= action < NUM_ACTIONS):
            raise ValueError(f"action must be an integer in [0, {NUM_ACTIONS}), got {action!r}")
        games = self._games
        if games.truncated[0]:
            raise RuntimeError("the episode is over (900 steps); call reset()")
        self._actions[0] = action
        games.step(self._actions)
        reward = float(games.rewards[0])
        return self._observation(), reward, False, bool(games.truncated[0]), games.info(0)

    def render(self) -> npt.NDArray[np.uint8] | None:
        if self.render_mode is None:
            return None
        return self._frame()

    def _frame(self) -> npt.NDArray[np.uint8]:
        if self._renderer is None:
            self._renderer = _Renderer()
        return self._renderer.draw(self._games, 0)

    def _observation(self) -> npt.NDArray[Any]:
        if self.obs_type == "pixels":
            return self._frame()
        self._games.write_observations(self._obs)
        return self._obs[0].copy()


class AppleVectorEnv(VectorEnv[npt.NDArray[np.float32], npt.NDArray[np.int64], npt.NDArray[Any]]):
    """N Apple games stepped at once in NumPy, equivalent to N `AppleEnv`s in a `SyncVectorEnv`.

    Game `i` of `reset(seed=s)` plays exactly as `AppleEnv` reset with seed `s + i` (a list of
    seeds gives one per game). Finished games reset on the following `step` (gymnasium's
    NEXT_STEP autoreset): that step ignores their action and returns the first observation of the
    next episode with reward 0. `options={"reset_mask": mask}` resets only the masked games.
    Vector observations only; `infos` is empty (bots and recorders use the single env).
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": FPS,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self, num_envs: int, render_mode: str | None = None, obs_type: str = "vector"
    ) -> None:
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        check_render_mode(render_mode)
        _check_obs_type(obs_type)
        if obs_type != "vector":
            raise ValueError(
                "AppleVectorEnv supports obs_type='vector' only; for pixels use "
                "gymnasium.make_vec(..., vectorization_mode='sync')"
            )
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.single_action_space = spaces.Discrete(NUM_ACTIONS)
        self.single_observation_space = _vector_observation_space()
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._games = _AppleGames(num_envs)
        self._obs = np.zeros((num_envs, OBS_SIZE), dtype=np.float32)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._terminated = np.zeros(num_envs, dtype=bool)
        self._seeded = False
        self._renderer: _Renderer | None = None

    def reset(
        self,
        *,
        seed: int | Sequence[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        seeds = None if seed is None else self._seeds_from(seed)
        super().reset(seed=int(seed) if isinstance(seed, int | np.integer) else None)
        games = self._games
        reset_mask = (options or {}).get("reset_mask")
        if reset_mask is None:
            selected = np.arange(self.num_envs)
        else:
            mask = np.asarray(reset_mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                    f"got {mask.dtype} {mask.shape}"
                )
            selected = np.flatnonzero(mask)
        if seeds is not None:
            games.seed[selected] = seeds[selected]
            games.episode[selected] = 0
        elif not self._seeded:
            games.seed[:] = self.np_random.integers(2**63, size=self.num_envs, dtype=np.int64)
            games.episode[:] = 0
        else:
            games.episode[selected] += np.uint64(1)
        self._seeded = True
        games.start_episodes(selected)
        self._autoreset[selected] = False
        games.write_observations(self._obs)
        return self._obs.copy(), {}

    def _seeds_from(self, seed: int | Sequence[int]) -> npt.NDArray[np.uint64]:
        if isinstance(seed, int | np.integer):
            if seed < 0:
                raise ValueError(f"seed must be a non-negative integer, got {seed}")
            return np.arange(self.num_envs, dtype=np.uint64) + np.uint64(int(seed) % 2**64)
        if len(seed) != self.num_envs:
            raise ValueError(f"expected {self.num_envs} seeds, got {len(seed)}")
        if any(s is None or not isinstance(s, int | np.integer) or s < 0 for s in seed):
            raise ValueError("every seed in the list must be a non-negative integer")
        return np.array([int(s) % 2**64 for s in seed], dtype=np.uint64)

    def step(
        self, actions: npt.ArrayLike
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
        dict[str, Any],
    ]:
        if not self._seeded:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or actions.dtype.kind not in "iu":
            raise ValueError(
                f"actions must be an integer array of shape ({self.num_envs},), "
                f"got {actions.dtype} {actions.shape}"
            )
        if actions.min() < 0 or actions.max() >= NUM_ACTIONS:
            raise ValueError(f"actions must lie in [0, {NUM_ACTIONS})")
        games = self._games
        games.step(actions)
        if self._autoreset.any():
            finished = np.flatnonzero(self._autoreset)
            games.episode[finished] += np.uint64(1)
            games.start_episodes(finished)
        np.copyto(self._autoreset, games.truncated)
        games.write_observations(self._obs)
        return (
            self._obs.copy(),
            games.rewards.copy(),
            self._terminated.copy(),
            games.truncated.copy(),
            {},
        )

    def render(self) -> tuple[npt.NDArray[np.uint8], ...] | None:
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = _Renderer()
        return tuple(self._renderer.draw(self._games, i) for i in range(self.num_envs))


def score(rewards: Sequence[float], infos: Sequence[Mapping[str, Any]]) -> float:
    """The paper's Apple score: the number of apples collected in the episode."""
    return float(sum(1 for reward in rewards if reward > 0))
