"""Apple: the paper's game. Steer an avatar across a field and collect apples for 30 seconds.

One apple is on the field at a time. Touching it scores +1 and a new apple spawns elsewhere; an
apple left alone for `APPLE_LIFETIME_S` seconds disappears and a new one spawns elsewhere. The game
ticks at `FPS` = 30 steps per second, and an episode is `DURATION_S` = 30 s = 900 steps.

## Action space

`Discrete(9)` in the paper's order: action `i` moves the avatar by
`(dx, dy) = (i % 3 - 1, i // 3 - 1)` times `SPEED` pixels, in screen coordinates (y points down):

| action | 0 | 1 | 2 | 3 | 4 | 5 | 6 | 7 | 8 |
|---|---|---|---|---|---|---|---|---|---|
| (dx, dy) | (-1,-1) | (0,-1) | (1,-1) | (-1,0) | (0,0) | (1,0) | (-1,1) | (0,1) | (1,1) |

Each axis moves at `SPEED` on its own, so a diagonal step covers both axes at once (a person holds
two arrow keys). The avatar stops at the edges of the field.

## Observation space

With `obs_type="vector"` (the default), a `Box(8,)` of float32:

| index | entry | range |
|---|---|---|
| 0 | avatar x / `WIDTH` | [0, 1] |
| 1 | avatar y / `HEIGHT` | [0, 1] |
| 2 | apple x / `WIDTH` | [0, 1] |
| 3 | apple y / `HEIGHT` | [0, 1] |
| 4 | the apple's time left / its lifetime | [0, 1] |
| 5 | the episode's time left / its duration | [0, 1] |
| 6 | (apple x - avatar x) / `WIDTH` | [-1, 1] |
| 7 | (apple y - avatar y) / `HEIGHT` | [-1, 1] |

Entries 6 and 7 repeat what 0-3 say, as the offset a policy steers by. With `obs_type="pixels"`,
the observation is the rendered `(256, 256, 3)` uint8 frame.

## Rewards

+1 for each apple collected, 0 otherwise; `score(...)` (the paper's metric) counts the apples.

## Start and end

The avatar starts in the centre; the first apple spawns at once. The episode is truncated (never
terminated) after 900 steps. `info` carries what a scripted player or a recorder needs: `avatar`
and `apple` positions in pixels, `apple_time_left` (steps), `apple_index` (apples spawned so far in
the episode, minus one), `apples` (collected so far) and `collected` (this step).

## Seeding

An episode is fixed by a 64-bit seed and an episode counter: `reset(seed=s)` starts episode 0 of
seed `s`, and each later `reset()` the next episode. The k-th apple of an episode is placed by a
counter-based hash (splitmix64 over seed, episode and k) instead of a sequential random stream,
so `AppleVectorEnv` can place the apples of thousands of games at once and still give exactly the
trajectories of the single envs (seed `s + i` for game `i`, as `SyncVectorEnv` does).

## Calibration

Speed, sizes and lifetime are chosen so that the paper's scores are reachable: the `optimal` bot
should score near the paper's DQN and the `humanlike` bot near the paper's participants. The
tuning and the measured scores are in `docs/games.md`; `python -m bench.perf.envs --calibrate`
measures them again.

The batched NumPy game core (`games.apple.env`), the key map (`games.apple.keys`) and the bots
(`games.apple.bots`) are written here by hand: no library ships this game.
"""

from __future__ import annotations

from games.apple.bots import HumanlikeBot, OptimalBot
from games.apple.env import (
    ACTION_DX,
    ACTION_DY,
    APPLE_LIFETIME_S,
    APPLE_LIFETIME_STEPS,
    APPLE_MARGIN,
    APPLE_RADIUS,
    AVATAR_RADIUS,
    BLINK_STEPS,
    DURATION_S,
    EPISODE_STEPS,
    FPS,
    HEIGHT,
    MIN_SPAWN_DISTANCE,
    NUM_ACTIONS,
    OBS_SIZE,
    PICKUP_DISTANCE,
    SPEED,
    WIDTH,
    AppleEnv,
    AppleVectorEnv,
    apple_hash,
    score,
)
from games.apple.keys import KEY_DIRECTIONS, AppleKeyMap, action_from_direction
from games.spec import GameSpec, register_game, registered_play_env

__all__ = [
    "ACTION_DX",
    "ACTION_DY",
    "APPLE_LIFETIME_S",
    "APPLE_LIFETIME_STEPS",
    "APPLE_MARGIN",
    "APPLE_RADIUS",
    "AVATAR_RADIUS",
    "AppleEnv",
    "AppleKeyMap",
    "AppleVectorEnv",
    "BLINK_STEPS",
    "DURATION_S",
    "EPISODE_STEPS",
    "FPS",
    "HEIGHT",
    "HumanlikeBot",
    "KEY_DIRECTIONS",
    "MIN_SPAWN_DISTANCE",
    "NUM_ACTIONS",
    "OBS_SIZE",
    "OptimalBot",
    "PICKUP_DISTANCE",
    "SPEED",
    "WIDTH",
    "action_from_direction",
    "apple_hash",
    "score",
]


_ENV_ID = "humanlike/Apple-v0"

register_game(
    GameSpec(
        name="apple",
        env_id=_ENV_ID,
        version="0",
        fps=FPS,
        duration_s=DURATION_S,
        make_play_env=registered_play_env(_ENV_ID),
        make_key_map=AppleKeyMap,
        bots={"optimal": OptimalBot, "humanlike": HumanlikeBot},
        score=score,
    ),
    entry_point="games.apple:AppleEnv",
    vector_entry_point="games.apple:AppleVectorEnv",
)
