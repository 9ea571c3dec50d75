"""Gopher: Atari 2600 Gopher through ale-py (its ROM ships with ale-py 0.12).

A farmer guards three carrots from a gopher that tunnels underground and pops up to steal them.
The farmer walks left and right; his shovel (fire) fills the holes the gopher digs and bonks the
gopher when it surfaces. The game ends when the gopher has eaten all three carrots.

## Two environments of one game

- `humanlike/Gopher-v0`, the agent env (`make_agent_env`): ALE v5 settings, frame skip 4
  (`AGENT_FRAME_SKIP`) and sticky actions (`repeat_action_probability` 0.25: at every emulator
  frame the previous action is repeated with probability 0.25). Observation `obs_type="ram"`
  (the default): the console's 128 bytes of RAM, `Box(0, 255, (128,), uint8)`, which an MLP
  learns from on a CPU; or `obs_type="frames"`: the last 4 frames as 84x84 grayscale,
  `Box(0, 255, (4, 84, 84), uint8)`, built by gymnasium's `AtariPreprocessing` (max over the last
  two frames of each skip, no no-op starts) and `FrameStackObservation` over a frame-skip-1 base,
  for a CNN on a GPU. Episodes are truncated at ALE's 108,000 frames (30 minutes).
  `gym.make("humanlike/Gopher-v0", frame_skip=1)` is the same env deciding every frame, the
  rate of a policy that learnt from the play env's 60 decisions a second
  (`agents.control_rate`).
- The play env (`make_play_env`), the one people play and bots demonstrate on: frame skip 1 at
  `FPS` = 60 steps per second, RAM observations, `render()` the native 210x160 RGB frame, and a
  session cap of `PLAY_DURATION_S` (truncation). It keeps sticky actions at 0.25 on purpose:
  ALE applies stickiness per emulator frame, so with it a person plays exactly the dynamics the
  agent is trained and judged on. For a person it costs on average 0.25 / 0.75 = 1/3 frame
  (5.6 ms) of extra input lag, far below human reaction time.

## Actions

The minimal action set of the ROM, `Discrete(8)`: NOOP, FIRE, UP, RIGHT, LEFT, UPFIRE,
RIGHTFIRE, LEFTFIRE (read from the env, see `action_meanings()`). People use ArrowLeft,
ArrowRight and the space bar (fire); UP is not needed to play.

## Rewards and score

The game's own points: 20 for filling a hole, 100 for bonking the gopher, bonus points for
catching a seed and planting it. `score(...)` is the game score, the sum of the rewards.

## From a 60 frames/s human demo to agent steps at frame skip 4

`demo_to_agent_steps` turns a demo recorded on the play env into the transitions of the agent
env: frames are cut into consecutive blocks of 4, and block j becomes one agent step whose
observation is the RAM the person saw at the block's first frame (demo observation 4j), whose
action is the action held for most of the block (ties go to the one pressed first), whose reward
is the sum of the block's 4 rewards, and which terminates or truncates if the demo did in the
block. The last block may be shorter. Observations keep Minari's layout: N + 1 for N steps. A
demo for the `frames` agent env is made by replaying the recorded actions from the recorded seed
in the frame-skip-1 env (ALE is deterministic given the seed), then applying the same blocking.

The heuristic bot reads two RAM bytes found by correlating RAM with the rendered sprites:
`FARMER_X_RAM` and `GOPHER_X_RAM`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from ale_py.env import AtariEnv
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

from games.spec import GameSpec, check_render_mode, register_game

FPS = 60
AGENT_FRAME_SKIP = 4
STICKY_ACTION_PROBABILITY = 0.25
PLAY_DURATION_S = 120.0
ALE_MAX_FRAMES = 108_000
"""ALE v5's cap on an episode: 30 minutes of emulator frames."""
FRAME_STACK = 4
FRAME_SIZE = 84
FARMER_X_RAM = 31
GOPHER_X_RAM = 41


RenderMode = Literal["human", "rgb_array"]
"""ALE's render modes; "human" opens a window, the service uses "rgb_array"."""
RENDER_MODES: tuple[RenderMode, ...] = ("human", "rgb_array")


def _atari_env(
    obs_type: Literal["ram", "grayscale"],
    frameskip: int,
    max_frames: int,
    render_mode: RenderMode | None,
) -> AtariEnv:
    check_render_mode(render_mode, RENDER_MODES)
    return AtariEnv(
        game="gopher",
        obs_type=obs_type,
        frameskip=frameskip,
        repeat_action_probability=STICKY_ACTION_PROBABILITY,
        full_action_space=False,
        max_num_frames_per_episode=max_frames,
        render_mode=render_mode,
    )


