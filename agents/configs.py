"""The trainers' configs and the one place their bounds are written.

Each config (`DQNConfig`, `DDPGConfig`, `DistillConfig`, `TRPOConfig`, `GAILConfig`) is a
dataclass whose numeric fields carry their bounds as `Annotated[int, Gt(0), Le(...)]` metadata
(annotated-types, which pydantic applies), built from the named types below. A config checks its
fields against them when made (`check_fields`, a `ValueError` naming the field; NumPy scalars
are numbers, bools and NaN are not), and the job kinds' parameter models take the same bounds
from the same fields (`app.jobs.kinds.config_field`), so a bound is written once and a job, a
launch form, the API and the command line refuse a value the trainer would refuse, with pydantic's
422. The trainer modules (`agents.dqn`, ...) import their config from here; this module imports
no torch, so the web process can read the configs.

The limits are what this product can run: steps up to 10 times the paper's longest run, up to
1,024 envs at once, a replay buffer up to twice the paper's 1e6, up to 8 hidden layers of up to
4,096 units, and seeds below 2^63 (a run adds offsets to its seed, torch refuses seeds from 2^64).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from annotated_types import BaseMetadata, Ge, Gt, Le, Lt, MaxLen

from games import spec_for_env

SEED_LIMIT = 2**63
MAX_ENV_STEPS = 100_000_000
MAX_NUM_ENVS = 1_024
MAX_BUFFER_SIZE = 2_000_000
MAX_BATCH_SIZE = 65_536
MAX_EPOCHS = 10_000
MAX_REPEATS = 1_024
"""Updates per step, n-step returns, iterations of an inner loop."""
MAX_HIDDEN_LAYERS = 8
MAX_WIDTH = 4_096
MAX_EPISODES = 100_000
PAPER_TEST_FRACTION = 1_500 / 16_000
"""The paper's test frames: 1,500 of 16,000."""

Seed = Annotated[int, Ge(0), Lt(SEED_LIMIT)]
EnvSteps = Annotated[int, Gt(0), Le(MAX_ENV_STEPS)]
"""A run's length or an interval, in env steps."""
StepCount = Annotated[int, Ge(0), Le(MAX_ENV_STEPS)]
"""Env steps or updates where 0 means none (warm-up, evaluations, a warm start)."""
NumEnvs = Annotated[int, Gt(0), Le(MAX_NUM_ENVS)]
BufferSize = Annotated[int, Gt(0), Le(MAX_BUFFER_SIZE)]
BatchSize = Annotated[int, Gt(0), Le(MAX_BATCH_SIZE)]
Epochs = Annotated[int, Gt(0), Le(MAX_EPOCHS)]
Repeats = Annotated[int, Gt(0), Le(MAX_REPEATS)]
Episodes = Annotated[int, Gt(0), Le(MAX_EPISODES)]
Width = Annotated[int, Gt(0), Le(MAX_WIDTH)]
HiddenSizes = Annotated[tuple[Width, ...], MaxLen(MAX_HIDDEN_LAYERS)]
Positive = Annotated[float, Gt(0)]
NonNegative = Annotated[float, Ge(0)]
Unit = Annotated[float, Ge(0), Le(1)]
"""[0, 1]: γ, λ, α, ε."""
Share = Annotated[float, Gt(0), Le(1)]
"""(0, 1]."""
Decay = Annotated[float, Ge(0), Lt(1)]
"""[0, 1): dropout, an average's decay."""
OpenUnit = Annotated[float, Gt(0), Lt(1)]
Bias = Annotated[float, Ge(-1), Le(1)]
"""A mean in the unit action box."""


@dataclass(frozen=True)
class OneOf:
    """The values a text field may take."""

    choices: tuple[str, ...]


Device = Literal["auto", "cpu", "cuda"]
"""A torch device: "auto" (CUDA when available), "cpu" or "cuda"."""
DEVICES: tuple[str, ...] = typing.get_args(Device)
DeviceName = Annotated[str, OneOf(DEVICES)]
"""A config's device: any text for its type (a setting may pass one), one of `DEVICES` when
checked."""
TimingDesign = Literal["markov", "context", "hold"]
ContinuousTimingDesign = Literal["markov", "previous_action"]
TIMING_DESIGNS: tuple[str, ...] = typing.get_args(TimingDesign)
"""A discrete student's designs in time (`agents.timing`)."""
CONTINUOUS_TIMING_DESIGNS: tuple[str, ...] = typing.get_args(ContinuousTimingDesign)
"""A continuous student's designs in time (`agents.timing`, "Continuous students")."""


# ---------------------------------------------------------------------------------------------
# Checking a config against its annotations


