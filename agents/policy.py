"""Policy files: a trained network plus everything needed to run it and to know where it came from.

A policy file is one `torch.save` archive holding

- `state_dict`: the network's weights (tensors only, so it loads with `weights_only=True`);
- `metadata`: a JSON string (readable with any JSON tool once extracted, see
  `read_policy_metadata`) with these fields:

| field               | meaning                                                                 |
|---------------------|-------------------------------------------------------------------------|
| `format_version`    | version of this layout (`FORMAT_VERSION`)                               |
| `game`              | game name (`games.GAMES` key, e.g. `"apple"`)                           |
| `env_id`            | Gymnasium id the policy was trained on (e.g. `"humanlike/Apple-v0"`)    |
| `observation_space` | the single-env observation space, as `space_to_dict` writes it          |
| `action_space`      | the single-env action space, as `space_to_dict` writes it               |
| `algorithm`         | `"dqn"`, `"distill"`, ...                                               |
| `outputs`           | what the network returns: `"q_values"`, `"logits"` or `"actions"`       |
| `network`           | the spec `agents.networks.build_network` rebuilds the module from       |
| `alpha`             | trade-off α of a hybrid (0 = behaviour cloning), else null              |
| `temperature`       | distillation temperature T, else null                                   |
| `hyperparameters`   | the training configuration, as a JSON object                            |
| `demo_episode_ids`  | ids of the demonstration episodes trained on (empty for pure RL)        |
| `timing`            | a timed student's design, observation scale and longest hold counted    |
|                     | (`agents.timing`; a continuous one's `{"design": "previous_action"}`);  |
|                     | null (or absent, in older files) for Markov policies                    |
| `frame_skip`        | the game's frames each decision lasts, the rate it learnt at            |
|                     | (`agents.control_rate`); absent in older files: 4 on Gopher, else 1     |
| `code_version`      | `git describe` of the code that trained it, else the package version    |
| `created_at`        | UTC time of saving, ISO 8601                                            |

Reading a file (`read_policy_metadata`, `load_policy`) checks every field of its metadata
(`METADATA_FIELDS`, `OPTIONAL_FIELDS`, the spaces), and loading builds the network its spec
describes on torch's meta device first and compares it with the stored weights: a file that is
not what this code writes (hand-made, damaged or hostile) is a ValueError naming the field,
before any memory is spent on it.

`load_policy(path)` returns a `Policy` whose `act(observation)` takes one observation or a batch
as the env returns it and answers one action or an array of actions (`"q_values"`: the greedy
arg-max; `"logits"`: a sample of softmax(logits), the stochastic policy a distilled student is,
seeded by `Policy.seed`; for Box actions, `"actions"` networks answer the action itself in [-1, 1],
clipped and rescaled to the action bounds: the DDPG actor's μ(s), a Gaussian policy's mean).
A policy acts in any env of its game whose spaces match its own (`Policy.check_spaces`); loading
it for another game is an error.

A timed student (`timing` set) carries its previous action and how long it has held it from one
`act` to the next, one context per row of the batch (`agents.timing.TimedState`; a continuous
`"previous_action"` student, the racer's, its previous unit-box action alone): `reset()`
forgets every row's context, `start_episodes(mask)` those of the rows whose episodes start at the
next `act`. Whoever plays it across episodes says so; every runner here does.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata as package_metadata
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from agents import timing
from agents.control_rate import check_frame_skip, default_frame_skip, frame_skip_of
from agents.networks import build_network, resolve_device

FORMAT_VERSION = 1
NETWORK_OUTPUTS = ("q_values", "logits", "actions")


def space_to_dict(space: spaces.Space) -> dict[str, Any]:
    """A JSON-able description of a Discrete or Box space (uniform bounds kept as one number)."""
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.Box):

        def bound(values: np.ndarray) -> float | list[Any]:
            flat = values.reshape(-1)
            return float(flat[0]) if np.all(flat == flat[0]) else values.tolist()

        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": str(space.dtype),
            "low": bound(space.low),
            "high": bound(space.high),
        }
    raise ValueError(f"policy files describe Discrete and Box spaces, got {space}")


def space_from_dict(description: Mapping[str, Any]) -> spaces.Space:
    if description["type"] == "Discrete":
        return spaces.Discrete(description["n"], start=description["start"])
    if description["type"] == "Box":
        dtype = np.dtype(description["dtype"])
        shape = tuple(description["shape"])
        low = np.broadcast_to(np.asarray(description["low"], dtype=np.float64), shape)
        high = np.broadcast_to(np.asarray(description["high"], dtype=np.float64), shape)
        return spaces.Box(low=low.astype(dtype), high=high.astype(dtype), shape=shape, dtype=dtype)
    raise ValueError(f"unknown space type {description['type']!r}")


def code_version() -> str:
    """`git describe --always --dirty` of the checkout this module lives in, else the installed
    package version."""
    try:
        described = subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        return described.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        try:
            return package_metadata.version("humanlike")
        except package_metadata.PackageNotFoundError:
            return "unknown"


@dataclass
class Policy:
    """A network ready to act, with its metadata (see the module docstring for the fields)."""

    network: nn.Module
    metadata: dict[str, Any]
    device: torch.device

    def __post_init__(self) -> None:
        self.network.to(self.device).eval()
        self.generator = torch.Generator(device=self.device).manual_seed(0)
        self.observation_space = space_from_dict(self.metadata["observation_space"])
        self.action_space = space_from_dict(self.metadata["action_space"])
        self._timed_state: timing.TimedState | None = None
        self._previous_actions: np.ndarray | None = None

    @property
    def game(self) -> str:
        return self.metadata["game"]

    @property
    def frame_skip(self) -> int:
        """The game's frames each of its decisions lasts (`agents.control_rate.frame_skip_of`)."""
        return frame_skip_of(self.metadata)

    @property
    def timing(self) -> dict[str, Any] | None:
        """The timed student's settings (module docstring), None for a Markov policy."""
        return self.metadata.get("timing")

    def seed(self, seed: int) -> None:
        """Seed the sampling of a `"logits"` policy's actions."""
        self.generator.manual_seed(seed)

    def reset(self) -> None:
        """Forget a timed student's context: the next `act` starts every row's episode."""
        self._timed_state = None
        self._previous_actions = None

    def start_episodes(self, starting: np.ndarray) -> None:
        """Forget the context of the rows (a boolean mask over the batch) whose episodes start
        at the next `act`."""
        starting = np.asarray(starting, dtype=bool)
        if self._timed_state is not None and len(self._timed_state.previous) == len(starting):
            self._timed_state.start_episodes(starting)
        if self._previous_actions is not None and len(self._previous_actions) == len(starting):
            self._previous_actions[starting] = 0.0

    def check_spaces(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """Raise ValueError unless an env with these single-env spaces can be played."""
        if space_to_dict(observation_space) != self.metadata["observation_space"]:
            raise ValueError(
                f"policy for {self.game!r} expects observations {self.observation_space}, "
                f"the env gives {observation_space}"
            )
        if space_to_dict(action_space) != self.metadata["action_space"]:
            raise ValueError(
                f"policy for {self.game!r} answers actions in {self.action_space}, "
                f"the env takes {action_space}"
            )

    def check_env(self, env: gym.Env | gym.vector.VectorEnv) -> None:
        """`check_spaces` for a single env or a vector env."""
        if isinstance(env, gym.vector.VectorEnv):
            self.check_spaces(env.single_observation_space, env.single_action_space)
        else:
            self.check_spaces(env.observation_space, env.action_space)

    def outputs(self, observations: np.ndarray | torch.Tensor) -> torch.Tensor:
        """The network's outputs (Q-values or logits) for a batch of observations, without
        gradient; a timed student has none without its context."""
        if self.timing is not None:
            raise ValueError(
                f"policy for {self.game!r} is a timed student ({self.timing['design']!r}): its "
                "outputs depend on what it did before, so it can act but not be a teacher"
            )
        batch = torch.as_tensor(np.asarray(observations), device=self.device)
        with torch.no_grad():
            return self.network(batch)

    def act(self, observation: np.ndarray) -> int | np.ndarray:
        """The action for one observation (an int), or actions for a batch (an array): greedy
        for `"q_values"`, sampled from softmax(logits) for `"logits"`."""
        observation = np.asarray(observation)
        expected = self.observation_space.shape
        if observation.shape == expected:
            batch_action = self._act_batch(observation[None])[0]
            return batch_action if self.metadata["outputs"] == "actions" else int(batch_action)
        return self._act_batch(observation)

    def _act_batch(self, observation: np.ndarray) -> np.ndarray:
        expected = self.observation_space.shape
        if observation.shape[1:] != expected:
            raise ValueError(
                f"observation of shape {observation.shape} is neither one observation "
                f"{expected} nor a batch of them"
            )
        if isinstance(self.action_space, spaces.Box) and self.metadata["outputs"] == "actions":
            if self.timing is not None:
                unit = self._act_after_previous(observation)
            else:
                unit = self.outputs(observation).clamp(-1.0, 1.0).cpu().numpy()
            low, high = self.action_space.low, self.action_space.high
            return (low + (unit + 1.0) * (high - low) / 2).astype(self.action_space.dtype)
        if not isinstance(self.action_space, spaces.Discrete):
            raise ValueError(f"acting in {self.action_space} is not supported")
        if self.timing is not None:
            return self._act_timed(observation) + int(self.action_space.start)
        outputs = self.outputs(observation)
        if self.metadata["outputs"] == "logits":
            probabilities = torch.softmax(outputs, dim=1)
            chosen = torch.multinomial(probabilities, 1, generator=self.generator).squeeze(1)
        else:
            chosen = outputs.argmax(dim=1)
        return chosen.cpu().numpy() + int(self.action_space.start)

    def _act_after_previous(self, observation: np.ndarray) -> np.ndarray:
        """A `"previous_action"` student's unit-box actions: its network reads each row's
        observation with the action that row took at the previous `act` (zeros at an episode's
        first step), which then becomes the new one."""
        assert isinstance(self.action_space, spaces.Box) and self.timing is not None
        if self.timing.get("design") != "previous_action":
            raise ValueError(f"no continuous timed design {self.timing.get('design')!r}")
        previous = self._previous_actions
        if previous is None or len(previous) != len(observation):
            previous = np.zeros((len(observation), *self.action_space.shape), dtype=np.float32)
        inputs = timing.with_previous_actions(observation.reshape(len(observation), -1), previous)
        with torch.no_grad():
            unit = self.network(torch.as_tensor(inputs, device=self.device)).clamp(-1.0, 1.0)
        self._previous_actions = unit.cpu().numpy().astype(np.float32)
        return self._previous_actions

    def _act_timed(self, observation: np.ndarray) -> np.ndarray:
        """A timed student's actions (indices from 0): sampled from its distribution given each
        row's context, which then takes them in."""
        assert isinstance(self.action_space, spaces.Discrete) and self.timing is not None
        num_actions = int(self.action_space.n)
        state = self._timed_state
        if state is None or len(state.previous) != len(observation):
            state = timing.TimedState.fresh(self.game, num_actions, len(observation))
            self._timed_state = state
        scaled = np.asarray(observation, dtype=np.float32).reshape(len(observation), -1)
        scaled = scaled * np.float32(self.timing["observation_scale"])
        inputs = np.concatenate([scaled, state.context(observation)], axis=1)
        with torch.no_grad():
            outputs = self.network(torch.as_tensor(inputs, device=self.device))
            previous = torch.as_tensor(state.previous, device=self.device)
            log_probs = timing.action_log_probs(outputs, previous, self.timing["design"])
            chosen = torch.multinomial(log_probs.exp(), 1, generator=self.generator).squeeze(1)
        actions = chosen.cpu().numpy()
        state.advance(actions)
        return actions


def make_policy(
    network: nn.Module,
    *,
    game: str,
    env_id: str,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    algorithm: str,
    outputs: str,
    network_spec: Mapping[str, Any],
    hyperparameters: Mapping[str, Any],
    alpha: float | None = None,
    temperature: float | None = None,
    demo_episode_ids: Sequence[str | int] = (),
    device: str = "cpu",
    timing: Mapping[str, Any] | None = None,
    frame_skip: int | None = None,
) -> Policy:
    """A trained network with its metadata (see the module docstring), ready to act or save;
    `frame_skip` is the rate it learnt at (default: its game's, `default_frame_skip`)."""
    if not game:
        raise ValueError("a policy needs the name of its game")
    frame_skip = check_frame_skip(
        game, default_frame_skip(game) if frame_skip is None else frame_skip
    )
    if outputs not in NETWORK_OUTPUTS:
        raise ValueError(f"outputs must be one of {NETWORK_OUTPUTS}, got {outputs!r}")
    policy_metadata = {
        "format_version": FORMAT_VERSION,
        "game": game,
        "env_id": env_id,
        "observation_space": space_to_dict(observation_space),
        "action_space": space_to_dict(action_space),
        "algorithm": algorithm,
        "outputs": outputs,
        "network": dict(network_spec),
        "alpha": alpha,
        "temperature": temperature,
        "hyperparameters": json.loads(json.dumps(dict(hyperparameters))),
        "demo_episode_ids": list(demo_episode_ids),
        "timing": dict(timing) if timing is not None else None,
        "frame_skip": frame_skip,
        "code_version": code_version(),
        "created_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    return Policy(network=network, metadata=policy_metadata, device=resolve_device(device))


def save_policy(policy: Policy, path: str | Path) -> Path:
    """Write a policy file (see the module docstring) and return its path."""
    weights = policy.network.state_dict()
    state_dict = {name: tensor.detach().cpu() for name, tensor in weights.items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save({"metadata": json.dumps(policy.metadata), "state_dict": state_dict}, buffer)
    path.write_bytes(buffer.getvalue())
    return path


def _read_archive(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy file at {path}")
    try:
        archive = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for a file that is not its archive
        raise ValueError(f"{path} is not a policy file: {error}") from error
    if not isinstance(archive, dict) or set(archive) != {"metadata", "state_dict"}:
        raise ValueError(f"{path} is not a policy file: missing metadata or state_dict")
    return archive


def _number_or_null(value: Any) -> bool:
    return value is None or (isinstance(value, int | float) and not isinstance(value, bool))


METADATA_FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "game": ("a game's name", lambda value: isinstance(value, str) and bool(value)),
    "env_id": ("a Gymnasium id", lambda value: isinstance(value, str)),
    "algorithm": ("a name", lambda value: isinstance(value, str)),
    "outputs": (f"one of {NETWORK_OUTPUTS}", lambda value: value in NETWORK_OUTPUTS),
    "network": ("a network spec (an object)", lambda value: isinstance(value, dict)),
    "observation_space": ("a space (an object)", lambda value: isinstance(value, dict)),
    "action_space": ("a space (an object)", lambda value: isinstance(value, dict)),
    "alpha": ("a number or null", _number_or_null),
    "temperature": ("a number or null", _number_or_null),
    "hyperparameters": ("an object", lambda value: isinstance(value, dict)),
    "demo_episode_ids": (
        "a list of ids",
        lambda value: (
            isinstance(value, list)
            and all(isinstance(item, str | int) and not isinstance(item, bool) for item in value)
        ),
    ),
}
"""The fields every policy file's metadata has, what each must be, and its check; `timing`
(an object or null), `frame_skip` (a positive integer or null) and `code_version` and
`created_at` (text or null) may be absent."""
OPTIONAL_FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "timing": ("an object or null", lambda value: value is None or isinstance(value, dict)),
    "frame_skip": (
        "a positive integer or null",
        lambda value: value is None or (isinstance(value, int) and not isinstance(value, bool)),
    ),
    "code_version": ("text or null", lambda value: value is None or isinstance(value, str)),
    "created_at": ("text or null", lambda value: value is None or isinstance(value, str)),
}


def _metadata_of(archive: Mapping[str, Any], path: str | Path) -> dict[str, Any]:
    """The archive's metadata, checked field by field: a file whose metadata is not what this
    code writes (hand-made, damaged or hostile) is a ValueError naming the field, never a
    `KeyError` or `TypeError` deep inside whatever read it."""
    text = archive["metadata"]
    try:
        policy_metadata = json.loads(text) if isinstance(text, str) else None
    except ValueError:
        policy_metadata = None
    if not isinstance(policy_metadata, dict):
        raise ValueError(f"{path} is not a policy file: its metadata is not a JSON object")
    if policy_metadata.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} has policy format {str(policy_metadata.get('format_version'))[:40]!r}, "
            f"this code reads {FORMAT_VERSION}"
        )
    for name, (wanted, fits) in METADATA_FIELDS.items():
        if name not in policy_metadata or not fits(policy_metadata[name]):
            raise ValueError(f"{path}: metadata field {name} must be {wanted}")
    for name, (wanted, fits) in OPTIONAL_FIELDS.items():
        if not fits(policy_metadata.get(name)):
            raise ValueError(f"{path}: metadata field {name} must be {wanted}")
    if policy_metadata.get("frame_skip") is not None:
        try:
            check_frame_skip(policy_metadata["game"], policy_metadata["frame_skip"])
        except ValueError as error:
            raise ValueError(f"{path}: metadata field {error}") from None
    for name in ("observation_space", "action_space"):
        try:
            space_from_dict(policy_metadata[name])
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path}: metadata field {name} is no space: {error!r}") from None
    return policy_metadata


