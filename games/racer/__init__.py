"""Racer: a top-down circuit race against the clock, the project's stand-in for TORCS.

A car drives laps of a closed circuit (`games.racer_track`: 1,277 m, 12 m wide, eleven distinct
turns) on which eight stationary cars stand as obstacles, as the paper's stationary TORCS bots did.
Distances are metres, speeds metres per second, the world frame is the screen's (x east, y south),
so angles grow clockwise and a positive lateral offset is to the right of the direction of travel.

## Action space

`Box(-1, 1, (2,), float32)`: `[steering, pedal]`. Steering −1 is full lock to the left and +1 full
lock to the right (TORCS counts the other way round). The steering lock shrinks with speed,
`0.55 rad / (1 + (u / 20 m/s)²)`. Pedal > 0 is throttle (10 m/s² at rest, fading to nothing at
50 m/s), pedal < 0 brakes (15 m/s²) and, once the car is (nearly) stopped, reverses (4 m/s², at
most 6 m/s). Values outside [−1, 1] are clipped; a non-finite value raises `ValueError`.

## Vehicle dynamics

A kinematic bicycle (wheelbase 2.6 m) whose yaw rate follows the steering with a 0.1 s lag and is
capped at 1.3 times what the tyres' grip allows, so steering too hard at speed makes the car slide:
the velocity's sideways component is removed by at most the grip per step (12 m/s² on the track,
5 m/s² on grass), the rest is drift. Drag is 0.05/s on the track, 0.6/s on grass (top speed 40 m/s
on the track, about 12 m/s on grass). The car cannot leave the world rectangle (grass 60 m around
the circuit).

## Observation space

`Box(float32, (65,))`, every feature normalised (bounds in `observation_space`):

- 0: angle between the car's heading and the track axis, positive clockwise; / π, in [−1, 1].
- 1–19: track-edge range finders at −90, −75, −60, −45, −30, −20, −15, −10, −5, 0, 5, 10, 15,
  20, 30, 45, 60, 75, 90° from the heading (negative = left), as in TORCS: distance to the track
  edge / 200 m, in [0, 1]; all −1 while the car is off the track.
- 20: lateral track position, 0 on the centreline, ±1 on the edges, positive to the right;
  / 6 m, clipped to [−2, 2].
- 21: speed along the track axis / 50 m/s, in [−1, 1].
- 22: speed across the track axis (positive to the right) / 50 m/s, in [−1, 1].
- 23: yaw rate (positive clockwise) / 4 rad/s, clipped to [−1, 1].
- 24–59: obstacle sensors: the distance to the nearest stationary car's centre in each 10°
  sector around the heading, sector k covering [−180 + 10k, −170 + 10k)°, / 200 m, in [0, 1];
  1 when there is none within range.
- 60: speed along the car's heading (TORCS' speedX) / 50 m/s, in [−1, 1].
- 61: sideways slip speed in the car's frame (TORCS' speedY), positive right, / 50 m/s.
- 62, 63, 64: track curvature at the car, 20 m and 60 m ahead along the centreline, positive
  for a right-hand turn; × 10 m, clipped to [−1, 1] (a 10 m radius reads 1).

`nearest_obstacles=K` (an env kwarg, 0 by default) appends 2·K features, the K nearest
stationary cars from 6 m behind to 200 m ahead along the track, nearest first, as the scripted
drivers and a person on the screen see them: the arc distance ahead / 200 m (in [0, 1], 1 for
none) and the obstacle's lateral offset from the car / 6 m (clipped to [−2, 2], 0 for none). The
36 sectors above are TORCS' and place a car 30 m ahead only within ±2.6 m sideways, too coarse to
choose a side to pass on; these features say it as a person sees it. The default keeps
Gym-TORCS' 65 features.

Range finders are read from a table precomputed by sphere tracing the track's distance field
(`games.racer_track`); obstacle sensors bin the obstacles' relative positions per sector.

## Rewards

The distance raced along the centreline during the step, in metres: the change of the car's arc
length, counted only while the car is on the track at both ends of the step (off the track a step
earns at most 0, so cutting across the grass does not pay), and bounded to ±3.33 m (twice 50 m/s
times the step) so that no projection jump can be rewarded. `info["distance"]` is the sum.

## Crashes and leaving the track

Nothing ends the episode early: as in TORCS the driver carries on. A crash is an overlap of the
car with a stationary car (each car is two discs of radius 0.95 m, 2.4 m apart): the car is put
back where it was before the step, pushed 1.5 m away from the obstacle and stopped dead. The car
is off the track when its centre is more than 6 m from the centreline; it can drive back. On a
step where either happens, `info["incident"]` is True (`info["crashed"]` and `info["off_track"]`
say which).

## Info

`incident`, `crashed`, `off_track` (bool, this step), `distance` (metres raced this episode) and
`obstacles`: a (8, 2) float32 array of each stationary car's arc distance ahead of the car
(wrapped to ±half a lap) and lateral offset from the centreline, in metres, what a person sees on
the screen and what the scripted drivers steer by. The batched env returns the same keys as
arrays with Gymnasium's `_key` masks.

## Score

`score(rewards, infos)` is the paper's metric: the episode is cut into 5 s windows (150 steps; a
trailing partial window is dropped), a window scores the distance raced in it, or 0 if any step in
it had an incident, and the score is the windows' average, in metres per 5 s.

## Start, end, control rate

The car starts at rest on the start line, on the centreline, heading along the track. The
obstacles' places are drawn from the episode's seed: one per eighth of the lap after the first
80 m, at a random lateral offset within ±4 m and a small random yaw. The env steps at 30 Hz
(`metadata["render_fps"]`, the rate people play at and agents act at) and truncates after 60 s of
game time (1,800 steps); it never terminates.

## Rendering and controls

`render()` returns a 320×240 RGB frame of a top-down camera that follows the car, north up, looking
ahead along its velocity (3 pixels per metre), with no text. `RacerKeyMap` turns held arrow keys
(or WASD) into smoothly ramped analog values: steering moves toward ±1 at 4/s while a key is held
and back toward 0 at 6/s when released; the pedal moves toward +1 at 3/s (ArrowUp), toward −1 at
6/s (ArrowDown), and back toward 0 at 5/s when released. Gamepad axes `[steering, pedal]` are used
as they are.

## Batched version

`RacerVectorEnv` steps N cars at once with the same NumPy code (`RacerEnv` is that code with
N = 1), registered as the `vector_entry_point` of `humanlike/Racer-v0`; it autoresets in
Gymnasium's next-step mode.

Since the racer never terminates, cars reset together stay at the same moment of their episodes
for ever: every batch of a few hundred steps then comes from the same part of the lap.
`reset(options={"stagger": True})` spreads them: car i's first episode starts with its clock at
i/N of the 60 s (it starts on the start line as usual, and that episode is truncated early), so
from the first truncations on the N cars are at evenly spaced moments of their episodes. Trainers
ask for it (`metadata["staggered_reset"]` says the env offers it); scoring never does.

The vehicle model, sensors and bots are written here by hand: no maintained library offers a
TORCS-like driving env in pure NumPy.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pygame
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from games.racer_track import HALF_WIDTH_M, RANGE_MAX_M, SAMPLE_SPACING_M, Track, load_track
from games.spec import ARROW_KEYS, GameSpec, check_render_mode, register_game

FPS = 30
STEP_S = 1.0 / FPS
DURATION_S = 60.0
EPISODE_STEPS = int(round(DURATION_S * FPS))
SCORE_WINDOW_STEPS = 5 * FPS

WHEELBASE_M = 2.6
CAR_LENGTH_M = 4.4
CAR_WIDTH_M = 1.9
COLLISION_DISC_OFFSET_M = 1.2
"""Each car collides as two discs this far ahead of and behind its centre: 4.3 m by 1.9 m."""
COLLISION_DISC_RADIUS_M = 0.95
ENGINE_ACCEL = 10.0
ENGINE_FADE_SPEED = 50.0
BRAKE_DECEL = 15.0
REVERSE_ACCEL = 4.0
REVERSE_MAX_SPEED = 6.0
DRAG_TRACK = 0.05
DRAG_GRASS = 0.6
GRIP_TRACK = 12.0
GRIP_GRASS = 5.0
YAW_GRIP_MARGIN = 1.3
YAW_LAG_S = 0.1
STEER_MAX_RAD = 0.55
STEER_FADE_SPEED = 20.0
CRASH_PUSH_M = 1.5
MAX_PROGRESS_M = 2 * ENGINE_FADE_SPEED * STEP_S

OBSTACLE_COUNT = 8
OBSTACLE_START_CLEAR_M = 80.0
OBSTACLE_LATERAL_MAX_M = 4.0
OBSTACLE_YAW_MAX_RAD = 0.15

SPEED_SCALE = 50.0
YAW_RATE_SCALE = 4.0
CURVATURE_SCALE = 10.0
CURVATURE_AHEAD_M = (0.0, 20.0, 60.0)
TRACK_POSITION_LIMIT = 2.0
RANGE_FINDER_ANGLES_DEG = np.array(
    [-90, -75, -60, -45, -30, -20, -15, -10, -5, 0, 5, 10, 15, 20, 30, 45, 60, 75, 90], float
)
OBSTACLE_SECTORS = 36

# The observation's layout (the module docstring says what each entry means and how it is
# scaled); `observation_space`, `_Cars.observe` and `RacerDriver` all read it from here.
OBS_ANGLE = 0
OBS_EDGE_RANGES = slice(1, 20)
"""The 19 range finders, in the order of `RANGE_FINDER_ANGLES_DEG`."""
OBS_RANGE_AHEAD = OBS_EDGE_RANGES.start + RANGE_FINDER_ANGLES_DEG.tolist().index(0)
"""The range finder that looks straight ahead."""
OBS_TRACK_POSITION = 20
OBS_SPEED_ALONG_TRACK = 21
OBS_SPEED_ACROSS_TRACK = 22
OBS_YAW_RATE = 23
OBS_OBSTACLE_SECTORS = slice(24, 60)
OBS_SPEED_FORWARD = 60
OBS_SPEED_SIDEWAYS = 61
OBS_CURVATURE = slice(62, 65)
"""Curvature at each of `CURVATURE_AHEAD_M`."""
OBSERVATION_SIZE = 65
"""Features without `nearest_obstacles`; each nearest obstacle adds 2."""
OBS_NEAREST_AHEAD = slice(OBSERVATION_SIZE, None, 2)
"""Each nearest obstacle's arc distance ahead, nearest first (as many as `nearest_obstacles`)."""
OBS_NEAREST_SIDE = slice(OBSERVATION_SIZE + 1, None, 2)
"""Each nearest obstacle's lateral offset from the car, in the order of `OBS_NEAREST_AHEAD`."""
assert len(range(*OBS_EDGE_RANGES.indices(OBSERVATION_SIZE))) == len(RANGE_FINDER_ANGLES_DEG)
assert len(range(*OBS_OBSTACLE_SECTORS.indices(OBSERVATION_SIZE))) == OBSTACLE_SECTORS
assert len(range(*OBS_CURVATURE.indices(OBSERVATION_SIZE))) == len(CURVATURE_AHEAD_M)
NEAREST_OBSTACLE_BEHIND_M = 6.0
"""An obstacle this far behind the car's centre still overlaps it and still counts as near."""

