"""The racer's scripted drivers: they keep a lane, slow for turns and steer around the stationary
cars, and act only through the keys of a `RacerKeyMap`, as a person on a keyboard does.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from games.racer.dynamics import (
    BRAKE_DECEL,
    CURVATURE_SCALE,
    GRIP_TRACK,
    NEAREST_OBSTACLE_BEHIND_M,
    OBS_ANGLE,
    OBS_CURVATURE,
    OBS_RANGE_AHEAD,
    OBS_SPEED_FORWARD,
    OBS_TRACK_POSITION,
    SPEED_SCALE,
    STEER_FADE_SPEED,
    STEER_MAX_RAD,
    STEP_S,
    WHEELBASE_M,
)
from games.racer.keys import RacerKeyMap
from games.racer.track import HALF_WIDTH_M, RANGE_MAX_M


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