def read_policy_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata of a policy file, without building its network."""
    return _metadata_of(_read_archive(path), path)


def load_policy(path: str | Path, *, game: str | None = None, device: str = "cpu") -> Policy:
    """Load a policy file to act on `device` ("auto", "cpu" or "cuda"); with `game`, refuse a
    policy trained for another game."""
    archive = _read_archive(path)
    policy_metadata = _metadata_of(archive, path)
    if game is not None and policy_metadata["game"] != game:
        raise ValueError(
            f"policy {Path(path).name} was trained for game {policy_metadata['game']!r}, "
            f"not {game!r}"
        )
    network = _network_of(policy_metadata["network"], archive["state_dict"], path)
    return Policy(network=network, metadata=policy_metadata, device=resolve_device(device))


def _network_of(spec: dict[str, Any], weights: Any, path: str | Path) -> nn.Module:
    """The network `spec` describes, holding `weights`. Built first on torch's meta device (no
    memory), so that a spec that does not fit the file's weights (a hand-made or hostile one,
    say of a billion units) is refused before anything is allocated."""
    try:
        with torch.device("meta"):
            shapes = {
                name: tuple(tensor.shape)
                for name, tensor in build_network(spec).state_dict().items()
            }
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{path}: metadata field network is no network spec: {error!r}") from None
    stored = (
        {name: tuple(tensor.shape) for name, tensor in weights.items()}
        if isinstance(weights, dict) and all(isinstance(t, torch.Tensor) for t in weights.values())
        else None
    )
    if stored != shapes:
        raise ValueError(f"{path}: the weights are not those of the network its metadata describes")
    network = build_network(spec)
    network.load_state_dict(weights)
    return network