FRAME_WIDTH = 320
FRAME_HEIGHT = 240
PIXELS_PER_M = 3.0
CAMERA_LOOK_AHEAD_S = 0.6

KEY_STEER_RAMP = 4.0
KEY_STEER_RETURN = 6.0
KEY_THROTTLE_RAMP = 3.0
KEY_BRAKE_RAMP = 6.0
KEY_PEDAL_RETURN = 5.0


def observation_space(nearest_obstacles: int = 0) -> spaces.Box:
    """One car's observation space, with `nearest_obstacles` obstacles' features appended."""
    if not 0 <= nearest_obstacles <= OBSTACLE_COUNT:
        raise ValueError(
            f"nearest_obstacles must be in [0, {OBSTACLE_COUNT}] (the racer has "
            f"{OBSTACLE_COUNT} stationary cars), got {nearest_obstacles}"
        )
    size = OBSERVATION_SIZE + 2 * nearest_obstacles
    low = np.zeros(size, np.float32)
    high = np.ones(size, np.float32)
    low[OBS_ANGLE] = -1.0
    low[OBS_EDGE_RANGES] = -1.0
    low[OBS_TRACK_POSITION], high[OBS_TRACK_POSITION] = -TRACK_POSITION_LIMIT, TRACK_POSITION_LIMIT
    for entry in (OBS_SPEED_ALONG_TRACK, OBS_SPEED_ACROSS_TRACK, OBS_YAW_RATE):
        low[entry] = -1.0
    low[OBS_SPEED_FORWARD] = low[OBS_SPEED_SIDEWAYS] = -1.0
    low[OBS_CURVATURE] = -1.0
    low[OBS_NEAREST_SIDE] = -TRACK_POSITION_LIMIT
    high[OBS_NEAREST_SIDE] = TRACK_POSITION_LIMIT
    return spaces.Box(low, high, dtype=np.float32)


