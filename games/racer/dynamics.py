"""The racer's core: the car's dynamics, the stationary cars and the sensors of N independent
races, stepped all at once in NumPy, and the observation's layout.

`Cars` is the one implementation under both `RacerEnv` (N = 1) and `RacerVectorEnv`, so the two
cannot drift apart; the package docstring (`games.racer`) describes the model, the observation
and the reward.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from gymnasium import spaces

from games.racer.track import HALF_WIDTH_M, RANGE_MAX_M, SAMPLE_SPACING_M, Track, load_track

FPS = 30
STEP_S = 1.0 / FPS
DURATION_S = 60.0
EPISODE_STEPS = int(round(DURATION_S * FPS))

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

# The observation's layout (`games.racer`'s docstring says what each entry means and how it is
# scaled); `observation_space`, `Cars.observe` and `RacerDriver` all read it from here.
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


class Cars:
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
        (see `games.racer`)."""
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
