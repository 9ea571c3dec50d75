"""DDPG: the racer's RL teacher (Lillicrap et al. 2016), in one file, CleanRL style.

Deep Deterministic Policy Gradient learns a deterministic actor μ(s|θ^μ) and a critic Q(s, a|θ^Q):

- the critic regresses on the one-step target y = r + γ·(1 − terminated)·Q′(s′, μ′(s′)), computed
  with *target* copies μ′, Q′ that track the learned networks slowly, θ′ ← τθ + (1 − τ)θ′ with
  τ ≪ 1 (`soft_update`), which keeps the bootstrapped target from chasing itself;
- the actor climbs the critic: it minimises −Q(s, μ(s)) (the deterministic policy gradient);
- exploration adds Gaussian noise N(b, σ²) to μ(s), clipped to the action bounds (b = 0 unless
  `exploration_bias` says otherwise). The paper
  leaves the noise process to the task; uncorrelated Gaussian noise does as well as
  Ornstein-Uhlenbeck noise for DDPG (Fujimoto et al. 2018) and has no per-car state to reset when
  one of the batched cars starts a new episode;
- a crash (`terminated`) has no future value; a time limit (`truncated`) is bootstrapped like any
  other step, because the car could have driven on.

The actor is a tanh MLP acting in the unit box [-1, 1]^n (the racer's own action range; other
bounds are rescaled by `agents.continuous.unit_to_action`), so the returned `Policy` with
`outputs="actions"` plays μ(s) deterministically.

The paper's settings: Adam, critic lr 1e-4 and actor lr 1e-3 *as the paper states them* (the DDPG
paper has them the other way round), a replay memory of 1e6 transitions, 1e7 steps. Training
drives many cars at once (`num_envs`, one vector env), keeps the transitions in a replay buffer of
preallocated tensors on the training device, and makes `gradient_steps` updates per vector step;
`device="auto"` trains on CUDA when there is one. Batched cars that reset together and never
terminate stay in lockstep; `stagger_episodes` spreads them over the episode (the racer's bench
sets it, with `warm_up_noise`: with both, 8 batched cars score as Stable-Baselines3's single car
does, docs/benchmarks.md).

Two choices the paper inherits from OpenAI Baselines' DDPG without stating them: layer
normalisation of the hidden layers (`layer_norm`, Baselines' default; off by default here so that
plain MLPs stay the baseline, on for the racer's teacher, where it keeps the critic stable under
the paper's actor-faster-than-critic learning rates), and keeping the best of periodic
evaluations (`eval_every` with an `evaluate` callback) rather than the last actor.

    policy, metrics = train(DDPGConfig(total_steps=200_000))
    policy.act(observations)  # μ(s), one observation or a batch

Written by hand (not Stable-Baselines3's DDPG) because SB3 steps one environment per gradient
update through host-side NumPy buffers and autograd; here an update is a few whole-tensor
operations: gradients by hand-written backward passes (`DDPGGradients` on `agents.networks.
MLPPasses`, optionally compiled, `compile_updates`), one Adam step per network on its flat
parameters (`FlatAdam`) and one lerp per soft target update. `bench/train_continuous.py`
compares the two side by side.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.continuous import game_name, make_box_vector_env, unit_to_action
from agents.envs import VectorStepper
from agents.evaluate import CheckpointSelection
from agents.networks import FlatParameters, MLPPasses, build_network, mlp_spec, resolve_device
from agents.policy import Policy, make_policy


@dataclass
class DDPGConfig:
    env_id: str = "humanlike/Racer-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    num_envs: int = 8
    """Cars driven at once; one vector step is `num_envs` environment steps."""
    total_steps: int = 10_000_000
    """Environment steps, summed over the cars: the paper's 1e7."""
    buffer_size: int = 1_000_000
    learning_starts: int = 10_000
    """Environment steps of uniform random actions before learning starts."""
    batch_size: int = 256
    gradient_steps: int = 1
    """Updates per vector step."""
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 1e-3
    critic_lr: float = 1e-4
    hidden_sizes: tuple[int, ...] = (256, 256)
    layer_norm: bool = False
    """Normalise every hidden layer of actor and critic (OpenAI Baselines' DDPG, which the paper's
    teacher was built on, does by default); it keeps the critic's scale in check when the actor
    learns ten times faster than the critic, as with the paper's learning rates."""
    exploration_noise: float = 0.1
    """Standard deviation of the Gaussian exploration noise in the unit action box."""
    exploration_bias: tuple[float, ...] = ()
    """Mean of the exploration noise per action dimension (empty: zero). DDPG drivers for TORCS
    bias the throttle's noise forward so that exploring means driving, not reversing; the racer
    uses e.g. (0.0, 0.3)."""
    warm_up_noise: bool = False
    """Add the exploration noise to the uniform random actions of the first `learning_starts`
    steps too, as Stable-Baselines3's off-policy algorithms do. With an `exploration_bias` on the
    pedal the random cars then drive off along the track instead of jittering on the start line,
    so the first transitions the critic learns from include driving. Off by default: the racer's
    documented teacher was trained without it and retrains bitwise."""
    action_smoothness: float = 0.0
    """Weight λ_T of a temporal smoothness term λ_T·E‖μ(s) − μ(s′)‖² in the actor's loss (CAPS,
    Mysore et al. 2021; 0: plain DDPG). DDPG's actor drifts to bang-bang control, full lock one
    way then the other, which a student imitating it with a Gaussian policy cannot follow; the
    term asks consecutive actions to differ only as much as the return needs."""
    eval_every: int = 0
    """Environment steps between evaluations of the deterministic actor (0: none). With an
    `evaluate` callback, `train` returns the best evaluated actor rather than the last one: DDPG's
    return swings between nearby updates, so the last actor is a lottery ticket."""
    compile_updates: bool = False
    """Compile the update's gradient computations with `torch.compile` (its default inductor
    backend: fused C++ loops on a CPU, which needs a C++ compiler at run time). 4–9 s of
    compilation before the first update bought 1.2x the training steps/s on the racer on a CPU
    core (docs/benchmarks.md); off for short runs."""
    stagger_episodes: bool = False
    """Spread the cars' episodes over the episode's length at the start (the racer's
    `staggered_reset`). The racer never terminates, so cars reset together stay in lockstep for
    ever: each part of the lap then gets its fresh transitions in bursts of `num_envs` cars once a
    lap, where one car (Stable-Baselines3's) visits every part once per `num_envs` times as many
    updates; staggered, the replay buffer fills as it would from one car driving `num_envs` times
    as fast."""
    seed: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0, got {self.eval_every}")
        for name in ("num_envs", "total_steps", "buffer_size", "batch_size", "gradient_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.action_smoothness < 0:
            raise ValueError(f"action_smoothness must be >= 0, got {self.action_smoothness}")
        if self.exploration_noise < 0:
            raise ValueError(f"exploration_noise must be >= 0, got {self.exploration_noise}")
        if any(abs(bias) > 1 for bias in self.exploration_bias):
            raise ValueError(f"exploration_bias must lie in [-1, 1], got {self.exploration_bias}")


class Critic(nn.Module):
    """Q(s, a) on the observation and the unit-box action."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...], layer_norm: bool = False
    ) -> None:
        super().__init__()
        self.net = build_network(
            mlp_spec(obs_dim + act_dim, 1, hidden_sizes, layer_norm=layer_norm)
        )

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, actions], dim=-1)).squeeze(-1)


@torch.no_grad()
def soft_update(target: FlatParameters, source: FlatParameters, tau: float) -> None:
    """θ′ ← τθ + (1 − τ)θ′ for every parameter of a network, in one kernel."""
    if target.data.shape != source.data.shape:
        raise ValueError("target and source networks have different parameters")
    target.data.lerp_(source.data, tau)


class FlatAdam:
    """torch.optim.Adam's update (β 0.9 and 0.999, ε 1e-8, no weight decay: its defaults) on the
    one flat tensor of a `FlatParameters`, in five kernels.

    Written by hand for speed: torch's optimiser spends about 0.2 ms of Python per step even on a
    single tensor, which was a sixth of a whole DDPG update of the racer's 64x64 networks on a CPU
    core; the arithmetic is torch's (tested against it).
    """

    def __init__(
        self,
        parameters: FlatParameters,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        if lr <= 0:
            raise ValueError(f"lr must be positive, got {lr}")
        self.parameters = parameters
        self.lr, self.betas, self.eps = lr, betas, eps
        self.exp_avg = torch.zeros_like(parameters.data)
        self.exp_avg_sq = torch.zeros_like(parameters.data)
        self.steps = 0

    @torch.no_grad()
    def step(self, grad: torch.Tensor) -> None:
        """One step along `grad`, the gradient of the loss with respect to `parameters.data`."""
        beta1, beta2 = self.betas
        self.steps += 1
        self.exp_avg.lerp_(grad, 1 - beta1)
        self.exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        bias_correction1 = 1 - beta1**self.steps
        bias_correction2_sqrt = (1 - beta2**self.steps) ** 0.5
        denominator = (self.exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(self.eps)
        self.parameters.data.addcdiv_(self.exp_avg, denominator, value=-self.lr / bias_correction1)


class ReplayBuffer:
    """A ring of `capacity` transitions, one row each of one preallocated tensor on the training
    device: a batch is a single gather, whatever the number of fields."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device) -> None:
        self.capacity = capacity
        self.device = device
        self.widths = (obs_dim, act_dim, 1, obs_dim, 1)
        """obs, actions, reward, next_obs, terminated."""
        self.rows = torch.empty((capacity, sum(self.widths)), dtype=torch.float32, device=device)
        self.position = 0
        self.size = 0

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        rows = np.concatenate(
            [obs, actions, rewards[:, None], next_obs, terminated[:, None]],
            axis=1,
            dtype=np.float32,
        )
        slots = (self.position + torch.arange(len(rows), device=self.device)) % self.capacity
        self.rows[slots] = torch.from_numpy(rows).to(self.device)
        self.position = (self.position + len(rows)) % self.capacity
        self.size = min(self.size + len(rows), self.capacity)

    def sample(self, batch_size: int, batches: int = 1) -> torch.Tensor:
        """`batches` batches of `batch_size` rows drawn uniformly with replacement, gathered at
        once: shape (batches, batch_size, row width); `torch.split(rows, widths, -1)` splits one."""
        index = torch.randint(0, self.size, (batches * batch_size,), device=self.device)
        return self.rows.index_select(0, index).view(batches, batch_size, -1)


class DDPGGradients:
    """The two gradients of a DDPG update, from a batch of replay rows, by `MLPPasses`.

    - `critic_loss_and_gradient(rows)`: the critic's loss E[(Q(s, a) − y)²] with
      y = r + γ(1 − terminated)Q′(s′, μ′(s′)), and its gradient with respect to the critic's
      parameters;
    - `actor_gradient(rows)`: the gradient of the actor's loss −E[Q(s, μ(s))] (plus
      λ_T·E‖μ(s) − μ(s′)‖² with `action_smoothness`) with respect to the actor's parameters,
      through the critic as it is now (the update steps the critic first, as SB3's DDPG does).

    Both read the networks' current parameters, so `torch.compile` can compile each once and
    the optimiser steps between calls are seen by the next call.
    """

    def __init__(
        self,
        actor: nn.Module,
        critic: Critic,
        actor_target: nn.Module,
        critic_target: Critic,
        widths: tuple[int, ...],
        gamma: float,
        action_smoothness: float,
    ) -> None:
        self.actor, self.critic = MLPPasses(actor), MLPPasses(critic.net)
        self.actor_target, self.critic_target = (
            MLPPasses(actor_target),
            MLPPasses(critic_target.net),
        )
        self.widths = widths
        self.obs_dim = widths[0]
        self.gamma = gamma
        self.action_smoothness = action_smoothness

    @torch.no_grad()
    def critic_loss_and_gradient(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        obs, actions, rewards, next_obs, terminated = torch.split(rows, self.widths, dim=-1)
        next_actions, _ = self.actor_target.forward(next_obs)
        next_q, _ = self.critic_target.forward(torch.cat([next_obs, next_actions], dim=-1))
        target_q = rewards + self.gamma * (1.0 - terminated) * next_q
        # obs and actions are neighbouring columns of a replay row: the critic's input as it is.
        q, tape = self.critic.forward(rows[:, : self.obs_dim + actions.shape[-1]])
        error = q - target_q
        _, gradient = self.critic.backward(tape, q, error * (2.0 / len(rows)))
        return error.square().mean(), gradient

    @torch.no_grad()
    def actor_gradient(self, rows: torch.Tensor) -> torch.Tensor:
        obs, _, _, next_obs, _ = torch.split(rows, self.widths, dim=-1)
        batch = len(rows)
        inputs = obs if self.action_smoothness == 0 else torch.cat([obs, next_obs])
        actions, actor_tape = self.actor.forward(inputs)
        q, critic_tape = self.critic.forward(torch.cat([obs, actions[:batch]], dim=-1))
        q_input_grad, _ = self.critic.backward(
            critic_tape, q, torch.full_like(q, -1.0 / batch), parameter_grad=False, input_grad=True
        )
        action_grad = q_input_grad[:, self.obs_dim :]
        if self.action_smoothness > 0:
            change = actions[:batch] - actions[batch:]
            smoothing = change * (2.0 * self.action_smoothness / batch)
            action_grad = torch.cat([action_grad + smoothing, -smoothing])
        _, gradient = self.actor.backward(actor_tape, actions, action_grad)
        return gradient


def train(
    config: DDPGConfig,
    on_episode: Callable[[int, float], None] | None = None,
    evaluate: Callable[[Policy], float] | None = None,
) -> tuple[Policy, dict[str, Any]]:
    """Train a DDPG teacher; returns its deterministic policy (on the CPU) and the metrics.

    `on_episode(env_steps, episode_return)` is called for each episode a car finishes.
    `evaluate(policy)` scores a copy of the current actor every `config.eval_every` env steps
    (and once at the end); the best-scoring actor is the one returned. The metrics' `wall_s`
    and `steps_per_second` leave out the evaluations and the compilation (`compile_s`).
    """
    device = resolve_device(config.device)
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    envs = make_box_vector_env(config.env_id, config.num_envs, config.env_kwargs)
    stepper = VectorStepper(envs, np.float32)
    obs_space, act_space = envs.single_observation_space, envs.single_action_space
    obs_dim, act_dim = obs_space.shape[0], act_space.shape[0]
    if config.exploration_bias and len(config.exploration_bias) != act_dim:
        raise ValueError(
            f"exploration_bias has {len(config.exploration_bias)} entries, the actions {act_dim}"
        )
    noise_mean = np.asarray(config.exploration_bias or np.zeros(act_dim), dtype=np.float64)

    actor_spec = mlp_spec(
        obs_dim, act_dim, config.hidden_sizes, output_activation="tanh",
        layer_norm=config.layer_norm,
    )  # fmt: skip
    actor = build_network(actor_spec).to(device)
    critic = Critic(obs_dim, act_dim, config.hidden_sizes, config.layer_norm).to(device)
    actor_target, critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
    # Each network's parameters live in one flat tensor, so that the optimiser steps and the soft
    # target updates are a few kernels each rather than a few per layer (see FlatAdam).
    actor_flat, critic_flat = FlatParameters(actor), FlatParameters(critic)
    actor_target_flat, critic_target_flat = (
        FlatParameters(actor_target),
        FlatParameters(critic_target),
    )
    actor_optimizer = FlatAdam(actor_flat, lr=config.actor_lr)
    critic_optimizer = FlatAdam(critic_flat, lr=config.critic_lr)
    buffer = ReplayBuffer(min(config.buffer_size, config.total_steps), obs_dim, act_dim, device)
    gradients = DDPGGradients(
        actor, critic, actor_target, critic_target, buffer.widths, config.gamma,
        config.action_smoothness,
    )  # fmt: skip
    critic_loss_and_gradient, actor_gradient = (
        gradients.critic_loss_and_gradient,
        gradients.actor_gradient,
    )
    compile_s = 0.0
    if config.compile_updates:
        compiling = time.perf_counter()
        critic_loss_and_gradient = torch.compile(critic_loss_and_gradient, dynamic=False)
        actor_gradient = torch.compile(actor_gradient, dynamic=False)
        # Compiled now, on a batch of the one shape they will see: both only read the networks,
        # so the warm-up changes nothing, and the compilation is timed apart from training.
        warm_up = torch.zeros((config.batch_size, buffer.rows.shape[1]), device=device)
        critic_loss_and_gradient(warm_up)
        actor_gradient(warm_up)
        compile_s = time.perf_counter() - compiling

    def as_policy(network: nn.Module) -> Policy:
        return make_policy(
            copy.deepcopy(network).cpu(),
            game=game_name(config.env_id),
            env_id=config.env_id,
            observation_space=obs_space,
            action_space=act_space,
            algorithm="ddpg",
            outputs="actions",
            network_spec=actor_spec,
            hyperparameters=dataclasses.asdict(config),
        )

    selection = CheckpointSelection(evaluate, config.eval_every)
    episode_returns: list[float] = []
    running_returns = np.zeros(config.num_envs)
    critic_losses: list[float] = []
    gradient_updates = 0
    obs = stepper.reset(seed=config.seed, stagger=config.stagger_episodes)
    started = time.perf_counter()
    vector_steps = -(-config.total_steps // config.num_envs)
    for vector_step in range(vector_steps):
        env_steps = (vector_step + 1) * config.num_envs
        if env_steps <= config.learning_starts:
            unit_actions = rng.uniform(-1.0, 1.0, size=(config.num_envs, act_dim))
            if config.warm_up_noise:
                noise = rng.normal(noise_mean, config.exploration_noise, size=unit_actions.shape)
                unit_actions = np.clip(unit_actions + noise, -1.0, 1.0)
        else:
            with torch.no_grad():
                mean = actor(torch.as_tensor(obs, device=device)).cpu().numpy()
            noise = rng.normal(noise_mean, config.exploration_noise, size=mean.shape)
            unit_actions = np.clip(mean + noise, -1.0, 1.0)
        unit_actions = unit_actions.astype(np.float32)
        step = stepper.step(unit_to_action(unit_actions, act_space))
        valid = step.valid
        buffer.add(
            obs[valid], unit_actions[valid], step.rewards[valid], step.obs[valid],
            step.terminated[valid],
        )  # fmt: skip
        running_returns += np.where(valid, step.rewards, 0.0)
        for car in np.flatnonzero(step.terminated | step.truncated):
            episode_returns.append(float(running_returns[car]))
            running_returns[car] = 0.0
            if on_episode is not None:
                on_episode(env_steps, episode_returns[-1])
        obs = step.obs
        if env_steps <= config.learning_starts:
            continue

        for rows in buffer.sample(config.batch_size, config.gradient_steps):
            critic_loss, critic_gradient = critic_loss_and_gradient(rows)
            critic_optimizer.step(critic_gradient)
            actor_optimizer.step(actor_gradient(rows))
            soft_update(critic_target_flat, critic_flat, config.tau)
            soft_update(actor_target_flat, actor_flat, config.tau)
            gradient_updates += 1
        if vector_step % 100 == 0:
            critic_losses.append(critic_loss.item())
        selection.maybe_evaluate(env_steps, config.num_envs, lambda: as_policy(actor))
    # Training speed leaves the evaluations out: they are the caller's episodes, not DDPG's.
    wall_s = time.perf_counter() - started - selection.seconds
    envs.close()
    policy = selection.finish(vector_steps * config.num_envs, lambda: as_policy(actor))
    metrics: dict[str, Any] = {
        "env_steps": vector_steps * config.num_envs,
        "gradient_updates": gradient_updates,
        "wall_s": wall_s,
        "compile_s": compile_s,
        "steps_per_second": vector_steps * config.num_envs / wall_s,
        "episode_returns": episode_returns,
        "critic_losses": critic_losses,
        "device": str(device),
        "evaluations": selection.evaluations,
        "best_evaluation": selection.best_evaluation,
    }
    return policy, metrics