def _wrap_angle(angle: np.ndarray) -> np.ndarray:
    return np.mod(angle + np.pi, 2 * np.pi) - np.pi


class _Cars:
    """The state of N independent races and the NumPy code that steps them all at once."""

    def __init__(self, num_cars: int, nearest_obstacles: int = 0) -> None:
        self.track: Track = load_track()
        self.num_cars = num_cars
        self.nearest_obstacles = nearest_obstacles
        n = num_cars
        self.x = np.zeros(n)
        self.y = np.zeros(n)
        self.heading = np.zeros(n)
        self.velocity_x = np.zeros(n)
        self.velocity_y = np.zeros(n)
        self.yaw_rate = np.zeros(n)
        self.arc = np.zeros(n)
        self.lateral = np.zeros(n)
        self.sample = np.zeros(n, np.int64)
        self.distance = np.zeros(n)
        self.steps = np.zeros(n, np.int64)
        self.obstacle_x = np.zeros((n, OBSTACLE_COUNT))
        self.obstacle_y = np.zeros((n, OBSTACLE_COUNT))
        self.obstacle_heading = np.zeros((n, OBSTACLE_COUNT))
        self.obstacle_arc = np.zeros((n, OBSTACLE_COUNT))
        self.obstacle_lateral = np.zeros((n, OBSTACLE_COUNT))
        self._obstacle_discs = self._discs(self.obstacle_x, self.obstacle_y, self.obstacle_heading)
        self.crashed = np.zeros(n, bool)
        self.off_track = np.zeros(n, bool)
        self._rows = np.arange(n)
        self._ray_offsets = np.deg2rad(RANGE_FINDER_ANGLES_DEG)[None, :]

    def reset(self, cars: np.ndarray, generators: Sequence[np.random.Generator]) -> None:
        """Put `cars` on the start line and place their obstacles from their own generators."""
        track = self.track
        self.x[cars] = track.centre[0, 0]
        self.y[cars] = track.centre[0, 1]
        self.heading[cars] = track.heading[0]
        for state in (self.velocity_x, self.velocity_y, self.yaw_rate, self.distance):
            state[cars] = 0.0
        self.arc[cars], self.lateral[cars], self.sample[cars] = 0.0, 0.0, 0
        self.steps[cars] = 0
        self.crashed[cars] = False
        self.off_track[cars] = False
        spacing = (track.length - OBSTACLE_START_CLEAR_M - 20.0) / OBSTACLE_COUNT
        for car, generator in zip(np.atleast_1d(cars), generators, strict=True):
            slot = np.arange(OBSTACLE_COUNT) + generator.uniform(0.15, 0.85, OBSTACLE_COUNT)
            arc = OBSTACLE_START_CLEAR_M + spacing * slot
            lateral = generator.uniform(
                -OBSTACLE_LATERAL_MAX_M, OBSTACLE_LATERAL_MAX_M, OBSTACLE_COUNT
            )
            yaw = generator.uniform(-OBSTACLE_YAW_MAX_RAD, OBSTACLE_YAW_MAX_RAD, OBSTACLE_COUNT)
            sample = np.rint(arc / SAMPLE_SPACING_M).astype(np.int64) % track.samples
            self.obstacle_arc[car] = sample * SAMPLE_SPACING_M
            self.obstacle_lateral[car] = lateral
            self.obstacle_x[car] = track.centre[sample, 0] + lateral * track.normal[sample, 0]
            self.obstacle_y[car] = track.centre[sample, 1] + lateral * track.normal[sample, 1]
            self.obstacle_heading[car] = track.heading[sample] + yaw
        self._obstacle_discs = self._discs(self.obstacle_x, self.obstacle_y, self.obstacle_heading)

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Advance every car by one step under `actions` (N, 2); returns the rewards (N,)."""
        steering = np.clip(actions[:, 0], -1.0, 1.0)
        pedal = np.clip(actions[:, 1], -1.0, 1.0)
        throttle = np.maximum(pedal, 0.0)
        brake = np.maximum(-pedal, 0.0)
        on_track = ~self.off_track
        drag = np.where(on_track, DRAG_TRACK, DRAG_GRASS)
        grip = np.where(on_track, GRIP_TRACK, GRIP_GRASS)

        cos_heading, sin_heading, forward, sideways = self._velocity_in_car_frame()

        rolling_forward = forward > 0.5
        engine = throttle * ENGINE_ACCEL * (1.0 - np.maximum(forward, 0.0) / ENGINE_FADE_SPEED)
        braking = np.where(rolling_forward, -BRAKE_DECEL, -REVERSE_ACCEL) * brake
        new_forward = forward + (engine + braking - drag * forward) * STEP_S
        # Braking from speed stops the car at 0; braking from (nearly) standing still reverses.
        new_forward = np.where(
            rolling_forward & (brake > 0), np.maximum(new_forward, 0.0), new_forward
        )
        new_forward = np.maximum(new_forward, -REVERSE_MAX_SPEED)
        grip_step = grip * STEP_S
        new_sideways = sideways - np.clip(sideways, -grip_step, grip_step)

        steer_angle = steering * STEER_MAX_RAD / (1.0 + (forward / STEER_FADE_SPEED) ** 2)
        wanted_yaw_rate = forward * np.tan(steer_angle) / WHEELBASE_M
        yaw_limit = YAW_GRIP_MARGIN * grip / np.maximum(np.abs(forward), 1.0)
        wanted_yaw_rate = np.clip(wanted_yaw_rate, -yaw_limit, yaw_limit)
        self.yaw_rate += (wanted_yaw_rate - self.yaw_rate) * (1.0 - math.exp(-STEP_S / YAW_LAG_S))

        previous_x, previous_y = self.x.copy(), self.y.copy()
        self.velocity_x = new_forward * cos_heading - new_sideways * sin_heading
        self.velocity_y = new_forward * sin_heading + new_sideways * cos_heading
        track = self.track
        world_max = track.world_min + track.world_size
        self.x = np.clip(self.x + self.velocity_x * STEP_S, track.world_min[0], world_max[0])
        self.y = np.clip(self.y + self.velocity_y * STEP_S, track.world_min[1], world_max[1])
        self.heading = _wrap_angle(self.heading + self.yaw_rate * STEP_S)

        self._resolve_crashes(previous_x, previous_y)

        previous_arc = self.arc
        self.arc, self.lateral, self.sample = track.project(self.x, self.y)
        progress = np.mod(self.arc - previous_arc + track.length / 2, track.length)
        progress = np.clip(progress - track.length / 2, -MAX_PROGRESS_M, MAX_PROGRESS_M)
        now_off_track = np.abs(self.lateral) > HALF_WIDTH_M
        reward = np.where(on_track & ~now_off_track, progress, np.minimum(progress, 0.0))
        self.off_track = now_off_track
        self.distance += reward
        self.steps += 1
        return reward

    def _velocity_in_car_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """cos and sin of the heading, and the velocity along the heading and to its right."""
        cos_heading = np.cos(self.heading)
        sin_heading = np.sin(self.heading)
        forward = self.velocity_x * cos_heading + self.velocity_y * sin_heading
        sideways = -self.velocity_x * sin_heading + self.velocity_y * cos_heading
        return cos_heading, sin_heading, forward, sideways

    def _resolve_crashes(self, previous_x: np.ndarray, previous_y: np.ndarray) -> None:
        car_discs = self._discs(self.x[:, None], self.y[:, None], self.heading[:, None])
        reach = (2 * COLLISION_DISC_RADIUS_M) ** 2
        overlap = np.zeros(self.obstacle_x.shape, bool)
        for car_x, car_y in car_discs:
            for obstacle_x, obstacle_y in self._obstacle_discs:
                overlap |= (car_x - obstacle_x) ** 2 + (car_y - obstacle_y) ** 2 < reach
        self.crashed = np.any(overlap, axis=1)
        if not self.crashed.any():
            return
        cars = np.flatnonzero(self.crashed)
        hit = overlap[cars].argmax(axis=1)
        away_x = previous_x[cars] - self.obstacle_x[cars, hit]
        away_y = previous_y[cars] - self.obstacle_y[cars, hit]
        norm = np.maximum(np.hypot(away_x, away_y), 1e-6)
        self.x[cars] = previous_x[cars] + CRASH_PUSH_M * away_x / norm
        self.y[cars] = previous_y[cars] + CRASH_PUSH_M * away_y / norm
        self.velocity_x[cars] = 0.0
        self.velocity_y[cars] = 0.0
        self.yaw_rate[cars] = 0.0

    @staticmethod
    def _discs(
        x: np.ndarray, y: np.ndarray, heading: np.ndarray
    ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        offset_x = COLLISION_DISC_OFFSET_M * np.cos(heading)
        offset_y = COLLISION_DISC_OFFSET_M * np.sin(heading)
        return (x + offset_x, y + offset_y), (x - offset_x, y - offset_y)

    def observe(self) -> np.ndarray:
        """The (N, 65 + 2K) float32 observations of the current state, K the nearest obstacles
        (see the module docstring)."""
        track = self.track
        n = self.num_cars
        observation = np.empty((n, OBSERVATION_SIZE + 2 * self.nearest_obstacles), np.float32)
        track_heading = track.heading[self.sample]
        relative_heading = _wrap_angle(self.heading - track_heading)
        observation[:, OBS_ANGLE] = relative_heading / np.pi

        on_track = ~self.off_track
        ranges = np.full((n, len(RANGE_FINDER_ANGLES_DEG)), -1.0)
        if on_track.any():
            cars = np.flatnonzero(on_track)
            rays = relative_heading[cars, None] + self._ray_offsets
            ranges[cars] = track.edge_ranges(self.arc[cars], self.lateral[cars], rays) / RANGE_MAX_M
        observation[:, OBS_EDGE_RANGES] = ranges
        observation[:, OBS_TRACK_POSITION] = np.clip(
            self.lateral / HALF_WIDTH_M, -TRACK_POSITION_LIMIT, TRACK_POSITION_LIMIT
        )
        tangent = track.tangent[self.sample]
        normal = track.normal[self.sample]
        along_track = self.velocity_x * tangent[:, 0] + self.velocity_y * tangent[:, 1]
        across_track = self.velocity_x * normal[:, 0] + self.velocity_y * normal[:, 1]
        observation[:, OBS_SPEED_ALONG_TRACK] = np.clip(along_track / SPEED_SCALE, -1.0, 1.0)
        observation[:, OBS_SPEED_ACROSS_TRACK] = np.clip(across_track / SPEED_SCALE, -1.0, 1.0)
        observation[:, OBS_YAW_RATE] = np.clip(self.yaw_rate / YAW_RATE_SCALE, -1.0, 1.0)
        observation[:, OBS_OBSTACLE_SECTORS] = self._obstacle_sensors()
        _, _, forward, sideways = self._velocity_in_car_frame()
        observation[:, OBS_SPEED_FORWARD] = np.clip(forward / SPEED_SCALE, -1.0, 1.0)
        observation[:, OBS_SPEED_SIDEWAYS] = np.clip(sideways / SPEED_SCALE, -1.0, 1.0)
        curvature_columns = range(*OBS_CURVATURE.indices(OBSERVATION_SIZE))
        for column, ahead_m in zip(curvature_columns, CURVATURE_AHEAD_M, strict=True):
            ahead = (self.sample + int(ahead_m / SAMPLE_SPACING_M)) % track.samples
            observation[:, column] = np.clip(track.curvature[ahead] * CURVATURE_SCALE, -1.0, 1.0)
        if self.nearest_obstacles:
            observation[:, OBSERVATION_SIZE:] = self._nearest_obstacles()
        return observation

    def _nearest_obstacles(self) -> np.ndarray:
        """(N, 2K): the K nearest obstacles ahead, (arc distance / range, lateral offset from the
        car / half width) each, nearest first; (1, 0) for each one missing."""
        obstacles = self.obstacles_ahead()
        ahead = obstacles[..., 0]
        near = (ahead > -NEAREST_OBSTACLE_BEHIND_M) & (ahead < RANGE_MAX_M)
        order = np.argsort(np.where(near, ahead, np.inf), axis=1)[:, : self.nearest_obstacles]
        nearest = obstacles[self._rows[:, None], order]
        found = np.take_along_axis(near, order, axis=1)
        side = (nearest[..., 1] - self.lateral[:, None]) / HALF_WIDTH_M
        features = np.empty((self.num_cars, self.nearest_obstacles, 2))
        features[..., 0] = np.where(found, np.maximum(nearest[..., 0], 0.0) / RANGE_MAX_M, 1.0)
        features[..., 1] = np.where(
            found, np.clip(side, -TRACK_POSITION_LIMIT, TRACK_POSITION_LIMIT), 0.0
        )
        return features.reshape(self.num_cars, -1)

    def _obstacle_sensors(self) -> np.ndarray:
        offset_x = self.obstacle_x - self.x[:, None]
        offset_y = self.obstacle_y - self.y[:, None]
        distance = np.minimum(np.hypot(offset_x, offset_y) / RANGE_MAX_M, 1.0)
        bearing = _wrap_angle(np.arctan2(offset_y, offset_x) - self.heading[:, None])
        sector = np.clip(
            ((bearing + np.pi) * (OBSTACLE_SECTORS / (2 * np.pi))).astype(np.int64),
            0,
            OBSTACLE_SECTORS - 1,
        )
        sensors = np.ones((self.num_cars, OBSTACLE_SECTORS))
        for obstacle in range(OBSTACLE_COUNT):
            column = sector[:, obstacle]
            sensors[self._rows, column] = np.minimum(
                sensors[self._rows, column], distance[:, obstacle]
            )
        return sensors

    def obstacles_ahead(self) -> np.ndarray:
        """(N, K, 2) float32: each obstacle's arc distance ahead of the car (wrapped to ±L/2, m)
        and its lateral offset from the centreline (m)."""
        length = self.track.length
        ahead = np.mod(self.obstacle_arc - self.arc[:, None] + length / 2, length) - length / 2
        return np.stack([ahead, self.obstacle_lateral], axis=-1).astype(np.float32)

    def truncated(self) -> np.ndarray:
        return self.steps >= EPISODE_STEPS


class RacerEnv(gym.Env[np.ndarray, np.ndarray]):
    """One car on the circuit (see the module docstring); the batched core with N = 1."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, render_mode: str | None = None, nearest_obstacles: int = 0) -> None:
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.observation_space = observation_space(nearest_obstacles)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._cars = _Cars(1, nearest_obstacles)
        self._renderer: _Renderer | None = None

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
            self._renderer = _Renderer()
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
        self._cars = _Cars(num_envs, nearest_obstacles)
        self._generators = [seeding.np_random()[0] for _ in range(num_envs)]
        self._needs_reset = np.zeros(num_envs, bool)
        self._renderer: _Renderer | None = None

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
            self._renderer = _Renderer()
        return tuple(self._renderer.draw(self._cars, car) for car in range(self.num_envs))


