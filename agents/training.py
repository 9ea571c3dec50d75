"""The one shape every trainer has: what it reports, when it stops, how it resumes, what it returns.

Every trainer (`agents.dqn`, `agents.ddpg`, `agents.trpo`, `agents.distill`, `agents.gail`) is

    train(config, demos=None, *, progress=None, should_stop=None, checkpoint=None, ...)
        -> TrainResult

- `progress(Progress)` is called after each unit of work (a logged block of env steps, a TRPO
  iteration, an epoch) with the fraction done, the phase, the speed and the newest point of the
  learning curve;
- `should_stop()` is asked between units; once it answers True the trainer saves a checkpoint
  (if it has one), and returns early with `TrainResult.stopped` set;
- `checkpoint` (a `Checkpoint`) is where the trainer's whole state is saved every few minutes:
  networks, optimisers, replay buffers, random generators and the environments themselves, so
  that a run resumed from it ends with the same policy as a run that was never interrupted
  (bitwise, for envs whose state pickles whole: every NumPy game here; ALE's Gopher restores its
  emulator but not its random stream, so a resumed Gopher run is a valid run, not a replay);
- the `TrainResult` holds the policy, a summary of metrics and the learning curve.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import io
import os
import secrets
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.policy import Policy


@dataclass(frozen=True)
class Progress:
    """How far a training run is."""

    done: float
    """Units of work done: env steps, or epochs for the supervised learners."""
    total: float
    phase: str = "training"
    unit: str = "env_steps"
    steps_per_second: float | None = None
    """Env steps per second of training so far (None for the supervised learners)."""
    point: Mapping[str, float] | None = None
    """The learning-curve point made by this unit of work, if it made one."""

    @property
    def fraction(self) -> float:
        return min(1.0, self.done / self.total) if self.total > 0 else 1.0


ProgressCallback = Callable[[Progress], None]
StopCallback = Callable[[], bool]


@dataclass
class TrainResult:
    policy: Policy
    metrics: dict[str, Any]
    """A summary of the run: env steps, wall seconds, steps/s, and what the trainer adds."""
    curve: list[dict[str, float]] = field(default_factory=list)
    """The learning curve: one point per logged block, iteration or epoch."""
    stopped: bool = False
    """True when `should_stop` ended the run before its budget."""


CHECKPOINT_MAGIC = b"HLCKPT1\n"
MAC_BYTES = 32
_PROCESS_KEY = secrets.token_bytes(32)
"""The key of a `Checkpoint` given none: its checkpoints are trusted by this process only."""


class CheckpointRefused(ValueError):
    """A checkpoint file that this code did not write with this key: it is never unpickled."""


class Checkpoint:
    """A trainer's saved state at `path`: written every `every_s` seconds of training (and when
    the run is stopped), read back to resume. Written to a temporary file and renamed, so a
    crash while saving leaves the previous checkpoint whole.

    A checkpoint holds pickled envs, closures and generators, which no allow-list of types can
    bound, and unpickling runs whatever a pickle says. So the file is signed: `CHECKPOINT_MAGIC`,
    then the HMAC-SHA256 under `key` of the `torch.save` payload that follows, and `load`
    unpickles only a file whose signature is right; any other (planted in a shared artifact
    store, damaged, signed with another key) is a `CheckpointRefused`, its bytes never
    unpickled. The service signs with a key of its secret (`app.tasks.common.checkpoint_of`);
    without `key`, with a key of this process alone. `on_resume(path)` is called once a saved
    state is read back (the job writes the resume in its log), `on_save(path)` once a save is
    in place (the service copies it into its artifact store, where another host resumes it)."""

    def __init__(
        self,
        path: str | Path,
        every_s: float = 300.0,
        *,
        key: bytes | None = None,
        on_resume: Callable[[Path], None] | None = None,
        on_save: Callable[[Path], None] | None = None,
    ) -> None:
        if every_s < 0:
            raise ValueError(f"every_s must be >= 0, got {every_s}")
        self.path = Path(path)
        self.every_s = every_s
        self._key = _PROCESS_KEY if key is None else key
        self._on_resume = on_resume
        self._on_save = on_save
        self._last = time.monotonic()
        self.saves = 0

    def due(self) -> bool:
        return time.monotonic() - self._last >= self.every_s

    def save(self, state: Mapping[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        partial = self.path.with_name(self.path.name + ".partial")
        header = len(CHECKPOINT_MAGIC) + MAC_BYTES
        with open(partial, "w+b") as file:
            file.write(CHECKPOINT_MAGIC + bytes(MAC_BYTES))
            torch.save(dict(state), file)
            file.flush()
            file.seek(header)
            mac = hmac.new(self._key, digestmod=hashlib.sha256)
            for block in iter(lambda: file.read(1 << 20), b""):
                mac.update(block)
            file.seek(len(CHECKPOINT_MAGIC))
            file.write(mac.digest())
            file.flush()
            os.fsync(file.fileno())
        os.replace(partial, self.path)
        if self._on_save is not None:
            self._on_save(self.path)
        self._last = time.monotonic()
        self.saves += 1

    def load(self) -> dict[str, Any] | None:
        """The saved state, or None when there is none yet; `CheckpointRefused` for a file that
        is not signed with this checkpoint's key (read whole first, so that the bytes checked
        are the bytes unpickled)."""
        if not self.path.exists():
            return None
        data = self.path.read_bytes()
        header = len(CHECKPOINT_MAGIC) + MAC_BYTES
        payload = memoryview(data)[header:]
        expected = hmac.new(self._key, payload, digestmod=hashlib.sha256).digest()
        if not data.startswith(CHECKPOINT_MAGIC) or not hmac.compare_digest(
            data[len(CHECKPOINT_MAGIC) : header], expected
        ):
            raise CheckpointRefused(
                f"{self.path} is not a checkpoint signed with this service's key (planted, "
                "damaged, or written with another HUMANLIKE_SECRET_KEY): it is not read; delete "
                "it to start the job afresh"
            )
        state: dict[str, Any] = torch.load(io.BytesIO(payload), weights_only=False)
        if self._on_resume is not None:
            self._on_resume(self.path)
        return state


def generator_states(
    rng: np.random.Generator | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | None = None,
) -> dict[str, Any]:
    """The random state a trainer draws from: torch's global generator, its own ones, and the
    CUDA generator when it trains on CUDA (where replay samples and policy samples are drawn)."""
    cuda = (
        torch.cuda.get_rng_state(device) if device is not None and device.type == "cuda" else None
    )
    return {
        "torch": torch.get_rng_state(),
        "numpy": None if rng is None else rng.bit_generator.state,
        "generator": None if generator is None else generator.get_state(),
        "cuda": cuda,
    }


def restore_generators(
    states: Mapping[str, Any],
    rng: np.random.Generator | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | None = None,
) -> None:
    torch.set_rng_state(states["torch"])
    if rng is not None:
        rng.bit_generator.state = states["numpy"]
    if generator is not None:
        generator.set_state(states["generator"])
    if states.get("cuda") is not None and device is not None:
        torch.cuda.set_rng_state(states["cuda"], device)


def stop_requested(should_stop: StopCallback | None) -> bool:
    return should_stop is not None and should_stop()


def training_metrics(
    env_steps: int, wall_s: float, episode_returns: list[float], **extra: Any
) -> dict[str, Any]:
    """The summary an RL trainer returns: env steps, wall seconds (training only), steps/s, the
    returns of the episodes its envs finished, and what the trainer adds."""
    return {
        "env_steps": env_steps,
        "wall_s": wall_s,
        "steps_per_second": env_steps / wall_s if wall_s > 0 else float("nan"),
        "episode_returns": episode_returns,
        **extra,
    }


def load_checkpoint(checkpoint: Checkpoint | None, config: Any) -> dict[str, Any] | None:
    """The saved state to resume from, if any; refused when it was saved by another config."""
    if checkpoint is None:
        return None
    state = checkpoint.load()
    if state is not None and state["config"] != config_dict(config):
        raise ValueError(f"{checkpoint.path} was saved by a run of another configuration")
    return state


def config_dict(config: Any) -> dict[str, Any]:
    """A trainer's config as the dict its checkpoints are checked against."""
    return dataclasses.asdict(config)


def end_of_unit(
    checkpoint: Checkpoint | None,
    should_stop: StopCallback | None,
    state: Callable[[], dict[str, Any]],
) -> bool:
    """At a boundary between units of work: save `state()` when the checkpoint is due or the run
    is asked to stop; True when it is asked to stop."""
    stop = stop_requested(should_stop)
    if checkpoint is not None and (stop or checkpoint.due()):
        checkpoint.save(state())
    return stop
