"""DDPG: the racer's RL teacher (Lillicrap et al. 2016).

Deep Deterministic Policy Gradient learns a deterministic actor μ(s|θ^μ) and a critic Q(s, a|θ^Q):

- the critic regresses on the one-step target y = r + γ·(1 − terminated)·Q′(s′, μ′(s′)), computed
  with *target* copies μ′, Q′ that track the learned networks slowly, θ′ ← τθ + (1 − τ)θ′ with
  τ ≪ 1, which keeps the bootstrapped target from chasing itself;
- the actor climbs the critic: it minimises −Q(s, μ(s)) (the deterministic policy gradient);
- exploration adds Gaussian noise N(b, σ²) to μ(s), clipped to the action bounds (b = 0 unless
  `exploration_bias` says otherwise). The paper leaves the noise process to the task;
  uncorrelated Gaussian noise does as well as Ornstein-Uhlenbeck noise for DDPG (Fujimoto et al.
  2018) and has no per-car state to reset when one of the batched cars starts a new episode;
- a crash (`terminated`) has no future value; a time limit (`truncated`) is bootstrapped like any
  other step, because the car could have driven on.

The actor is a tanh MLP acting in the unit box [-1, 1]^n (the racer's own action range; other
bounds are rescaled by `agents.continuous.unit_to_action`), so the returned `Policy` with
`outputs="actions"` plays μ(s) deterministically.

The paper's settings: Adam, critic lr 1e-4 and actor lr 1e-3 *as the paper states them* (the DDPG
paper has them the other way round), a replay memory of 1e6 transitions, 1e7 steps. Training
drives many cars at once (`num_envs`, one vector env), keeps the transitions in a replay buffer of
preallocated tensors on the training device (`PackedReplayBuffer`), and makes `gradient_steps`
updates per vector step; `device="auto"` trains on CUDA when there is one.

Two choices the paper inherits from OpenAI Baselines' DDPG without stating them: layer
normalisation of the hidden layers (`layer_norm`) and keeping the best of periodic evaluations
(`eval_every` with an `evaluate` callback) rather than the last actor.

    result = train(DDPGConfig(total_steps=200_000))
    result.policy.act(observations)  # μ(s), one observation or a batch

Written by hand (not Stable-Baselines3's DDPG, which steps one environment per gradient update
through host-side NumPy buffers and autograd): an update is a few whole-tensor operations, its
gradients by hand-written backward passes (`DDPGGradients`, on `agents.fast_mlp`).
`bench/perf/train_continuous.py` compares the two side by side (docs/benchmarks.md).
"""

from __future__ import annotations

import copy
import functools
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from agents.configs import DDPGConfig
from agents.continuous import box_spaces, game_name, make_box_vector_env, unit_to_action
from agents.demonstrations import Demonstrations
from agents.envs import VectorStepper
from agents.evaluate import CheckpointSelection
from agents.fast_mlp import FlatAdam, FlatParameters, MLPPasses, soft_update
from agents.networks import build_network, mlp_spec, resolve_device
from agents.policy import Policy, make_policy
from agents.training import (
    Checkpoint,
    Progress,
    ProgressCallback,
    StopCallback,
    TrainResult,
    config_dict,
    end_of_unit,
    generator_states,
    load_checkpoint,
    restore_generators,
    training_metrics,
)

LOG_EVERY = 100
"""Vector steps per point of the learning curve (each point keeps one critic loss)."""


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


class PackedReplayBuffer:
    """DDPG's replay memory: a ring of `capacity` transitions packed as the rows of one
    preallocated float tensor on the training device (observation, action, reward, next
    observation, termination side by side), so that a batch is a single gather."""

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

    def state(self) -> dict[str, Any]:
        """The stored rows and the ring's position, to resume from."""
        return {
            "rows": self.rows[: self.size].to("cpu", copy=True),
            "position": self.position,
            "size": self.size,
        }

    def restore(self, state: dict[str, Any]) -> None:
        size = int(state["size"])
        if size > self.capacity or state["rows"].shape[1:] != self.rows.shape[1:]:
            raise ValueError("the saved replay buffer does not fit this one")
        self.rows[:size].copy_(state["rows"])
        self.position, self.size = int(state["position"]), size