TRACK_COLOURS = {
    "grass": (58, 122, 52),
    "asphalt": (92, 92, 98),
    "kerb_red": (196, 48, 40),
    "kerb_white": (236, 236, 236),
    "line": (228, 228, 228),
    "chequer": (20, 20, 20),
    "car": (214, 40, 40),
    "car_glass": (40, 40, 56),
    "obstacle": (44, 96, 200),
}


@functools.cache
def _background() -> pygame.Surface:
    """The whole circuit drawn once per process at PIXELS_PER_M."""
    track = load_track()
    width, height = np.ceil(track.world_size * PIXELS_PER_M).astype(int)
    surface = pygame.Surface((int(width), int(height)))
    surface.fill(TRACK_COLOURS["grass"])
    points = (track.centre - track.world_min) * PIXELS_PER_M
    kerb_stripe_m = 4.0
    for index, (px, py) in enumerate(points):
        stripe = int(index * SAMPLE_SPACING_M / kerb_stripe_m) % 2
        colour = TRACK_COLOURS["kerb_red"] if stripe else TRACK_COLOURS["kerb_white"]
        pygame.draw.circle(surface, colour, (px, py), HALF_WIDTH_M * PIXELS_PER_M)
    for px, py in points:
        pygame.draw.circle(
            surface, TRACK_COLOURS["asphalt"], (px, py), (HALF_WIDTH_M - 0.7) * PIXELS_PER_M
        )
    dash_m, gap_m = 3.0, 5.0
    for index in range(track.samples):
        if (index * SAMPLE_SPACING_M) % (dash_m + gap_m) < dash_m:
            following = points[(index + 1) % track.samples]
            pygame.draw.line(surface, TRACK_COLOURS["line"], points[index], following, 2)
    # A chequered start line across the track at arc length 0.
    squares = 8
    square_m = 2 * HALF_WIDTH_M / squares
    for row in range(2):
        for column in range(squares):
            lateral = -HALF_WIDTH_M + (column + 0.5) * square_m
            along = (row - 0.5) * square_m
            centre = track.centre[0] + lateral * track.normal[0] + along * track.tangent[0]
            colour = TRACK_COLOURS["line"] if (row + column) % 2 else TRACK_COLOURS["chequer"]
            _draw_box(
                surface,
                (centre - track.world_min) * PIXELS_PER_M,
                track.heading[0],
                square_m,
                square_m,
                colour,
            )
    return surface