def make_agent_env(
    obs_type: str = "ram",
    render_mode: RenderMode | None = None,
    frame_skip: int = AGENT_FRAME_SKIP,
) -> gym.Env:
    """The env agents train on (`humanlike/Gopher-v0`); see the module docstring. `frame_skip`
    is the emulator frames each step lasts: 4 by default, 1 for a policy that learnt from
    the play env's 60 decisions a second (`agents.control_rate`)."""
    if not (isinstance(frame_skip, int) and not isinstance(frame_skip, bool) and frame_skip >= 1):
        raise ValueError(f"frame_skip must be a positive integer, got {frame_skip!r}")
    if obs_type == "ram":
        return _atari_env("ram", frame_skip, ALE_MAX_FRAMES, render_mode)
    if obs_type == "frames":
        base = _atari_env("grayscale", 1, ALE_MAX_FRAMES, render_mode)
        preprocessed = AtariPreprocessing(
            base, noop_max=0, frame_skip=frame_skip, screen_size=FRAME_SIZE
        )
        return FrameStackObservation(preprocessed, stack_size=FRAME_STACK)
    raise ValueError(f"obs_type must be 'ram' or 'frames', got {obs_type!r}")


def make_play_env(render_mode: RenderMode | None = "rgb_array") -> gym.Env:
    """The env people play at 60 frames/s (frame skip 1, sticky actions kept, RAM obs)."""
    env = _atari_env("ram", 1, int(PLAY_DURATION_S * FPS), render_mode)
    env.metadata = {**env.metadata, "render_fps": FPS}
    return env


@cache
def action_meanings() -> tuple[str, ...]:
    """The minimal action set of the Gopher ROM, in action-index order."""
    env = _atari_env("ram", 1, ALE_MAX_FRAMES, None)
    meanings = tuple(env.get_action_meanings())
    env.close()
    return meanings


FIRE_KEYS = frozenset({" ", "Space"})
"""The space bar: browsers report `KeyboardEvent.key` " " (and `code` "Space"); both fire."""


class GopherKeyMap:
    """Held keys to a Gopher action: ArrowLeft / ArrowRight walk (together they cancel), the
    space bar fires. Gamepad axes: x past `AXIS_DEAD_ZONE` walks; axes never fire."""

    AXIS_DEAD_ZONE = 0.5
    keys = frozenset({"ArrowLeft", "ArrowRight"}) | FIRE_KEYS

    def __init__(self) -> None:
        self._action_of = {meaning: index for index, meaning in enumerate(action_meanings())}

    def reset(self) -> None:
        """Stateless: nothing to reset."""

    def __call__(self, held: frozenset[str], axes: Sequence[float] | None = None) -> int:
        unknown = sorted(set(held) - self.keys)
        if unknown:
            raise ValueError(f"unknown key(s) for gopher: {', '.join(map(repr, unknown))}")
        walk = ("ArrowRight" in held) - ("ArrowLeft" in held)
        if axes is not None:
            if len(axes) < 1 or not all(np.isfinite(a) and -1.0 <= a <= 1.0 for a in axes):
                raise ValueError(f"axes must hold values in [-1, 1], got {axes!r}")
            if abs(axes[0]) > self.AXIS_DEAD_ZONE:
                walk = int(np.clip(walk + np.sign(axes[0]), -1, 1))
        direction = {1: "RIGHT", -1: "LEFT", 0: ""}[walk]
        fire = "FIRE" if held & FIRE_KEYS else ""
        return self._action_of[direction + fire or "NOOP"]


