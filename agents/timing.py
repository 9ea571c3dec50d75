"""Students that carry time: a discrete policy that knows what it is doing and for how long.

A Markov policy π(a | s), sampled afresh at every step, cannot hold a key: wherever two actions
are near-equally likely it flips between them from one step to the next, and it turns to a new
target at once. People hold a key for a while, wait a moment after something appears, and then
change. A *timed* student sees, beside the observation, its **context**: the action it took at
the previous step (one-hot; zeros at an episode's first step) and how many steps it has held
that action (`hold_features`). With the context it can learn from the demonstrations when a
person keeps going and when they change, and it acts with the same context at run time, carried
from one step to the next by `TimedState`.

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
context* (`teacher_targets`): the student's own (detached) probability of keeping its previous
action, the rest spread over the other actions as the teacher's labels spread it. Its gradient on
the keep probability is zero, so the teacher says where to go and never pulls the student back to
jitter; when to go comes from the person alone.

The context holds no more than `MAX_HOLD_STEPS` of holding (longer holds read as that many).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

TIMING_DESIGNS = ("markov", "context", "hold")
"""`"markov"`: the paper's student, π(a | s) alone; the other two are timed (module docstring)."""
TIMED_DESIGNS = ("context", "hold")
MAX_HOLD_STEPS = 120
"""Holds longer than this many steps (4 s of Apple, 8 s of Gopher's agent steps) read as it."""
NO_ACTION = -1
"""The previous action at an episode's first step."""


def check_design(design: str) -> None:
    if design not in TIMING_DESIGNS:
        raise ValueError(f"timing must be one of {TIMING_DESIGNS}, got {design!r}")


def context_size(num_actions: int) -> int:
    """Entries of the context: the previous action one-hot, and two of holding."""
    return num_actions + 2


def hold_features(
    previous: np.ndarray, held: np.ndarray, num_actions: int, max_hold_steps: int = MAX_HOLD_STEPS
) -> np.ndarray:
    """The context of a batch: (n, `context_size`) float32 from the previous actions (n,) (or
    `NO_ACTION`) and the steps each was held (n,): the one-hot previous action, the hold as a
    share of `max_hold_steps`, and its logarithm log(1 + k) / log(1 + max), which tells short
    holds apart finely."""
    previous = np.asarray(previous, dtype=np.int64)
    held = np.minimum(np.asarray(held, dtype=np.float64), max_hold_steps)
    context = np.zeros((len(previous), context_size(num_actions)), dtype=np.float32)
    some = previous != NO_ACTION
    context[np.flatnonzero(some), previous[some]] = 1.0
    context[:, num_actions] = held / max_hold_steps
    context[:, num_actions + 1] = np.log1p(held) / np.log1p(max_hold_steps)
    return context


def demo_context(actions: np.ndarray, episode_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(previous action, steps it was held) before each step of flat demonstrations (the
    `Transitions` arrays): what the person was doing when they chose each action."""
    actions = np.asarray(actions, dtype=np.int64).reshape(-1)
    episode_index = np.asarray(episode_index).reshape(-1)
    previous = np.full(len(actions), NO_ACTION, dtype=np.int64)
    held = np.zeros(len(actions), dtype=np.int64)
    for step in range(1, len(actions)):
        if episode_index[step] != episode_index[step - 1]:
            continue
        previous[step] = actions[step - 1]
        held[step] = held[step - 1] + 1 if actions[step - 1] == previous[step - 1] else 1
    return previous, held


def output_size(design: str, num_actions: int) -> int:
    """The network's outputs: one logit per action, and for `"hold"` the change logit first."""
    return num_actions + 1 if design == "hold" else num_actions


def action_log_probs(outputs: torch.Tensor, previous: torch.Tensor, design: str) -> torch.Tensor:
    """(n, actions) log-probabilities of each action given the context, from the network's
    outputs and the previous actions (n,) (`NO_ACTION` at an episode's first step)."""
    if design == "context":
        return F.log_softmax(outputs, dim=1)
    if design != "hold":
        raise ValueError(f"no timed design {design!r}; timed designs are {TIMED_DESIGNS}")
    change, logits = outputs[:, 0], outputs[:, 1:]
    has_previous = previous != NO_ACTION
    keep_mask = F.one_hot(previous.clamp(min=0), logits.shape[1]).bool() & has_previous[:, None]
    choice = F.log_softmax(logits.masked_fill(keep_mask, float("-inf")), dim=1)
    changed = torch.where(has_previous[:, None], F.logsigmoid(change)[:, None] + choice, choice)
    return torch.where(keep_mask, F.logsigmoid(-change)[:, None].expand_as(changed), changed)


def teacher_targets(
    log_probs: torch.Tensor,
    previous: torch.Tensor,
    teacher_q_values: torch.Tensor,
    temperature: float,
) -> torch.Tensor:
    """The teacher's labels given the context (module docstring): the student's own detached
    probability of keeping the previous action, the rest shared as softmax(Q/T) shares it among
    the other actions; softmax(Q/T) itself at an episode's first step."""
    teacher = F.softmax(teacher_q_values.detach() / temperature, dim=1)
    has_previous = previous != NO_ACTION
    keep_mask = F.one_hot(previous.clamp(min=0), teacher.shape[1]).bool() & has_previous[:, None]
    others = teacher.masked_fill(keep_mask, 0.0)
    others = others / others.sum(dim=1, keepdim=True).clamp(min=1e-12)
    keep = (log_probs.detach().exp() * keep_mask).sum(dim=1, keepdim=True)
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


@dataclass
class TimedState:
    """What a timed student carries from one step to the next, for a batch of episodes."""

    num_actions: int
    previous: np.ndarray
    held: np.ndarray

    @classmethod
    def fresh(cls, num_actions: int, batch: int) -> TimedState:
        return cls(
            num_actions,
            np.full(batch, NO_ACTION, dtype=np.int64),
            np.zeros(batch, dtype=np.int64),
        )

    def context(self) -> np.ndarray:
        return hold_features(self.previous, self.held, self.num_actions)

    def start_episodes(self, starting: np.ndarray) -> None:
        """Forget the context of the rows whose episodes start at the next step."""
        self.previous[starting] = NO_ACTION
        self.held[starting] = 0

    def advance(self, actions: np.ndarray) -> None:
        """Take the actions just chosen (indices from 0) into the context."""
        kept = actions == self.previous
        self.held = np.where(kept, self.held + 1, 1)
        self.previous = actions.astype(np.int64)


__all__ = [
    "MAX_HOLD_STEPS",
    "NO_ACTION",
    "TIMED_DESIGNS",
    "TIMING_DESIGNS",
    "TimedState",
    "action_log_probs",
    "check_design",
    "context_size",
    "demo_context",
    "hold_features",
    "output_size",
    "teacher_targets",
    "timed_loss",
]