def _draw_box(
    surface: pygame.Surface,
    centre_px: np.ndarray,
    heading: float,
    length_m: float,
    width_m: float,
    colour: tuple[int, int, int],
) -> None:
    forward = np.array([math.cos(heading), math.sin(heading)]) * (length_m / 2 * PIXELS_PER_M)
    side = np.array([-math.sin(heading), math.cos(heading)]) * (width_m / 2 * PIXELS_PER_M)
    corners = [
        centre_px + forward + side,
        centre_px + forward - side,
        centre_px - forward - side,
        centre_px - forward + side,
    ]
    pygame.draw.polygon(surface, colour, [tuple(corner) for corner in corners])


class _Renderer:
    """Draws one car's view: the pre-drawn circuit under a camera that follows the car."""

    def __init__(self) -> None:
        self._background = _background()
        self._frame = pygame.Surface((FRAME_WIDTH, FRAME_HEIGHT))

    def draw(self, cars: _Cars, car: int) -> np.ndarray:
        track = cars.track
        look_x = cars.x[car] + cars.velocity_x[car] * CAMERA_LOOK_AHEAD_S
        look_y = cars.y[car] + cars.velocity_y[car] * CAMERA_LOOK_AHEAD_S
        left = int(round((look_x - track.world_min[0]) * PIXELS_PER_M)) - FRAME_WIDTH // 2
        top = int(round((look_y - track.world_min[1]) * PIXELS_PER_M)) - FRAME_HEIGHT // 2
        left = min(max(left, 0), self._background.get_width() - FRAME_WIDTH)
        top = min(max(top, 0), self._background.get_height() - FRAME_HEIGHT)
        self._frame.blit(
            self._background, (0, 0), pygame.Rect(left, top, FRAME_WIDTH, FRAME_HEIGHT)
        )
        origin = track.world_min * PIXELS_PER_M + np.array([left, top])
        for obstacle in range(OBSTACLE_COUNT):
            position = np.array([cars.obstacle_x[car, obstacle], cars.obstacle_y[car, obstacle]])
            self._draw_car(
                position * PIXELS_PER_M - origin,
                float(cars.obstacle_heading[car, obstacle]),
                TRACK_COLOURS["obstacle"],
            )
        position = np.array([cars.x[car], cars.y[car]])
        self._draw_car(
            position * PIXELS_PER_M - origin, float(cars.heading[car]), TRACK_COLOURS["car"]
        )
        pixels = pygame.image.tobytes(self._frame, "RGB")
        return np.frombuffer(pixels, np.uint8).reshape(FRAME_HEIGHT, FRAME_WIDTH, 3).copy()

    def _draw_car(
        self, centre_px: np.ndarray, heading: float, colour: tuple[int, int, int]
    ) -> None:
        # A dark rim keeps a car legible on any background, in a small JPEG too.
        rim_m = 2 / PIXELS_PER_M
        _draw_box(
            self._frame,
            centre_px,
            heading,
            CAR_LENGTH_M + rim_m,
            CAR_WIDTH_M + rim_m,
            TRACK_COLOURS["car_glass"],
        )
        _draw_box(self._frame, centre_px, heading, CAR_LENGTH_M, CAR_WIDTH_M, colour)
        windscreen = centre_px + 0.45 * CAR_LENGTH_M / 2 * PIXELS_PER_M * np.array(
            [math.cos(heading), math.sin(heading)]
        )
        _draw_box(
            self._frame, windscreen, heading, 0.8, CAR_WIDTH_M * 0.8, TRACK_COLOURS["car_glass"]
        )