class HeuristicBot:
    """Walks under the gopher and taps fire when close; reads the RAM observation of the play env.

    Fire is pulsed (`FIRE_PULSE_FRAMES` pressed, as many released) because the shovel acts on a
    press, so a held button digs nothing. Deterministic; its seed is ignored.
    """

    WALK_DEAD_ZONE = 2
    FIRE_DISTANCE = 8
    FIRE_PULSE_FRAMES = 2

    def __init__(self) -> None:
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self._frame = 0

    def held_keys(self, observation: Any, info: Mapping[str, Any]) -> frozenset[str]:
        ram = np.asarray(observation)
        if ram.shape != (128,):
            raise ValueError(f"the Gopher bot reads 128 bytes of RAM, got shape {ram.shape}")
        self._frame += 1
        keys, in_reach = self.walk_and_reach(ram)
        pulse_on = (self._frame // self.FIRE_PULSE_FRAMES) % 2 == 0
        if in_reach and pulse_on:
            keys.add(" ")
        return frozenset(keys)

    @classmethod
    def walk_and_reach(cls, ram: np.ndarray) -> tuple[set[str], bool]:
        """The bot's rule without its fire timing: the arrow key that walks the farmer under
        the gopher (none inside the dead zone), and whether the gopher is in the shovel's
        reach."""
        offset = int(ram[GOPHER_X_RAM]) - int(ram[FARMER_X_RAM])
        keys = set()
        if offset > cls.WALK_DEAD_ZONE:
            keys.add("ArrowRight")
        elif offset < -cls.WALK_DEAD_ZONE:
            keys.add("ArrowLeft")
        return keys, abs(offset) < cls.FIRE_DISTANCE


def score(rewards: Sequence[float], infos: Sequence[Mapping[str, Any]]) -> float:
    """The paper's Gopher score: the game score of the episode."""
    return float(sum(rewards))


@dataclass(frozen=True)
class AgentSteps:
    """Transitions at the agent's frame skip; `observations` has one entry more than `actions`."""

    observations: npt.NDArray[Any]
    actions: npt.NDArray[np.int64]
    rewards: npt.NDArray[np.float64]
    terminations: npt.NDArray[np.bool_]
    truncations: npt.NDArray[np.bool_]


def demo_to_agent_steps(
    observations: npt.ArrayLike,
    actions: npt.ArrayLike,
    rewards: npt.ArrayLike,
    terminations: npt.ArrayLike,
    truncations: npt.ArrayLike,
    frame_skip: int = AGENT_FRAME_SKIP,
    action_rule: Literal["majority", "first"] = "majority",
) -> AgentSteps:
    """Turn one demo episode recorded at frame skip 1 into agent steps at `frame_skip`.

    `observations` holds T + 1 entries for T frames (Minari's layout), the other arrays T. See
    the module docstring for the rule; `action_rule="first"` takes each block's first action
    instead of its majority.
    """
    observations = np.asarray(observations)
    actions = np.asarray(actions)
    rewards = np.asarray(rewards, dtype=np.float64)
    terminations = np.asarray(terminations, dtype=bool)
    truncations = np.asarray(truncations, dtype=bool)
    num_frames = len(actions)
    if not (isinstance(frame_skip, int) and frame_skip >= 1):
        raise ValueError(f"frame_skip must be a positive integer, got {frame_skip!r}")
    if action_rule not in ("majority", "first"):
        raise ValueError(f"action_rule must be 'majority' or 'first', got {action_rule!r}")
    if num_frames == 0:
        raise ValueError("the demo has no frames")
    if actions.ndim != 1 or actions.dtype.kind not in "iu" or actions.min() < 0:
        raise ValueError("actions must be a 1-D array of non-negative integers")
    if len(observations) != num_frames + 1:
        raise ValueError(
            f"expected {num_frames + 1} observations for {num_frames} actions, "
            f"got {len(observations)}"
        )
    named = (("rewards", rewards), ("terminations", terminations), ("truncations", truncations))
    for name, values in named:
        if values.shape != (num_frames,):
            raise ValueError(f"{name} must have shape ({num_frames},), got {values.shape}")

    block_of_frame = np.arange(num_frames) // frame_skip
    num_blocks = int(block_of_frame[-1]) + 1
    block_starts = np.arange(num_blocks) * frame_skip
    if action_rule == "first":
        block_actions = actions[block_starts]
    else:
        num_actions = int(actions.max()) + 1
        counts = np.zeros((num_blocks, num_actions), dtype=np.int64)
        np.add.at(counts, (block_of_frame, actions), 1)
        first_seen = np.full((num_blocks, num_actions), frame_skip, dtype=np.int64)
        np.minimum.at(first_seen, (block_of_frame, actions), np.arange(num_frames) % frame_skip)
        # More frames wins; among equals the action pressed earliest in the block wins.
        block_actions = np.argmax(counts * (frame_skip + 1) - first_seen, axis=1)
    observation_indices = np.append(block_starts, num_frames)
    return AgentSteps(
        observations=observations[observation_indices],
        actions=block_actions.astype(np.int64),
        rewards=np.add.reduceat(rewards, block_starts),
        terminations=np.logical_or.reduceat(terminations, block_starts),
        truncations=np.logical_or.reduceat(truncations, block_starts),
    )


register_game(
    GameSpec(
        name="gopher",
        env_id="humanlike/Gopher-v0",
        version="0",
        fps=FPS,
        duration_s=PLAY_DURATION_S,
        make_play_env=make_play_env,
        make_key_map=GopherKeyMap,
        bots={"heuristic": HeuristicBot},
        score=score,
    ),
    entry_point="games.gopher:make_agent_env",
)
