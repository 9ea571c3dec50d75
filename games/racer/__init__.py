"""Racer: a top-down circuit race against the clock, the project's stand-in for TORCS.

A car drives laps of a closed circuit (`games.racer.track`: 1,277 m, 12 m wide, eleven distinct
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
(`games.racer.track`); obstacle sensors bin the obstacles' relative positions per sector.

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

## Modules

`track` (the circuit and its precomputed tables), `dynamics` (the batched car model, obstacles,
sensors and the observation layout), `env` (the Gymnasium envs and `score`), `render` (frames),
`keys` (`RacerKeyMap`) and `driver` (the scripted drivers). This package re-exports what the rest
of the code uses and registers the game.
"""

from __future__ import annotations

import functools

from games.racer.driver import FAST_STYLE, HUMANLIKE_STYLE, DriverStyle, RacerDriver
from games.racer.dynamics import (
    CURVATURE_AHEAD_M,
    CURVATURE_SCALE,
    DURATION_S,
    EPISODE_STEPS,
    FPS,
    NEAREST_OBSTACLE_BEHIND_M,
    OBS_ANGLE,
    OBS_CURVATURE,
    OBS_EDGE_RANGES,
    OBS_NEAREST_AHEAD,
    OBS_NEAREST_SIDE,
    OBS_OBSTACLE_SECTORS,
    OBS_RANGE_AHEAD,
    OBS_SPEED_ACROSS_TRACK,
    OBS_SPEED_ALONG_TRACK,
    OBS_SPEED_FORWARD,
    OBS_SPEED_SIDEWAYS,
    OBS_TRACK_POSITION,
    OBS_YAW_RATE,
    OBSERVATION_SIZE,
    OBSTACLE_COUNT,
    OBSTACLE_SECTORS,
    RANGE_FINDER_ANGLES_DEG,
    SPEED_SCALE,
    STEP_S,
    TRACK_POSITION_LIMIT,
    YAW_RATE_SCALE,
    observation_space,
)
from games.racer.env import SCORE_WINDOW_STEPS, RacerEnv, RacerVectorEnv, score
from games.racer.keys import (
    KEY_BRAKE_RAMP,
    KEY_PEDAL_RETURN,
    KEY_STEER_RAMP,
    KEY_STEER_RETURN,
    KEY_THROTTLE_RAMP,
    RacerKeyMap,
)
from games.racer.render import FRAME_HEIGHT, FRAME_WIDTH
from games.spec import GameSpec, register_game, registered_play_env

__all__ = [
    "CURVATURE_AHEAD_M",
    "CURVATURE_SCALE",
    "DURATION_S",
    "DriverStyle",
    "EPISODE_STEPS",
    "FAST_STYLE",
    "FPS",
    "FRAME_HEIGHT",
    "FRAME_WIDTH",
    "HUMANLIKE_STYLE",
    "KEY_BRAKE_RAMP",
    "KEY_PEDAL_RETURN",
    "KEY_STEER_RAMP",
    "KEY_STEER_RETURN",
    "KEY_THROTTLE_RAMP",
    "NEAREST_OBSTACLE_BEHIND_M",
    "OBSERVATION_SIZE",
    "OBSTACLE_COUNT",
    "OBSTACLE_SECTORS",
    "OBS_ANGLE",
    "OBS_CURVATURE",
    "OBS_EDGE_RANGES",
    "OBS_NEAREST_AHEAD",
    "OBS_NEAREST_SIDE",
    "OBS_OBSTACLE_SECTORS",
    "OBS_RANGE_AHEAD",
    "OBS_SPEED_ACROSS_TRACK",
    "OBS_SPEED_ALONG_TRACK",
    "OBS_SPEED_FORWARD",
    "OBS_SPEED_SIDEWAYS",
    "OBS_TRACK_POSITION",
    "OBS_YAW_RATE",
    "RANGE_FINDER_ANGLES_DEG",
    "RacerDriver",
    "RacerEnv",
    "RacerKeyMap",
    "RacerVectorEnv",
    "SCORE_WINDOW_STEPS",
    "SPEED_SCALE",
    "STEP_S",
    "TRACK_POSITION_LIMIT",
    "YAW_RATE_SCALE",
    "observation_space",
    "score",
]


_ENV_ID = "humanlike/Racer-v0"

register_game(
    GameSpec(
        name="racer",
        env_id=_ENV_ID,
        version="0",
        fps=FPS,
        duration_s=DURATION_S,
        make_play_env=registered_play_env(_ENV_ID),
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