def _ramp(value: float, target: float, rate_held: float, rate_released: float) -> float:
    """Move `value` toward `target` at `rate_held` per second, or `rate_released` toward 0."""
    step = (rate_held if target != 0.0 else rate_released) * STEP_S
    return value + float(np.clip(target - value, -step, step))


class RacerKeyMap:
    """Held keys → `[steering, pedal]`, ramped smoothly; gamepad axes pass through unchanged.

    ArrowLeft/ArrowRight (or A/D) steer, ArrowUp (W) is throttle, ArrowDown (S) brakes and
    reverses. Steering ramps toward ±1 at `KEY_STEER_RAMP`/s and returns to 0 at
    `KEY_STEER_RETURN`/s; the pedal ramps to +1 at `KEY_THROTTLE_RAMP`/s, to −1 at
    `KEY_BRAKE_RAMP`/s, and returns at `KEY_PEDAL_RETURN`/s. Opposite keys held together cancel.
    Called once per env step (30 Hz). Axes `[steering, pedal]`, when given, are clipped to
    [−1, 1] and become the ramp's state, so switching back to keys is smooth.
    """

    keys = frozenset(ARROW_KEYS)

    def __init__(self) -> None:
        self.steering = 0.0
        self.pedal = 0.0

    def reset(self) -> None:
        self.steering = 0.0
        self.pedal = 0.0

    def __call__(self, held: frozenset[str], axes: Sequence[float] | None = None) -> np.ndarray:
        unknown = sorted(set(held) - self.keys)
        if unknown:
            raise ValueError(f"unknown racer key(s) {unknown}; known keys: {sorted(self.keys)}")
        if axes is not None:
            values = np.asarray(axes, dtype=np.float64)
            if values.shape != (2,) or not np.all(np.isfinite(values)):
                raise ValueError(
                    f"racer axes must be 2 finite numbers [steering, pedal], got {axes!r}"
                )
            self.steering, self.pedal = (float(v) for v in np.clip(values, -1.0, 1.0))
            return np.array([self.steering, self.pedal], np.float32)
        pressed = {ARROW_KEYS[key] for key in held}
        steer_target = float(("ArrowRight" in pressed) - ("ArrowLeft" in pressed))
        pedal_target = float(("ArrowUp" in pressed) - ("ArrowDown" in pressed))
        self.steering = _ramp(self.steering, steer_target, KEY_STEER_RAMP, KEY_STEER_RETURN)
        pedal_rate = KEY_THROTTLE_RAMP if pedal_target > 0 else KEY_BRAKE_RAMP
        self.pedal = _ramp(self.pedal, pedal_target, pedal_rate, KEY_PEDAL_RETURN)
        return np.array([self.steering, self.pedal], np.float32)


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