class DDPGGradients:
    """The two gradients of a DDPG update from a batch of replay rows, by `fast_mlp.MLPPasses`.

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
        self.widths = list(widths)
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
        assert gradient is not None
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
        assert q_input_grad is not None
        action_grad = q_input_grad[:, self.obs_dim :]
        if self.action_smoothness > 0:
            change = actions[:batch] - actions[batch:]
            smoothing = change * (2.0 * self.action_smoothness / batch)
            action_grad = torch.cat([action_grad + smoothing, -smoothing])
        _, gradient = self.actor.backward(actor_tape, actions, action_grad)
        assert gradient is not None
        return gradient


class DDPG:
    """The actor, the critic, their target copies and optimisers, the replay buffer, and the
    update that improves them from it."""

    def __init__(
        self,
        config: DDPGConfig,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Box,
        device: torch.device,
    ) -> None:
        self.config = config
        obs_dim, act_dim = observation_space.shape[0], action_space.shape[0]
        self.actor_spec = mlp_spec(
            obs_dim,
            act_dim,
            config.hidden_sizes,
            output_activation="tanh",
            layer_norm=config.layer_norm,
        )
        self.actor = build_network(self.actor_spec).to(device)
        self.critic = Critic(obs_dim, act_dim, config.hidden_sizes, config.layer_norm).to(device)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        # Each network's parameters live in one flat tensor, so that the optimiser steps and the
        # soft target updates are a few kernels each rather than a few per layer.
        self.actor_flat, self.critic_flat = FlatParameters(self.actor), FlatParameters(self.critic)
        self.actor_target_flat = FlatParameters(self.actor_target)
        self.critic_target_flat = FlatParameters(self.critic_target)
        self.actor_optimizer = FlatAdam(self.actor_flat, lr=config.actor_lr)
        self.critic_optimizer = FlatAdam(self.critic_flat, lr=config.critic_lr)
        self.buffer = PackedReplayBuffer(
            min(config.buffer_size, config.total_steps), obs_dim, act_dim, device
        )
        gradients = DDPGGradients(
            self.actor,
            self.critic,
            self.actor_target,
            self.critic_target,
            self.buffer.widths,
            config.gamma,
            config.action_smoothness,
        )
        self.critic_loss_and_gradient = gradients.critic_loss_and_gradient
        self.actor_gradient = gradients.actor_gradient
        self.compile_s = 0.0
        if config.compile_updates:
            compiling = time.perf_counter()
            self.critic_loss_and_gradient = torch.compile(
                self.critic_loss_and_gradient, dynamic=False
            )
            self.actor_gradient = torch.compile(self.actor_gradient, dynamic=False)
            # Compiled now, on a batch of the one shape they will see: both only read the
            # networks, so the warm-up changes nothing, and the compilation is timed apart.
            warm_up = torch.zeros((config.batch_size, self.buffer.rows.shape[1]), device=device)
            self.critic_loss_and_gradient(warm_up)
            self.actor_gradient(warm_up)
            self.compile_s = time.perf_counter() - compiling

    def update(self) -> torch.Tensor:
        """`gradient_steps` updates on batches from the replay buffer; the last critic loss."""
        critic_loss = torch.zeros(())
        for rows in self.buffer.sample(self.config.batch_size, self.config.gradient_steps):
            critic_loss, critic_gradient = self.critic_loss_and_gradient(rows)
            self.critic_optimizer.step(critic_gradient)
            self.actor_optimizer.step(self.actor_gradient(rows))
            soft_update(self.critic_target_flat, self.critic_flat, self.config.tau)
            soft_update(self.actor_target_flat, self.actor_flat, self.config.tau)
        return critic_loss

    def state(self) -> dict[str, Any]:
        """Every tensor training reads: the four networks, the optimisers, the replay buffer."""
        return {
            "networks": {
                name: getattr(self, f"{name}_flat").data.to("cpu", copy=True)
                for name in ("actor", "critic", "actor_target", "critic_target")
            },
            "actor_optimizer": self.actor_optimizer.state(),
            "critic_optimizer": self.critic_optimizer.state(),
            "buffer": self.buffer.state(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        with torch.no_grad():
            for name, data in state["networks"].items():
                getattr(self, f"{name}_flat").data.copy_(data)
        self.actor_optimizer.restore(state["actor_optimizer"])
        self.critic_optimizer.restore(state["critic_optimizer"])
        self.buffer.restore(state["buffer"])


def train(
    config: DDPGConfig,
    demos: Demonstrations | None = None,
    *,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    checkpoint: Checkpoint | None = None,
    evaluate: Callable[[Policy], float] | None = None,
) -> TrainResult:
    """Train a DDPG teacher; its deterministic policy (on the CPU), metrics and learning curve.

    DDPG learns from its own experience: `demos` must be None. `progress` gets one learning-curve
    point per `LOG_EVERY` vector steps (the mean return of the last `num_envs` episodes finished,
    the critic loss); `should_stop` is asked after each. `evaluate(policy)` scores a copy of the
    current actor every `config.eval_every` env steps (and once at the end); the best-scoring
    actor is the one returned (a stopped run returns the best so far, else its current actor).
    `checkpoint` saves the whole state at those points when due and on a stop, and a run
    resumes from it. The metrics' `wall_s` and `steps_per_second` leave out the evaluations and
    the compilation (`compile_s`).
    """
    if demos is not None:
        raise ValueError("DDPG learns from its own experience: it takes no demonstrations")
    saved = load_checkpoint(checkpoint, config)
    device = resolve_device(config.device)
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    envs = make_box_vector_env(config.env_id, config.num_envs, config.env_kwargs)
    obs_space, act_space = box_spaces(envs)
    act_dim = act_space.shape[0]
    if config.exploration_bias and len(config.exploration_bias) != act_dim:
        envs.close()
        raise ValueError(
            f"exploration_bias has {len(config.exploration_bias)} entries, the actions {act_dim}"
        )
    noise_mean = np.asarray(config.exploration_bias or np.zeros(act_dim), dtype=np.float64)
    learner = DDPG(config, obs_space, act_space, device)

    def as_policy() -> Policy:
        return make_policy(
            copy.deepcopy(learner.actor).cpu(),
            game=game_name(config.env_id),
            env_id=config.env_id,
            observation_space=obs_space,
            action_space=act_space,
            algorithm="ddpg",
            outputs="actions",
            network_spec=learner.actor_spec,
            hyperparameters=config_dict(config),
        )

    selection = CheckpointSelection(evaluate, config.eval_every)
    episode_returns: list[float] = []
    running_returns = np.zeros(config.num_envs)
    critic_losses: list[float] = []
    curve: list[dict[str, float]] = []
    gradient_updates, first_step, earlier_s = 0, 0, 0.0
    if saved is None:
        stepper = VectorStepper(envs, np.float32)
        obs = stepper.reset(seed=config.seed, stagger=config.stagger_episodes)
    else:
        envs.close()
        stepper = VectorStepper.restore(saved["stepper"], np.float32)
        envs, obs = stepper.envs, saved["obs"]
        learner.restore(saved["learner"])
        selection.restore(saved["selection"])
        running_returns = saved["running_returns"]
        episode_returns, critic_losses, curve = (
            saved["episode_returns"],
            saved["critic_losses"],
            saved["curve"],
        )
        gradient_updates, first_step = saved["gradient_updates"], saved["vector_steps"]
        earlier_s = saved["elapsed_s"]
        restore_generators(saved["random"], rng, device=device)

    started = time.perf_counter()
    vector_steps = -(-config.total_steps // config.num_envs)

    def wall_s() -> float:
        # Training time only: the evaluations are the caller's episodes, not DDPG's.
        return earlier_s + time.perf_counter() - started - selection.seconds

    def state(done: int) -> dict[str, Any]:
        return {
            "config": config_dict(config),
            "vector_steps": done,
            "learner": learner.state(),
            "stepper": stepper.state(),
            "obs": obs,
            "running_returns": running_returns,
            "episode_returns": episode_returns,
            "critic_losses": critic_losses,
            "curve": curve,
            "gradient_updates": gradient_updates,
            "selection": selection.state(),
            "elapsed_s": earlier_s + time.perf_counter() - started,
            "random": generator_states(rng, device=device),
        }

    def metrics(env_steps: int) -> dict[str, Any]:
        return training_metrics(
            env_steps,
            wall_s(),
            episode_returns,
            gradient_updates=gradient_updates,
            compile_s=learner.compile_s,
            critic_losses=critic_losses,
            device=str(device),
            evaluations=selection.evaluations,
            best_evaluation=selection.best_evaluation,
        )

    for vector_step in range(first_step, vector_steps):
        env_steps = (vector_step + 1) * config.num_envs
        if env_steps <= config.learning_starts:
            unit_actions = rng.uniform(-1.0, 1.0, size=(config.num_envs, act_dim))
            if config.warm_up_noise:
                noise = rng.normal(noise_mean, config.exploration_noise, size=unit_actions.shape)
                unit_actions = np.clip(unit_actions + noise, -1.0, 1.0)
        else:
            with torch.no_grad():
                mean = learner.actor(torch.as_tensor(obs, device=device)).cpu().numpy()
            noise = rng.normal(noise_mean, config.exploration_noise, size=mean.shape)
            unit_actions = np.clip(mean + noise, -1.0, 1.0)
        unit_actions = unit_actions.astype(np.float32)
        step = stepper.step(unit_to_action(unit_actions, act_space))
        valid = step.valid
        learner.buffer.add(
            obs[valid],
            unit_actions[valid],
            step.rewards[valid],
            step.obs[valid],
            step.terminated[valid],
        )
        running_returns += np.where(valid, step.rewards, 0.0)
        for car in np.flatnonzero(step.terminated | step.truncated):
            episode_returns.append(float(running_returns[car]))
            running_returns[car] = 0.0
        obs = step.obs
        if env_steps > config.learning_starts:
            critic_loss = learner.update()
            gradient_updates += config.gradient_steps
            if vector_step % LOG_EVERY == 0:
                critic_losses.append(critic_loss.item())
            selection.maybe_evaluate(env_steps, config.num_envs, as_policy)

        done = vector_step + 1
        if done % LOG_EVERY and done < vector_steps:
            continue
        recent = episode_returns[-config.num_envs :]
        point = {
            "env_steps": float(env_steps),
            "mean_return": float(np.mean(recent)) if recent else float("nan"),
            "episodes": float(len(episode_returns)),
            "critic_loss": critic_losses[-1] if critic_losses else float("nan"),
        }
        curve.append(point)
        if progress is not None:
            speed = env_steps / wall_s()
            progress(
                Progress(env_steps, config.total_steps, "ddpg", steps_per_second=speed, point=point)
            )
        stop = done < vector_steps and end_of_unit(
            checkpoint, should_stop, functools.partial(state, done)
        )
        if stop:
            envs.close()
            policy = selection.best if selection.best is not None else as_policy()
            return TrainResult(policy, metrics(env_steps), curve, stopped=True)
    envs.close()
    env_steps = vector_steps * config.num_envs
    policy = selection.finish(env_steps, as_policy)
    return TrainResult(policy, metrics(env_steps), curve)
