"""Students that carry time: a discrete policy that knows what it is doing and for how long.

A Markov policy π(a | s), sampled afresh at every step, cannot hold a key: wherever two actions
are near-equally likely it flips between them from one step to the next, and it turns to a new
target at once. People hold a key for a while, wait a moment after something appears, and then
change. A *timed* student sees, beside the observation, its **context**: the action it took at
the previous step (one-hot; zeros at an episode's first step), how many steps it has held that
action, and how many steps ago a new target last appeared (`agents.behaviour.target_appeared`:
Apple's new apple, the gopher changing side; an episode's start counts as one), so that it can
learn a person's reaction time as well as their holds (`hold_features`). With the context it
learns from the demonstrations when a person keeps going and when they change, and it acts with
the same context at run time, carried from one step to the next by `TimedState`.

Two designs, compared side by side in docs/results.md ("Students that carry time"):

- `"context"`: one softmax over the actions given (s, context); keeping the previous action is
  one of its outcomes.
- `"hold"`: an explicit hold/change decision. The network answers, from (s, context), one
  change logit h and one logit per action; the student changes with probability σ(h), and then
  picks its new action from the softmax of the logits over the actions other than the previous
  one. At an episode's first step there is nothing to hold: it picks from all actions.

Both are read as one distribution over the actions given the context (`action_log_probs`), so
they share the loss and the sampling. The loss (`timed_loss`) is the paper's L_mix with both
terms seeing the same inputs: the human term is the negative log-likelihood of the person's
action; the teacher term is cross-entropy against the teacher's softmax(Q/T) *given the
context* (`teacher_targets`): keep the previous action as often as the student itself would
while the teacher finds that action as good as its best, less often as the teacher finds it
worse, and otherwise go where the teacher's labels point. A held key the teacher agrees with is
never cut short, so the teacher pulls the student toward jitter only where the person's key is
the wrong one, and α weighs how much (docs/results.md, "Students that carry time").

The context holds no more than `MAX_HOLD_STEPS` of holding (longer holds read as that many).

## Continuous students (the racer)

A continuous student (GAIL's Gaussian policy, `agents.gail`) that sees only the state picks each
step's steering afresh, and nothing in its input tells it how it was steering a moment ago. The
`"previous_action"` design (`agents.configs.CONTINUOUS_TIMING_DESIGNS`) appends the action it
took at the previous step, in the unit box (zeros at an episode's first step), to its
observation, so it can keep turning the wheel as it was turning it. Everything that learns or
judges it sees the same input: TRPO's rollouts come from the env wrapped in
`PreviousActionVectorEnv`, the demonstrations' observations get the demonstrator's own previous
action (`with_previous_actions`), and so the GAIL discriminator tells (s, previous action,
action) of the student from the demonstrators' and its reward cannot pull the student back to a
steering without memory. At run time the policy file (`timing: {"design": "previous_action"}`)
carries its previous action from one `act` to the next (`agents.policy.Policy`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from agents.configs import TIMING_DESIGNS
from agents.continuous import action_to_unit
from games import gopher
from games.racer import dynamics as racer

TIMED_DESIGNS = tuple(design for design in TIMING_DESIGNS if design != "markov")
"""The designs of `TIMING_DESIGNS` (`agents.configs.TimingDesign`) that carry time; `"markov"` is
the paper's student, π(a | s) alone (module docstring)."""
MAX_HOLD_STEPS = 120
"""Holds longer than this many steps (4 s of Apple, 8 s of Gopher's agent steps) read as it."""
NO_ACTION = -1
"""The previous action at an episode's first step."""
GOPHER_SIDE_PX = 8
"""The gopher is on a side of the farmer when it is more than this far from him."""
SIGHT_M = 60.0
"""A stationary car is in range when its centre is this near (the racer's reaction)."""
OBSTACLE_SENSOR_RANGE_M = 200.0


def gopher_side(ram: np.ndarray) -> np.ndarray:
    """Per row of Gopher RAM observations, the side of the farmer the gopher is on: 1 right, −1
    left, 0 within `GOPHER_SIDE_PX` of him."""
    offset = ram[:, gopher.GOPHER_X_RAM].astype(np.int64) - ram[:, gopher.FARMER_X_RAM]
    return np.where(offset > GOPHER_SIDE_PX, 1, np.where(offset < -GOPHER_SIDE_PX, -1, 0))