@dataclass(frozen=True)
class DriverStyle:
    """How a scripted driver perceives and acts; `HUMANLIKE_STYLE` and `FAST_STYLE` below."""

    reaction_steps: tuple[int, int]
    """Delay, in steps, before it reacts to the stationary cars it sees; drawn per episode from
    this inclusive range."""
    steering_delay_steps: int
    """Delay of the feedback it steers and brakes by (people anticipate, so this is short)."""
    min_hold_steps: int
    """Shortest time a key stays pressed or released, as a finger needs."""
    speed_factor: tuple[float, float]
    """Fraction of the grip-limited corner speed it dares, drawn per episode."""
    clearance_m: float
    """Lateral gap kept between its centre and a stationary car's centre when passing."""
    notice_s: tuple[float, float]
    """How far ahead, in seconds of driving, it starts to steer around a stationary car."""
    lane_wander_m: float
    """Standard deviation of a slowly wandering lane offset (a person never holds a line)."""
    steering_gain: float
    lapse_per_s: float
    """Rate of short lapses of attention during which the keys stay as they are."""


HUMANLIKE_STYLE = DriverStyle(
    reaction_steps=(6, 8),
    steering_delay_steps=2,
    min_hold_steps=3,
    speed_factor=(0.75, 0.9),
    clearance_m=3.3,
    notice_s=(1.2, 2.0),
    lane_wander_m=0.8,
    steering_gain=1.6,
    lapse_per_s=0.05,
)
FAST_STYLE = DriverStyle(
    reaction_steps=(0, 0),
    steering_delay_steps=0,
    min_hold_steps=1,
    speed_factor=(1.0, 1.0),
    clearance_m=2.8,
    notice_s=(2.0, 2.0),
    lane_wander_m=0.0,
    steering_gain=2.5,
    lapse_per_s=0.0,
)
CORNER_GRIP_USE = 0.85
"""Share of the track's grip the drivers plan corners with, leaving room for their errors."""
LAPSE_STEPS = (3, 8)
LANE_WANDER_TIME_S = 3.0
NOTICE_MIN_M = 10.0
"""A stationary car this close is noticed even at a standstill (`notice_s` adds to it)."""
PASSING_EDGE_MARGIN_M = 1.3
"""A passing line keeps the car's centre this far inside the track edge: its half width and
some room."""
LOOK_AHEAD_MIN_M = 6.0
LOOK_AHEAD_S = 0.7
"""The lane is steered for at the point this far ahead in time (at least `LOOK_AHEAD_MIN_M`),
so the correction is gentle at speed."""
BEND_FEED_FORWARD = (0.7, 0.3)
"""Weights of the curvature at the car and 20 m ahead in the steering fed forward: a driver
turns in a little before the bend."""
PLANNED_BRAKE_USE = 0.6
"""Share of `BRAKE_DECEL` the speed plan counts on, so braking starts early enough."""
BRAKING_ROOM_M = (15.0, 50.0)
"""Room to brake in before the bends read 20 m and 60 m ahead (`CURVATURE_AHEAD_M`), a few
metres short of them so the car is slow enough on entry."""
STRAIGHT_CURVATURE = 1e-4
"""Curvature below which a stretch counts as straight (10 km radius): caps the corner speed."""
BLIND_BEND_RADIUS_M = 20.0
BLIND_BEND_MARGIN_M = 10.0
"""What the forward range finder sees as the track edge is treated as a bend of
`BLIND_BEND_RADIUS_M` this many metres before it: the driver slows for what it cannot see round."""
OFF_TRACK_SPEED = 10.0
"""Speed at which a driver off the track heads back onto it (grass drag allows about 12 m/s)."""
PEDAL_GAIN = 0.5
"""Pedal per m/s of speed error: full throttle or brake 2 m/s away from the target."""


