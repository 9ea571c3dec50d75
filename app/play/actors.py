"""Actors: what makes people, scripted bots and trained policies go through the same door.

Each tick a `PlaySession` asks its actor for a `Decision` (the env action and what it was based
on):

- `HumanActor`: the keys a person holds (set by `input` messages), through the game's key map;
- `BotActor`: a scripted demonstrator's held keys, through the same key map;
- `PolicyActor`: a trained policy's `act(observation)`, at the policy's own control rate;
- `ReplayActor`: the actions of a recorded episode, one per tick, in order (the games are
  deterministic from seed and actions, so a session reset with the episode's seed shows the
  recorded play again).

Only a person's actor takes `input` messages (`takes_input`); the others refuse them, and
`release_all()` (the socket dropped) does nothing for them. An actor that has nothing more to
play (a replay past its last recorded action) says so with `exhausted`; the session then ends.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from agents.control_rate import play_ticks_per_decision
from games import GameSpec


def env_action(stored: Any) -> Any:
    """A stored action (JSON) as the env takes it: continuous actions back to float32."""
    if isinstance(stored, list):
        return np.asarray(stored, dtype=np.float32)
    return stored


@dataclass(frozen=True)
class Decision:
    """An actor's answer for one tick: the env action and what it was based on."""

    action: Any
    input_id: int = 0
    """The newest input id in effect (0 when no input message drives the actor)."""
    seen_seq: int = 0
    """The seq of the newest frame on the player's screen when that input was made."""
    keys: tuple[str, ...] = ()


class Actor(Protocol):
    source: str
    """`human`, `bot` or `policy`: stored with the episode, so bot data never passes as human."""
    name: str | None
    policy_id: int | None
    """The `policies` row of a trained policy's episodes; None for people and bots."""
    takes_input: bool
    """Whether `input` messages drive this actor (a person's); False for bots and policies."""
    input_id: int
    """The id of the newest input applied (always 0 for an actor that takes no input)."""

    @property
    def exhausted(self) -> bool:
        """True once the actor has no further action (a replay at its end); False for the rest."""
        ...

    def apply_input(
        self, input_id: int, keys: Sequence[str], axes: Sequence[float] | None, seen: int
    ) -> None:
        """Apply an `input` message; ValueError if the actor refuses it (its key map would, or
        it takes no input)."""
        ...

    def release_all(self) -> None:
        """Release whatever the player holds (the socket dropped: nobody is holding it)."""
        ...

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None: ...

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision: ...


class HumanActor:
    """A person: the held-key set and gamepad axes of the latest `input` message."""

    source = "human"
    name: str | None = None
    policy_id: int | None = None
    takes_input = True
    exhausted = False

    def __init__(self, spec: GameSpec) -> None:
        self.key_map = spec.make_key_map()
        self.keys: frozenset[str] = frozenset()
        self.axes: tuple[float, ...] | None = None
        self.input_id = 0
        self.seen_seq = 0

    def set_input(
        self, input_id: int, keys: Sequence[str], axes: Sequence[float] | None, seen: int
    ) -> None:
        self.input_id = input_id
        self.keys = frozenset(keys)
        self.axes = tuple(axes) if axes is not None else None
        self.seen_seq = seen

    def check(self, keys: Sequence[str], axes: Sequence[float] | None) -> None:
        """Raise ValueError if the key map would refuse this input (e.g. the wrong number of
        axes); tried on a copy, since a key map may carry state."""
        copy.deepcopy(self.key_map)(frozenset(keys), axes)

    def apply_input(
        self, input_id: int, keys: Sequence[str], axes: Sequence[float] | None, seen: int
    ) -> None:
        """`check`, then `set_input`: a refused input leaves the held keys as they were."""
        self.check(keys, axes)
        self.set_input(input_id, keys, axes, seen)

    def release_all(self) -> None:
        """Release every key (the socket dropped: nobody is holding them any more)."""
        self.keys = frozenset()
        self.axes = None

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None:
        self.key_map.reset()

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision:
        action = self.key_map(self.keys, self.axes)
        return Decision(action, self.input_id, self.seen_seq, tuple(sorted(self.keys)))


class _NoInput:
    """What an actor that no `input` message drives has of the input side: nothing to hold."""

    takes_input = False
    input_id = 0
    exhausted = False

    def apply_input(
        self, input_id: int, keys: Sequence[str], axes: Sequence[float] | None, seen: int
    ) -> None:
        raise ValueError(f"a {type(self).__name__} takes no input")

    def release_all(self) -> None:
        """Nothing to release: a program decides afresh every tick."""


class BotActor(_NoInput):
    """A scripted demonstrator of the game, playing through the key map a person uses."""

    source = "bot"
    policy_id: int | None = None

    def __init__(self, spec: GameSpec, bot_name: str, seed: int | None = None) -> None:
        if bot_name not in spec.bots:
            raise ValueError(
                f"game {spec.name!r} has no bot {bot_name!r}; it has {sorted(spec.bots)}"
            )
        self.name = bot_name
        self.bot = spec.bots[bot_name]()
        self.key_map = spec.make_key_map()
        self.seed = seed

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None:
        self.bot.reset(self.seed)
        self.key_map.reset()

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision:
        keys = self.bot.held_keys(observation, info)
        return Decision(self.key_map(keys), keys=tuple(sorted(keys)))


class PolicyActor(_NoInput):
    """A trained policy (an object with `act(observation)`, e.g. `agents.policy.load_policy`),
    at its own control rate: it decides at every `ticks_per_decision`-th tick of the play env
    and holds that action in between (`agents.control_rate.play_ticks_per_decision`: a Gopher
    policy of agent steps decides every 4 frames, as on its agent env; one that learnt from 60 Hz
    demos every frame). An object without policy metadata decides every tick."""

    source = "policy"

    def __init__(self, policy: Any, name: str, policy_id: int | None = None) -> None:
        self.policy = policy
        self.name: str | None = name
        self.policy_id = policy_id
        metadata = getattr(policy, "metadata", None)
        self.ticks_per_decision = (
            play_ticks_per_decision(policy) if isinstance(metadata, Mapping) else 1
        )
        self._tick = 0
        self._action: Any = None

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None:
        self._tick = 0
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision:
        if self._tick % self.ticks_per_decision == 0:
            self._action = self.policy.act(observation)
        self._tick += 1
        return Decision(self._action)


class ReplayActor(_NoInput):
    """A recorded episode played again: its actions, one per tick, as the env took them.

    Reset the session with the episode's seed; the observations then follow the recorded ones
    step for step. `keys` (the held keys recorded with each step, if any) are passed on in the
    decisions. Once every action is played the actor is `exhausted`.
    """

    source = "replay"
    policy_id: int | None = None

    def __init__(
        self,
        actions: Sequence[Any],
        name: str,
        keys: Sequence[Sequence[str]] | None = None,
    ) -> None:
        self.actions = list(actions)
        self.keys = [tuple(held) for held in keys] if keys is not None else None
        self.name: str | None = name
        self.index = 0

    @property
    def exhausted(self) -> bool:  # type: ignore[override]
        return self.index >= len(self.actions)

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None:
        self.index = 0

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision:
        if self.exhausted:
            raise RuntimeError(f"replay {self.name} has no action left")
        action = self.actions[self.index]
        keys = self.keys[self.index] if self.keys is not None else ()
        self.index += 1
        return Decision(action, keys=tuple(sorted(keys)))