def nearest_car_m(observations: np.ndarray) -> np.ndarray:
    """Per row of racer observations, the distance in metres to the nearest stationary car's
    centre, by the smallest of its obstacle sensors."""
    sensors = observations[:, racer.OBS_OBSTACLE_SECTORS].astype(np.float64)
    return sensors.min(axis=1) * OBSTACLE_SENSOR_RANGE_M


def target_appeared(game: str, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Per row of two batches of observations, one step apart, whether a new target appeared
    between them, as `agents.behaviour` counts reactions: Apple a new apple (its position changed),
    Gopher the gopher beyond `GOPHER_SIDE_PX` on another side of the farmer than before (RAM
    observations), the racer a stationary car coming within `SIGHT_M`. Other games, and
    Gopher's frame observations, have no such events (all False)."""
    before, after = np.asarray(before), np.asarray(after)
    if game == "apple":
        return np.any(np.abs(after[:, 2:4] - before[:, 2:4]) > 1e-3, axis=1)
    if game == "gopher" and after.ndim == 2 and after.shape[1] == 128:
        now = gopher_side(after)
        return (now != 0) & (now != gopher_side(before))
    if game == "racer":
        return (nearest_car_m(after) <= SIGHT_M) & (nearest_car_m(before) > SIGHT_M)
    return np.zeros(len(after), dtype=bool)


def check_design(design: str) -> None:
    if design not in TIMING_DESIGNS:
        raise ValueError(f"timing must be one of {TIMING_DESIGNS}, got {design!r}")


def context_size(num_actions: int) -> int:
    """Entries of the context: the previous action one-hot, two of holding, two of the time
    since a new target."""
    return num_actions + 4


def _steps(count: np.ndarray, max_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """A count of steps as a share of `max_steps` and as log(1 + k) / log(1 + max), which tells
    short counts apart finely; longer counts read as `max_steps`."""
    capped = np.minimum(np.asarray(count, dtype=np.float64), max_steps)
    return capped / max_steps, np.log1p(capped) / np.log1p(max_steps)


def hold_features(
    previous: np.ndarray,
    held: np.ndarray,
    since_target: np.ndarray,
    num_actions: int,
    max_hold_steps: int = MAX_HOLD_STEPS,
) -> np.ndarray:
    """The context of a batch: (n, `context_size`) float32 from the previous actions (n,) (or
    `NO_ACTION`), the steps each was held (n,) and the steps since a new target appeared (n,)."""
    previous = np.asarray(previous, dtype=np.int64)
    context = np.zeros((len(previous), context_size(num_actions)), dtype=np.float32)
    some = previous != NO_ACTION
    context[np.flatnonzero(some), previous[some]] = 1.0
    context[:, num_actions : num_actions + 2] = np.stack(_steps(held, max_hold_steps), axis=1)
    context[:, num_actions + 2 :] = np.stack(_steps(since_target, max_hold_steps), axis=1)
    return context


def demo_context(
    game: str, observations: np.ndarray, actions: np.ndarray, episode_index: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(previous action, steps it was held, steps since a new target) before each step of flat
    demonstrations (the `Transitions` arrays): what the person was doing, and what they had
    seen, when they chose each action."""
    actions = np.asarray(actions, dtype=np.int64).reshape(-1)
    episode_index = np.asarray(episode_index).reshape(-1)
    observations = np.asarray(observations).reshape(len(actions), -1)
    previous = np.full(len(actions), NO_ACTION, dtype=np.int64)
    held = np.zeros(len(actions), dtype=np.int64)
    since = np.zeros(len(actions), dtype=np.int64)
    same_episode = np.zeros(len(actions), dtype=bool)
    same_episode[1:] = episode_index[1:] == episode_index[:-1]
    appeared = np.zeros(len(actions), dtype=bool)
    appeared[1:] = target_appeared(game, observations[:-1], observations[1:])
    for step in range(1, len(actions)):
        if not same_episode[step]:
            continue
        previous[step] = actions[step - 1]
        held[step] = held[step - 1] + 1 if actions[step - 1] == previous[step - 1] else 1
        since[step] = 0 if appeared[step] else since[step - 1] + 1
    return previous, held, since


def output_size(design: str, num_actions: int) -> int:
    """The network's outputs: one logit per action, and for `"hold"` the change logit first."""
    return num_actions + 1 if design == "hold" else num_actions


def _kept(previous: torch.Tensor, num_actions: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Which rows had a previous action (n,), and the one-hot of it (n, actions; all False at
    an episode's first step)."""
    has_previous = previous != NO_ACTION
    return has_previous, F.one_hot(previous.clamp(min=0), num_actions).bool() & has_previous[
        :, None
    ]


def action_log_probs(outputs: torch.Tensor, previous: torch.Tensor, design: str) -> torch.Tensor:
    """(n, actions) log-probabilities of each action given the context, from the network's
    outputs and the previous actions (n,) (`NO_ACTION` at an episode's first step)."""
    if design == "context":
        return F.log_softmax(outputs, dim=1)
    if design != "hold":
        raise ValueError(f"no timed design {design!r}; timed designs are {TIMED_DESIGNS}")
    change, logits = outputs[:, 0], outputs[:, 1:]
    has_previous, keep_mask = _kept(previous, logits.shape[1])
    choice = F.log_softmax(logits.masked_fill(keep_mask, float("-inf")), dim=1)
    changed = torch.where(has_previous[:, None], F.logsigmoid(change)[:, None] + choice, choice)
    return torch.where(keep_mask, F.logsigmoid(-change)[:, None].expand_as(changed), changed)


def teacher_targets(
    log_probs: torch.Tensor,
    previous: torch.Tensor,
    teacher_q_values: torch.Tensor,
    temperature: float,
) -> torch.Tensor:
    """The teacher's labels given the context (module docstring): keep the previous action with
    the student's own (detached) probability of keeping it, times how good the teacher finds it
    (its softmax(Q/T) share over its best action's, 1 for its best); the rest shared as
    softmax(Q/T) shares it among the other actions. softmax(Q/T) itself at an episode's first
    step."""
    scaled = teacher_q_values.detach() / temperature
    teacher = F.softmax(scaled, dim=1)
    has_previous, keep_mask = _kept(previous, teacher.shape[1])
    # exp((Q(s, previous) − max Q(s, ·)) / T): the held action's share over the best one's.
    held_share = torch.exp(
        (scaled * keep_mask).sum(dim=1, keepdim=True) - scaled.max(dim=1, keepdim=True).values
    )
    others = F.softmax(scaled.masked_fill(keep_mask, float("-inf")), dim=1)
    keep = (log_probs.detach().exp() * keep_mask).sum(dim=1, keepdim=True) * held_share
    timed = keep_mask * keep + (1.0 - keep) * others
    return torch.where(has_previous[:, None], timed, teacher)


def timed_loss(
    outputs: torch.Tensor,
    previous: torch.Tensor,
    human_actions: torch.Tensor,
    teacher_q_values: torch.Tensor,
    alpha: float,
    temperature: float,
    design: str,
) -> torch.Tensor:
    """L_mix of a timed student (module docstring): α · CE(teacher given the context) +
    (1 − α) · NLL(human action)."""
    log_probs = action_log_probs(outputs, previous, design)
    human_term = F.nll_loss(log_probs, human_actions)
    if alpha == 0.0:
        return human_term
    targets = teacher_targets(log_probs, previous, teacher_q_values, temperature)
    teacher_term = -(targets * log_probs).sum(dim=1).mean()
    return alpha * teacher_term + (1.0 - alpha) * human_term


def previous_actions(actions: np.ndarray, episode_index: np.ndarray) -> np.ndarray:
    """The action before each step of flat demonstrations (zeros at each episode's first step),
    as float32: (n, action dims) from actions (n, action dims) and episode indices (n,)."""
    actions = np.asarray(actions, dtype=np.float32).reshape(len(actions), -1)
    episode_index = np.asarray(episode_index).reshape(-1)
    previous = np.zeros_like(actions)
    same_episode = episode_index[1:] == episode_index[:-1]
    previous[1:][same_episode] = actions[:-1][same_episode]
    return previous


def with_previous_actions(observations: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """A `"previous_action"` student's input: each observation with the previous action (unit
    box) appended, float32."""
    return np.concatenate(
        [np.asarray(observations, dtype=np.float32), np.asarray(previous, dtype=np.float32)],
        axis=-1,
    )


def previous_action_space(observation_space: spaces.Box, action_space: spaces.Box) -> spaces.Box:
    """The observation space of `with_previous_actions`: the observation's bounds, then the unit
    box of the action."""
    ones = np.ones(action_space.shape, dtype=np.float32)
    return spaces.Box(
        low=np.concatenate([observation_space.low.astype(np.float32), -ones]),
        high=np.concatenate([observation_space.high.astype(np.float32), ones]),
        dtype=np.float32,
    )


class PreviousActionVectorEnv(gym.vector.VectorWrapper):
    """A NEXT_STEP vector env of Box actions whose observations carry the action each sub-env
    took at the previous step, in the unit box (`with_previous_actions`): zeros after a reset,
    and on the step that resets a sub-env (its action is ignored there)."""

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        super().__init__(env)
        obs_space, act_space = env.single_observation_space, env.single_action_space
        if not isinstance(obs_space, spaces.Box) or not isinstance(act_space, spaces.Box):
            raise ValueError(f"previous actions need Box spaces, got {obs_space} and {act_space}")
        self.single_observation_space = previous_action_space(obs_space, act_space)
        self.observation_space = batch_space(self.single_observation_space, env.num_envs)
        self._unit_space = act_space
        self._previous = np.zeros((env.num_envs, *act_space.shape), dtype=np.float32)
        self._resetting = np.zeros(env.num_envs, dtype=bool)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._previous[:] = 0.0
        self._resetting[:] = False
        return with_previous_actions(obs, self._previous), info

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        unit = action_to_unit(np.asarray(actions), self._unit_space)
        self._previous = np.where(self._resetting[:, None], 0.0, unit).astype(np.float32)
        self._resetting = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        return with_previous_actions(obs, self._previous), rewards, terminated, truncated, info


@dataclass
class TimedState:
    """What a timed student carries from one step to the next, for a batch of episodes: its
    previous actions and how long it held them, the steps since a new target, and the last
    observations (to see the next target appear)."""

    game: str
    num_actions: int
    previous: np.ndarray
    held: np.ndarray
    since_target: np.ndarray
    last_observations: np.ndarray | None = None

    @classmethod
    def fresh(cls, game: str, num_actions: int, batch: int) -> TimedState:
        return cls(
            game,
            num_actions,
            np.full(batch, NO_ACTION, dtype=np.int64),
            np.zeros(batch, dtype=np.int64),
            np.zeros(batch, dtype=np.int64),
        )

    def context(self, observations: np.ndarray) -> np.ndarray:
        """The context before acting on these observations (the steps since a new target
        counted up to them)."""
        flat = np.asarray(observations).reshape(len(observations), -1)
        if self.last_observations is not None:
            appeared = target_appeared(self.game, self.last_observations, flat)
            started = self.previous == NO_ACTION
            self.since_target = np.where(appeared | started, 0, self.since_target + 1)
        self.last_observations = flat.copy()
        return hold_features(self.previous, self.held, self.since_target, self.num_actions)

    def start_episodes(self, starting: np.ndarray) -> None:
        """Forget the context of the rows whose episodes start at the next step."""
        self.previous[starting] = NO_ACTION
        self.held[starting] = 0
        self.since_target[starting] = 0

    def advance(self, actions: np.ndarray) -> None:
        """Take the actions just chosen (indices from 0) into the context."""
        kept = actions == self.previous
        self.held = np.where(kept, self.held + 1, 1)
        self.previous = actions.astype(np.int64)


__all__ = [
    "MAX_HOLD_STEPS",
    "PreviousActionVectorEnv",
    "previous_action_space",
    "previous_actions",
    "with_previous_actions",
    "NO_ACTION",
    "TIMED_DESIGNS",
    "TIMING_DESIGNS",
    "TimedState",
    "action_log_probs",
    "check_design",
    "context_size",
    "demo_context",
    "hold_features",
    "gopher_side",
    "nearest_car_m",
    "output_size",
    "target_appeared",
    "teacher_targets",
    "timed_loss",
]