class RacerDriver:
    """A scripted driver that keeps a lane, slows for turns and steers around stationary cars.

    It reads the observation (heading error, lateral position, speed, curvature ahead, the
    forward range finder) and `info["obstacles"]`, as a person reads the screen, decides a
    steering and pedal value, and presses the keys that move a `RacerKeyMap` (a copy of the
    player's) toward them, so its actions are exactly what a person on a keyboard could do.
    `DriverStyle` sets its imperfections: reaction delay, minimum key-press time, caution,
    a wandering line and lapses of attention.
    """

    KEY_FULL = 0.95
    """A wanted value beyond this is held at the key's full ±1."""
    KEY_TOLERANCE = 0.1
    """A ramped value this close to the wanted one is left alone (no key)."""

    def __init__(self, style: DriverStyle) -> None:
        self.style = style
        self._key_map = RacerKeyMap()
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        style = self.style
        self._rng = np.random.default_rng(seed)
        self._key_map.reset()
        self._reaction = int(
            self._rng.integers(style.reaction_steps[0], style.reaction_steps[1] + 1)
        )
        self._speed_factor = float(self._rng.uniform(*style.speed_factor))
        self._notice_s = float(self._rng.uniform(*style.notice_s))
        self._observations: deque[np.ndarray] = deque(maxlen=style.steering_delay_steps + 1)
        self._obstacles: deque[np.ndarray] = deque(maxlen=self._reaction + 1)
        self._lane = 0.0
        self._keys = (0, 0)
        self._held_for = 0
        self._lapse_left = 0

    def held_keys(self, observation: np.ndarray, info: Mapping[str, Any]) -> frozenset[str]:
        style = self.style
        self._observations.append(np.asarray(observation))
        self._obstacles.append(np.asarray(info["obstacles"]))
        if style.lane_wander_m > 0:
            pull = STEP_S / LANE_WANDER_TIME_S
            self._lane += -pull * self._lane + style.lane_wander_m * math.sqrt(2 * pull) * float(
                self._rng.standard_normal()
            )
        if self._lapse_left > 0:
            self._lapse_left -= 1
        elif self._rng.random() < style.lapse_per_s * STEP_S:
            self._lapse_left = int(self._rng.integers(LAPSE_STEPS[0], LAPSE_STEPS[1] + 1))
        else:
            steering, pedal = self._decide(self._observations[0], self._obstacles[0])
            wanted = (
                self._key_direction(steering, self._key_map.steering),
                self._key_direction(pedal, self._key_map.pedal),
            )
            self._held_for += 1
            if wanted != self._keys and self._held_for >= style.min_hold_steps:
                self._keys = wanted
                self._held_for = 0
        held = frozenset(
            name
            for name, on in (
                ("ArrowLeft", self._keys[0] < 0),
                ("ArrowRight", self._keys[0] > 0),
                ("ArrowUp", self._keys[1] > 0),
                ("ArrowDown", self._keys[1] < 0),
            )
            if on
        )
        self._key_map(held)
        return held

    @staticmethod
    def _key_direction(wanted: float, current: float) -> int:
        """The key (−1, 0 for none, +1) that moves the ramped value toward `wanted`: letting go
        when the value only needs to shrink toward 0, as a person does."""
        if abs(wanted) > RacerDriver.KEY_FULL:
            return int(np.sign(wanted))
        if wanted > current + RacerDriver.KEY_TOLERANCE:
            return 0 if current < 0 and wanted <= 0 else 1
        if wanted < current - RacerDriver.KEY_TOLERANCE:
            return 0 if current > 0 and wanted >= 0 else -1
        return 0

    def _decide(self, observation: np.ndarray, obstacles: np.ndarray) -> tuple[float, float]:
        style = self.style
        heading_error = float(observation[OBS_ANGLE]) * math.pi
        lateral = float(observation[OBS_TRACK_POSITION]) * HALF_WIDTH_M
        speed = float(observation[OBS_SPEED_FORWARD]) * SPEED_SCALE
        curvature_here, curvature_near, curvature_far = (
            float(value) / CURVATURE_SCALE for value in observation[OBS_CURVATURE]
        )
        clear_ahead = float(observation[OBS_RANGE_AHEAD]) * RANGE_MAX_M

        target = self._lane
        notice_m = NOTICE_MIN_M + self._notice_s * max(speed, 0.0)
        near = [
            (ahead, side)
            for ahead, side in obstacles
            if -NEAREST_OBSTACLE_BEHIND_M < ahead < notice_m
        ]
        if near:
            _, obstacle_lateral = min(near)
            # Obstacles stand within ±4 m, so at least one side of each is open.
            sides = [
                offset
                for offset in (
                    obstacle_lateral - style.clearance_m,
                    obstacle_lateral + style.clearance_m,
                )
                if abs(offset) <= HALF_WIDTH_M - PASSING_EDGE_MARGIN_M
            ]
            target = min(sides, key=lambda offset: abs(offset - lateral))
        if abs(lateral) > HALF_WIDTH_M:
            target = 0.0

        look_m = max(LOOK_AHEAD_MIN_M, LOOK_AHEAD_S * abs(speed))
        wanted_heading = math.atan2(target - lateral, look_m)
        # Feed the bend forward, a little ahead of where the car is, as a driver anticipates it.
        weight_here, weight_near = BEND_FEED_FORWARD
        anticipated_curvature = weight_here * curvature_here + weight_near * curvature_near
        steer_angle = math.atan(WHEELBASE_M * anticipated_curvature) + style.steering_gain * (
            wanted_heading - heading_error
        )
        steer_limit = STEER_MAX_RAD / (1.0 + (speed / STEER_FADE_SPEED) ** 2)
        steering = float(np.clip(steer_angle / steer_limit, -1.0, 1.0))

        grip = CORNER_GRIP_USE * GRIP_TRACK * self._speed_factor

        def corner_speed(curvature: float) -> float:
            return math.sqrt(grip / max(abs(curvature), STRAIGHT_CURVATURE))

        braking = PLANNED_BRAKE_USE * BRAKE_DECEL
        room_near_m, room_far_m = BRAKING_ROOM_M
        room_ahead_m = max(clear_ahead - BLIND_BEND_MARGIN_M, 0.0)
        target_speed = min(
            corner_speed(curvature_here),
            math.sqrt(corner_speed(curvature_near) ** 2 + 2 * braking * room_near_m),
            math.sqrt(corner_speed(curvature_far) ** 2 + 2 * braking * room_far_m),
            math.sqrt(corner_speed(1 / BLIND_BEND_RADIUS_M) ** 2 + 2 * braking * room_ahead_m),
        )
        if abs(lateral) > HALF_WIDTH_M:
            target_speed = min(target_speed, OFF_TRACK_SPEED)
        pedal = float(np.clip(PEDAL_GAIN * (target_speed - speed), -1.0, 1.0))
        return steering, pedal


def _make_play_env(**kwargs: Any) -> gym.Env:
    return gym.make("humanlike/Racer-v0", render_mode="rgb_array", **kwargs)


register_game(
    GameSpec(
        name="racer",
        env_id="humanlike/Racer-v0",
        version="0",
        fps=FPS,
        duration_s=DURATION_S,
        make_play_env=_make_play_env,
        make_key_map=RacerKeyMap,
        bots={
            "humanlike": functools.partial(RacerDriver, HUMANLIKE_STYLE),
            "fast": functools.partial(RacerDriver, FAST_STYLE),
        },
        score=score,
        info_keys=("incident",),
    ),
    entry_point="games.racer:RacerEnv",
    vector_entry_point="games.racer:RacerVectorEnv",
)