def _number(value: object) -> bool:
    """A real number of any type (NumPy scalars included), but not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def _text(bound: Any) -> str:
    return f"{bound:,}" if isinstance(bound, int) else f"{bound:g}"


def describe(bounds: tuple[BaseMetadata, ...]) -> str:
    """Bounds in words: "> 0", "in [0, 1]", "in (0, 100,000,000]", ">= 0"."""
    lower: Any = next((b for b in bounds if isinstance(b, Gt | Ge)), None)
    upper: Any = next((b for b in bounds if isinstance(b, Lt | Le)), None)
    if lower is not None and upper is not None:
        opening, low = ("(", lower.gt) if isinstance(lower, Gt) else ("[", lower.ge)
        closing, high = (")", upper.lt) if isinstance(upper, Lt) else ("]", upper.le)
        return f"in {opening}{_text(low)}, {_text(high)}{closing}"
    if lower is not None:
        return f"> {_text(lower.gt)}" if isinstance(lower, Gt) else f">= {_text(lower.ge)}"
    if upper is not None:
        return f"< {_text(upper.lt)}" if isinstance(upper, Lt) else f"<= {_text(upper.le)}"
    return "of any size"


def within(value: Any, bounds: tuple[BaseMetadata, ...]) -> bool:
    for bound in bounds:
        limit: Any = getattr(bound, type(bound).__name__.lower(), None)
        if isinstance(bound, Gt) and not value > limit:
            return False
        if isinstance(bound, Ge) and not value >= limit:
            return False
        if isinstance(bound, Lt) and not value < limit:
            return False
        if isinstance(bound, Le) and not value <= limit:
            return False
    return True


def check_value(name: str, value: Any, hint: Any) -> None:
    """Raise ValueError, naming `name`, unless `value` fits `hint` (a field's annotation)."""
    origin = typing.get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        arms = typing.get_args(hint)
        if value is None and type(None) in arms:
            return
        hint = next(arm for arm in arms if arm is not type(None))
        origin = typing.get_origin(hint)
    if origin is Literal:
        if value not in typing.get_args(hint):
            raise ValueError(f"{name} must be one of {typing.get_args(hint)}, got {value!r}")
        return
    base: Any = hint
    metadata: list[Any] = []
    if origin is Annotated:
        base, *metadata = typing.get_args(hint)
    bounds = tuple(item for item in metadata if isinstance(item, BaseMetadata))
    for choice in metadata:
        if isinstance(choice, OneOf) and value not in choice.choices:
            raise ValueError(f"{name} must be one of {choice.choices}, got {value!r}")
    if typing.get_origin(base) is tuple:
        longest = next((bound.max_length for bound in bounds if isinstance(bound, MaxLen)), None)
        if longest is not None and len(value) > longest:
            raise ValueError(f"{name} must have at most {longest} entries, got {len(value)}")
        (item, _) = typing.get_args(base)
        for entry in value:
            check_value(f"each of {name}", entry, item)
        return
    if base not in (int, float):
        return
    if not (_number(value) and math.isfinite(value) and within(value, bounds)):
        raise ValueError(f"{name} must be a finite number {describe(bounds)}, got {value!r}")


_HINTS: dict[type, dict[str, Any]] = {}


def field_hints(config: type) -> dict[str, Any]:
    """A config's field annotations, bounds included."""
    if config not in _HINTS:
        _HINTS[config] = typing.get_type_hints(config, include_extras=True)
    return _HINTS[config]


def field_bounds(config: type, name: str) -> tuple[BaseMetadata, ...]:
    """The bounds of `config`'s field `name` (on its number, or on its tuple's length)."""
    hint = field_hints(config)[name]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(arm for arm in typing.get_args(hint) if arm is not type(None))
    if typing.get_origin(hint) is not Annotated:
        return ()
    return tuple(item for item in typing.get_args(hint)[1:] if isinstance(item, BaseMetadata))


def check_fields(config: Any) -> None:
    """Raise ValueError naming the first field of the dataclass `config` outside its bounds."""
    hints = field_hints(type(config))
    for item in dataclasses.fields(config):
        check_value(item.name, getattr(config, item.name), hints[item.name])


def check_alpha_temperature(alpha: float, temperature: float) -> None:
    """Raise ValueError unless α ∈ [0, 1] and T > 0, both finite."""
    hints = field_hints(DistillConfig)
    check_value("alpha", alpha, hints["alpha"])
    check_value("temperature", temperature, hints["temperature"])


# ---------------------------------------------------------------------------------------------
# The configs


@dataclass
class DQNConfig:
    env_id: str = "humanlike/Apple-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    num_envs: NumEnvs = 32
    """Games stepped at once in the batched env."""
    total_steps: EnvSteps = 1_000_000
    """Env steps summed over all games."""
    buffer_size: BufferSize = 200_000
    learning_rate: Positive = 5e-4
    batch_size: BatchSize = 256
    gamma: Unit = 0.99
    start_epsilon: Unit = 1.0
    end_epsilon: Unit = 0.1
    exploration_fraction: Share = 0.5
    """Fraction of `total_steps` over which ε decays."""
    learning_starts: StepCount = 10_000
    """Env steps of pure exploration before the first update."""
    updates_per_step: Repeats = 1
    """Gradient steps per vector step (one vector step = `num_envs` env steps)."""
    target_update_interval: EnvSteps = 10_000
    """Env steps between copies of the online network into the target network."""
    max_grad_norm: Positive = 10.0
    double_q: bool = False
    """Double DQN targets: the online network picks a', the target network values it."""
    n_step: Repeats = 1
    """Steps of reward summed before the bootstrap (1: the one-step target of plain DQN)."""
    reward_scale: Positive = 1.0
    """Factor on the rewards learned from (the reported returns stay in the game's points)."""
    hidden_sizes: HiddenSizes = (64, 64)
    seed: Seed = 0
    device: DeviceName = "auto"
    """"auto" (CUDA when available), "cpu" or "cuda"."""
    log_interval: EnvSteps = 20_000
    """Env steps between rows of the metrics history."""
    eval_every: StepCount = 0
    """Env steps between scorings of the greedy policy by `train`'s `evaluate` (0: only at the
    end)."""

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.end_epsilon <= self.start_epsilon:
            raise ValueError(
                "epsilon must decay within [0, 1]: need 0 <= end_epsilon <= start_epsilon <= 1, "
                f"got {self.start_epsilon} -> {self.end_epsilon}"
            )

    @property
    def game(self) -> str:
        """The `games.GAMES` name of `env_id`; an env outside the registry goes by its id."""
        spec = spec_for_env(self.env_id)
        return spec.name if spec is not None else self.env_id


@dataclass
class DDPGConfig:
    env_id: str = "humanlike/Racer-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    num_envs: NumEnvs = 8
    """Cars driven at once; one vector step is `num_envs` environment steps."""
    total_steps: EnvSteps = 10_000_000
    """Environment steps, summed over the cars (the paper's 1e7)."""
    buffer_size: BufferSize = 1_000_000
    learning_starts: StepCount = 10_000
    """Environment steps of uniform random actions before learning starts."""
    batch_size: BatchSize = 256
    gradient_steps: Repeats = 1
    """Updates per vector step."""
    gamma: Unit = 0.99
    tau: Share = 0.005
    actor_lr: Positive = 1e-3
    critic_lr: Positive = 1e-4
    hidden_sizes: HiddenSizes = (256, 256)
    layer_norm: bool = False
    """Normalise every hidden layer of actor and critic, as OpenAI Baselines' DDPG does by default:
    it keeps the critic's scale in check when the actor learns faster than the critic."""
    exploration_noise: NonNegative = 0.1
    """Standard deviation of the Gaussian exploration noise in the unit action box."""
    exploration_bias: tuple[Bias, ...] = ()
    """Mean of the exploration noise per action dimension (empty: zero); e.g. (0.0, 0.3) biases
    the racer's pedal forward, as DDPG drivers for TORCS do, so that exploring means driving."""
    warm_up_noise: bool = False
    """Add the exploration noise to the random actions of the first `learning_starts` steps too
    (as Stable-Baselines3 does), so that biased random cars drive off rather than jitter; off by
    default, as the racer's documented teacher was trained."""
    action_smoothness: NonNegative = 0.0
    """Weight λ_T of a smoothness term λ_T·E‖μ(s) − μ(s′)‖² in the actor's loss (CAPS, Mysore et
    al. 2021; 0: plain DDPG), against the bang-bang steering a Gaussian student cannot follow."""
    eval_every: StepCount = 0
    """Environment steps between evaluations of the actor (0: none); with an `evaluate` callback
    the best evaluated actor is returned, since DDPG's return swings between nearby updates."""
    compile_updates: bool = False
    """Compile the update's gradients with `torch.compile` (inductor; a C++ compiler on a CPU):
    seconds of compilation first, faster updates after; off for short runs."""
    stagger_episodes: bool = False
    """Spread the cars' episodes over the episode's length at the start (the racer's
    `staggered_reset`): cars that reset together and never terminate stay in lockstep, and the
    replay buffer then gets each part of the lap in bursts of `num_envs` cars."""
    seed: Seed = 0
    device: DeviceName = "auto"

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass
class DistillConfig:
    alpha: Unit = 0.0
    """Weight of the RL teacher; 0 is behaviour cloning, 1 pure distillation of the teacher."""
    temperature: Positive = 1.0
    """Softness of the teacher's labels softmax(Q / T)."""
    hidden_sizes: HiddenSizes = (256, 256)
    dropout: Decay = 0.5
    learning_rate: Positive = 1e-4
    batch_size: BatchSize = 64
    epochs: Epochs = 100
    test_fraction: OpenUnit = PAPER_TEST_FRACTION
    seed: Seed = 0
    device: DeviceName = "auto"
    timing: TimingDesign = "hold"
    """`"hold"` (the default) or `"context"`: a student that sees what it did at the previous
    step and for how long, so that it can hold keys and wait as people do (`agents.timing`);
    `"markov"`: the paper's π(a | s), sampled afresh at every step."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass
class TRPOConfig:
    env_id: str = "humanlike/Racer-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    num_envs: NumEnvs = 8
    steps_per_iteration: EnvSteps = 2048
    """Environment steps (summed over the cars) collected for each policy update."""
    total_steps: EnvSteps = 1_000_000
    gamma: Unit = 0.99
    gae_lambda: Unit = 0.97
    max_kl: Positive = 1e-2
    cg_iterations: Repeats = 10
    cg_damping: NonNegative = 0.1
    line_search_steps: Repeats = 10
    line_search_shrink: OpenUnit = 0.5
    entropy_coef: NonNegative = 0.0
    hidden_sizes: HiddenSizes = (100, 100)
    init_log_std: float = -0.5
    value_lr: Positive = 1e-3
    value_epochs: Epochs = 5
    value_batch_size: BatchSize = 128
    stagger_episodes: bool = False
    """Spread the cars' episodes over the episode's length at the start (the racer's
    `staggered_reset`): cars reset together stay in lockstep, and each rollout (and a GAIL
    discriminator's batch) would then hold the same short slice of the episode in every car."""
    seed: Seed = 0
    device: DeviceName = "auto"

    def __post_init__(self) -> None:
        check_fields(self)
        if self.steps_per_iteration < self.num_envs:
            raise ValueError(
                f"steps_per_iteration ({self.steps_per_iteration}) must cover every one of the "
                f"{self.num_envs} cars at least once"
            )


@dataclass
class GAILConfig:
    alpha: Unit = 0.0
    """Trade-off between the RL teacher (α) and the human expert (1 − α); 0 is plain GAIL."""
    trpo: TRPOConfig = field(default_factory=TRPOConfig)
    """The generator; its `total_steps` is the training length."""
    discriminator_lr: Positive = 1e-3
    discriminator_hidden_sizes: HiddenSizes = (100, 100)
    discriminator_epochs: Epochs = 1
    """Passes over each rollout's policy samples per iteration."""
    discriminator_batch_size: BatchSize = 512
    """Policy samples per discriminator batch, with as many from each weighted demonstrator."""
    reward_clip: Positive = 10.0
    gradient_penalty: NonNegative = 0.0
    """Weight λ of DAC's gradient penalty (`agents.gail.gradient_penalty`; DAC uses 10, the
    paper 0)."""
    bc_warm_start_steps: StepCount = 0
    """Behaviour-cloning steps on both demonstrators, α-weighted, before the adversarial phase."""
    bc_lr: Positive = 1e-3
    bc_batch_size: BatchSize = 256
    policy_averaging: Decay = 0.0
    """Decay β of a moving average θ̄ ← βθ̄ + (1 − β)θ of the policy's mean network over the TRPO
    iterations (0: none, as in the paper); with β > 0 the average is evaluated and returned while
    training goes on with θ: GAN generators oscillate around the equilibrium, and an average of
    their iterates lies nearer it (Yazıcı et al. 2019)."""
    eval_every: StepCount = 0
    """Environment steps between evaluations of the policy (0: none); with an `evaluate` callback
    the best one is returned (a behaviour-cloned start counts, as the iterate of 0 steps), since
    the adversarial game does not settle on a point."""
    timing: ContinuousTimingDesign = "markov"
    """`"markov"`: the paper's π(a | s); `"previous_action"`: the policy, its value baseline and
    the discriminator all read the observation with the previous action appended
    (`agents.timing`, "Continuous students")."""

    def __post_init__(self) -> None:
        check_fields(self)


TRAINER_CONFIGS: tuple[type, ...] = (DQNConfig, DDPGConfig, DistillConfig, TRPOConfig, GAILConfig)
