"""The racer's Gymnasium API: `RacerEnv` (one car), `RacerVectorEnv` (N cars in one NumPy
batch) and `score`, the paper's metric; spaces, rewards and infos are described in `games.racer`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from games.racer.dynamics import (
    EPISODE_STEPS,
    FPS,
    Cars,
    observation_space,
)
from games.racer.render import Renderer
from games.spec import check_render_mode

SCORE_WINDOW_STEPS = 5 * FPS


class RacerEnv(gym.Env[np.ndarray, np.ndarray]):
    """One car on the circuit (see `games.racer`); the batched core with N = 1."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, render_mode: str | None = None, nearest_obstacles: int = 0) -> None:
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.observation_space = observation_space(nearest_obstacles)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._cars = Cars(1, nearest_obstacles)
        self._renderer: Renderer | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._cars.reset(np.array([0]), [self.np_random])
        return self._cars.observe()[0], self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        actions = np.asarray(action, dtype=np.float64)
        if actions.shape != (2,) or not np.all(np.isfinite(actions)):
            raise ValueError(f"action must be 2 finite numbers [steering, pedal], got {action!r}")
        reward = self._cars.step(actions[None, :])
        return (
            self._cars.observe()[0],
            float(reward[0]),
            False,
            bool(self._cars.truncated()[0]),
            self._info(),
        )

    def _info(self) -> dict[str, Any]:
        cars = self._cars
        return {
            "incident": bool(cars.crashed[0] or cars.off_track[0]),
            "crashed": bool(cars.crashed[0]),
            "off_track": bool(cars.off_track[0]),
            "distance": float(cars.distance[0]),
            "obstacles": cars.obstacles_ahead()[0],
        }

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("RacerEnv.render() called without a render_mode; nothing to draw.")
            return None
        if self._renderer is None:
            self._renderer = Renderer()
        return self._renderer.draw(self._cars, 0)

    def close(self) -> None:
        self._renderer = None


class RacerVectorEnv(VectorEnv):
    """N cars stepped at once by the NumPy core, autoresetting in next-step mode.

    Car i of `reset(seed=s)` draws its episodes from the generator seeded with s + i, exactly as
    `gymnasium.vector.SyncVectorEnv` seeds its i-th `RacerEnv`, so the two give the same
    trajectories for the same seeds and actions.
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": FPS,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "staggered_reset": True,
    }

    def __init__(
        self, num_envs: int, render_mode: str | None = None, nearest_obstacles: int = 0
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.single_observation_space = observation_space(nearest_obstacles)
        self.single_action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._cars = Cars(num_envs, nearest_obstacles)
        self._generators = [seeding.np_random()[0] for _ in range(num_envs)]
        self._needs_reset = np.zeros(num_envs, bool)
        self._renderer: Renderer | None = None

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None:
            seeds: Sequence[int | None] = [None] * self.num_envs
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = [None if car_seed is None else int(car_seed) for car_seed in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
        options = options or {}
        unknown = set(options) - {"stagger"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; the racer knows 'stagger'")
        self._generators = [seeding.np_random(car_seed)[0] for car_seed in seeds]
        self._cars.reset(np.arange(self.num_envs), self._generators)
        if options.get("stagger"):
            # The clock, not the place: each car still starts on the start line.
            self._cars.steps[:] = np.arange(self.num_envs) * EPISODE_STEPS // self.num_envs
        self._needs_reset[:] = False
        return self._cars.observe(), self._infos()

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, 2) or not np.all(np.isfinite(actions)):
            raise ValueError(
                f"actions must be finite with shape ({self.num_envs}, 2), got {actions.shape}"
            )
        cars = self._cars
        rewards = cars.step(actions)
        truncations = cars.truncated()
        restarting = self._needs_reset
        if restarting.any():
            restarted = np.flatnonzero(restarting)
            cars.reset(restarted, [self._generators[car] for car in restarted])
            rewards[restarted] = 0.0
            truncations[restarted] = False
        self._needs_reset = truncations.copy()
        return (
            cars.observe(),
            rewards,
            np.zeros(self.num_envs, bool),
            truncations,
            self._infos(),
        )

    def _infos(self) -> dict[str, Any]:
        cars = self._cars
        infos: dict[str, Any] = {
            "incident": cars.crashed | cars.off_track,
            "crashed": cars.crashed.copy(),
            "off_track": cars.off_track.copy(),
            "distance": cars.distance.copy(),
            "obstacles": cars.obstacles_ahead(),
        }
        everyone = np.ones(self.num_envs, bool)
        infos.update({f"_{key}": everyone for key in list(infos)})
        return infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = Renderer()
        return tuple(self._renderer.draw(self._cars, car) for car in range(self.num_envs))


def score(rewards: Sequence[float], infos: Sequence[Mapping[str, Any]]) -> float:
    """The paper's TORCS score: mean distance (m) raced per 5 s window, 0 for a window with an
    incident (a crash or leaving the track); a trailing partial window is dropped."""
    if len(rewards) != len(infos):
        raise ValueError(f"got {len(rewards)} rewards but {len(infos)} infos")
    windows = len(rewards) // SCORE_WINDOW_STEPS
    if windows == 0:
        return 0.0
    used = windows * SCORE_WINDOW_STEPS
    distance = np.asarray(rewards[:used], np.float64).reshape(windows, SCORE_WINDOW_STEPS)
    incident = np.array([bool(info["incident"]) for info in infos[:used]]).reshape(
        windows, SCORE_WINDOW_STEPS
    )
    return float(np.where(incident.any(axis=1), 0.0, distance.sum(axis=1)).mean())
