"""TRPO: Trust Region Policy Optimization (Schulman et al. 2015), the generator of GAIL.

A Gaussian policy π(a|s) = N(μ_θ(s), diag(σ²)) (an MLP mean in the unit action box and a learned,
state-independent log σ) is improved by a step on the surrogate

    L(θ) = E[ π_θ(a|s) / π_old(a|s) · Â(s, a) ]   subject to   E[ KL(π_old(·|s) ‖ π_θ(·|s)) ] ≤ δ

with δ = `max_kl` (the paper's 1e-2). The step direction x solves F x = g, F the Fisher matrix of
the policy (the Hessian of the KL at θ_old) and g = ∇L: `conjugate_gradient` solves it with
Fisher-vector products alone (two backward passes, never F itself), the step is scaled to the
edge of the trust region, √(2δ / xᵀF x)·x, and a backtracking line search halves it until the
measured KL is within δ and the surrogate improves (`trpo_step`); no step at all is taken when
none qualifies.

Advantages come from generalized advantage estimation (GAE(γ, λ), `compute_gae`) on a value
baseline V(s) fitted by Adam on the λ-returns. An episode's end is not always an end of value: a
time limit (`truncated`) is bootstrapped with V of the true final observation, a termination
(a crash) with `terminal_value` (0 for the env's own rewards; GAIL passes the learned value of
the absorbing state, see `agents.gail`).

`TRPO.update(rollout, rewards)` takes the rewards apart from the rollout, so GAIL trains the same
learner on rewards from its discriminator; `train(config)` is plain TRPO on the env's rewards.

    result = train(TRPOConfig(env_id="Pendulum-v1", total_steps=200_000))
    result.policy.act(observations)  # the mean action μ_θ(s), clipped to the bounds

Written by hand: Stable-Baselines3 has no TRPO (sb3-contrib's cannot take learned rewards
without wrapping the env), and GAIL needs the update on arrays it computes itself.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Normal, kl_divergence

from agents.configs import TRPOConfig
from agents.continuous import box_spaces, game_name, make_box_vector_env, unit_to_action
from agents.demonstrations import Demonstrations
from agents.envs import VectorStepper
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


class GaussianPolicy(nn.Module):
    """π(a|s) = N(μ_θ(s), diag(exp(log σ))²) over the unit action box."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...], init_log_std: float
    ) -> None:
        super().__init__()
        self.mean_spec = mlp_spec(obs_dim, act_dim, hidden_sizes)
        self.mean = build_network(self.mean_spec)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def distribution(self, obs: torch.Tensor) -> Normal:
        return Normal(self.mean(obs), self.log_std.exp())


class ValueFunction(nn.Module):
    """V(s) = σ·f(s) + μ: the network f fits standardised returns, μ and σ follow the returns.

    Returns of a discounted learned reward run to hundreds; Adam at a small step size would take
    many iterations to grow f's output that far. `rescale` moves μ, σ to new returns and rescales
    f's last layer so that V is unchanged (PopArt's output preservation, van Hasselt et al. 2016).
    """

    return_mean: torch.Tensor
    return_std: torch.Tensor

    def __init__(self, obs_dim: int, hidden_sizes: tuple[int, ...]) -> None:
        super().__init__()
        self.net = build_network(mlp_spec(obs_dim, 1, hidden_sizes))
        self.register_buffer("return_mean", torch.zeros(()))
        self.register_buffer("return_std", torch.ones(()))

    def standardised(self, obs: torch.Tensor) -> torch.Tensor:
        """f(s) for observations batched over any leading dimensions."""
        return self.net(obs.reshape(-1, obs.shape[-1])).reshape(obs.shape[:-1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.standardised(obs) * self.return_std + self.return_mean

    @torch.no_grad()
    def rescale(self, returns: torch.Tensor) -> None:
        new_mean, new_std = returns.mean(), returns.std().clamp_min(1e-6)
        layers = self.net.layers
        assert isinstance(layers, nn.Sequential)
        last = layers[-1]
        assert isinstance(last, nn.Linear)
        last.weight.mul_(self.return_std / new_std)
        last.bias.mul_(self.return_std).add_(self.return_mean - new_mean).div_(new_std)
        self.return_mean.copy_(new_mean)
        self.return_std.copy_(new_std)


@dataclass
class Rollout:
    """`steps` vector steps of `num_envs` cars, arrays shaped (steps, num_envs, ...)."""

    obs: np.ndarray
    actions: np.ndarray
    """The sampled unit-box actions (before the env's clipping: their log-probability counts)."""
    env_rewards: np.ndarray
    next_obs: np.ndarray
    """True next observations (the final one where an episode ended)."""
    terminated: np.ndarray
    truncated: np.ndarray
    valid: np.ndarray
    """False where a row was an automatic reset, not a transition."""
    episode_returns: list[float]
    """Env returns of the episodes that ended during this rollout."""


class RolloutCollector:
    """Drives the cars with a Gaussian policy and hands out rollouts; episodes span rollouts."""

    def __init__(
        self,
        envs: gym.vector.VectorEnv,
        policy: GaussianPolicy,
        device: torch.device,
        seed: int,
        stagger: bool = False,
    ) -> None:
        self.envs = envs
        _, self.action_space = box_spaces(envs)
        self.stepper = VectorStepper(envs, np.float32)
        self.policy = policy
        self.device = device
        self.obs = self.stepper.reset(seed=seed, stagger=stagger)
        self.running_returns = np.zeros(envs.num_envs)

    def state(self) -> dict[str, Any]:
        """The envs, the observation to act on and the running returns, to resume from."""
        return {
            "stepper": self.stepper.state(),
            "obs": self.obs,
            "running_returns": self.running_returns,
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Continue from `state()`, in place of the envs this collector was made with."""
        self.envs.close()
        self.stepper = VectorStepper.restore(state["stepper"], np.float32)
        self.envs = self.stepper.envs
        self.obs, self.running_returns = state["obs"], state["running_returns"]

    def collect(self, steps: int) -> Rollout:
        columns: dict[str, list[np.ndarray]] = {
            name: [] for name in ("obs", "actions", "rewards", "next_obs", "term", "trunc", "valid")
        }
        finished: list[float] = []
        for _ in range(steps):
            with torch.no_grad():
                obs_t = torch.as_tensor(self.obs, device=self.device)
                actions = self.policy.distribution(obs_t).sample().cpu().numpy()
            step = self.stepper.step(unit_to_action(actions, self.action_space))
            for name, values in (
                ("obs", self.obs),
                ("actions", actions),
                ("rewards", step.rewards),
                ("next_obs", step.obs),
                ("term", step.terminated),
                ("trunc", step.truncated),
                ("valid", step.valid),
            ):
                columns[name].append(values)
            self.running_returns += np.where(step.valid, step.rewards, 0.0)
            for car in np.flatnonzero(step.terminated | step.truncated):
                finished.append(float(self.running_returns[car]))
                self.running_returns[car] = 0.0
            self.obs = step.obs
        stacked = {name: np.stack(values) for name, values in columns.items()}
        return Rollout(
            obs=stacked["obs"],
            actions=stacked["actions"].astype(np.float32),
            env_rewards=stacked["rewards"],
            next_obs=stacked["next_obs"],
            terminated=stacked["term"],
            truncated=stacked["trunc"],
            valid=stacked["valid"],
            episode_returns=finished,
        )


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    episode_ends: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE(γ, λ) advantages and λ-returns for (steps, num_envs) arrays.

    `next_values` is the value to bootstrap each transition from (V of the true next observation,
    or the terminal value where the episode terminated); `episode_ends` marks rows after which
    the next row belongs to another episode (terminations, truncations, resets), where the
    advantage recursion is cut. The last row of a rollout is cut too: its δ bootstraps from
    `next_values`, as a truncation does.
    """
    deltas = rewards + gamma * next_values - values
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    continues = 1.0 - episode_ends.float()
    for t in reversed(range(rewards.shape[0])):
        running = deltas[t] + gamma * gae_lambda * continues[t] * running
        advantages[t] = running
    return advantages, advantages + values


def conjugate_gradient(
    matrix_vector_product: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    iterations: int,
    tolerance: float = 1e-10,
) -> torch.Tensor:
    """Approximately solve A x = b for symmetric positive definite A given only x ↦ A x."""
    x = torch.zeros_like(b)
    residual = b.clone()
    direction = b.clone()
    residual_norm = residual @ residual
    for _ in range(iterations):
        product = matrix_vector_product(direction)
        step = residual_norm / (direction @ product)
        x += step * direction
        residual -= step * product
        new_residual_norm = residual @ residual
        if new_residual_norm < tolerance:
            break
        direction = residual + (new_residual_norm / residual_norm) * direction
        residual_norm = new_residual_norm
    return x


def _flat_parameters(module: nn.Module) -> torch.Tensor:
    return torch.cat([param.data.reshape(-1) for param in module.parameters()])


def _set_flat_parameters(module: nn.Module, flat: torch.Tensor) -> None:
    offset = 0
    for param in module.parameters():
        count = param.numel()
        param.data.copy_(flat[offset : offset + count].view_as(param))
        offset += count


def trpo_step(
    policy: GaussianPolicy,
    obs: torch.Tensor,
    actions: torch.Tensor,
    advantages: torch.Tensor,
    config: TRPOConfig,
) -> dict[str, float]:
    """One KL-constrained natural-gradient step of `policy` on flat (batch, ...) tensors."""
    params = list(policy.parameters())
    with torch.no_grad():
        old_distribution = policy.distribution(obs)
        old_log_probs = old_distribution.log_prob(actions).sum(-1)

    def surrogate() -> torch.Tensor:
        distribution = policy.distribution(obs)
        ratio = torch.exp(distribution.log_prob(actions).sum(-1) - old_log_probs)
        entropy = distribution.entropy().sum(-1).mean()
        return (ratio * advantages).mean() + config.entropy_coef * entropy

    def mean_kl() -> torch.Tensor:
        return kl_divergence(old_distribution, policy.distribution(obs)).sum(-1).mean()

    def fisher_vector_product(vector: torch.Tensor) -> torch.Tensor:
        kl_grads = torch.autograd.grad(mean_kl(), params, create_graph=True)
        flat_kl_grad = torch.cat([grad.reshape(-1) for grad in kl_grads])
        products = torch.autograd.grad(flat_kl_grad @ vector, params)
        return torch.cat([p.reshape(-1) for p in products]) + config.cg_damping * vector

    old_surrogate = surrogate()
    gradient = torch.cat([g.reshape(-1) for g in torch.autograd.grad(old_surrogate, params)])
    stats = {"kl": 0.0, "surrogate_gain": 0.0, "step_fraction": 0.0}
    if not torch.isfinite(gradient).all() or gradient.abs().max() == 0:
        return stats
    direction = conjugate_gradient(fisher_vector_product, gradient, config.cg_iterations)
    curvature = direction @ fisher_vector_product(direction)
    full_step = direction * torch.sqrt(2.0 * config.max_kl / curvature.clamp_min(1e-12))
    old_params = _flat_parameters(policy)
    for attempt in range(config.line_search_steps):
        fraction = config.line_search_shrink**attempt
        _set_flat_parameters(policy, old_params + fraction * full_step)
        with torch.no_grad():
            kl = mean_kl().item()
            gain = (surrogate() - old_surrogate).item()
        if math.isfinite(kl) and kl <= config.max_kl and gain > 0:
            return {"kl": kl, "surrogate_gain": gain, "step_fraction": fraction}
    _set_flat_parameters(policy, old_params)
    return stats


class TRPO:
    """A Gaussian policy, its value baseline, and the update that improves both."""

    def __init__(
        self,
        config: TRPOConfig,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Box,
    ) -> None:
        self.config = config
        self.device = resolve_device(config.device)
        obs_dim, act_dim = observation_space.shape[0], action_space.shape[0]
        self.policy = GaussianPolicy(obs_dim, act_dim, config.hidden_sizes, config.init_log_std).to(
            self.device
        )
        self.value = ValueFunction(obs_dim, config.hidden_sizes).to(self.device)
        self.value_optimizer = torch.optim.Adam(self.value.parameters(), lr=config.value_lr)

    def advantages(
        self, rollout: Rollout, rewards: np.ndarray, terminal_value: float = 0.0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """GAE advantages and λ-returns, (steps, num_envs), of `rollout` scored with `rewards`:
        a truncated transition bootstraps from V of its true next observation, a terminated one
        from `terminal_value`."""
        if rewards.shape != rollout.env_rewards.shape:
            raise ValueError(
                f"rewards of shape {rewards.shape} do not match the rollout's "
                f"{rollout.env_rewards.shape}"
            )
        terminated = self._tensor(rollout.terminated)
        with torch.no_grad():
            values = self.value(self._tensor(rollout.obs))
            next_values = self.value(self._tensor(rollout.next_obs))
        next_values = terminated * terminal_value + (1.0 - terminated) * next_values
        episode_ends = self._tensor(rollout.terminated | rollout.truncated | ~rollout.valid)
        return compute_gae(
            self._tensor(rewards),
            values,
            next_values,
            episode_ends,
            self.config.gamma,
            self.config.gae_lambda,
        )

    def update(
        self, rollout: Rollout, rewards: np.ndarray, terminal_value: float = 0.0
    ) -> dict[str, float]:
        """Improve the policy on `rollout` scored with `rewards` (steps, num_envs), then refit
        the value baseline; a terminated transition bootstraps from `terminal_value`."""
        advantages, returns = self.advantages(rollout, rewards, terminal_value)
        valid = torch.as_tensor(rollout.valid, device=self.device)
        obs, actions = self._tensor(rollout.obs)[valid], self._tensor(rollout.actions)[valid]
        advantages, returns = advantages[valid], returns[valid]
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        stats = trpo_step(self.policy, obs, actions, advantages, self.config)
        stats["value_loss"] = self._fit_value(obs, returns)
        return stats

    def state(self) -> dict[str, Any]:
        """The policy, the value baseline and its optimiser, to resume from."""
        return {
            "policy": self.policy.state_dict(),
            "value": self.value.state_dict(),
            "value_optimizer": self.value_optimizer.state_dict(),
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.value.load_state_dict(state["value"])
        self.value_optimizer.load_state_dict(state["value_optimizer"])

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array, dtype=torch.float32, device=self.device)

    def _fit_value(self, obs: torch.Tensor, returns: torch.Tensor) -> float:
        """Fit V to the λ-returns; the loss reported is in standardised units."""
        self.value.rescale(returns)
        targets = (returns - self.value.return_mean) / self.value.return_std
        loss = torch.zeros(())
        for _ in range(self.config.value_epochs):
            for batch in torch.randperm(len(obs), device=obs.device).split(
                self.config.value_batch_size
            ):
                loss = nn.functional.mse_loss(self.value.standardised(obs[batch]), targets[batch])
                self.value_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.value_optimizer.step()
        return loss.item()

    def as_policy(
        self,
        env_id: str,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Box,
        algorithm: str,
        hyperparameters: dict[str, Any],
        alpha: float | None = None,
        demo_episode_ids: tuple[str | int, ...] = (),
        mean: nn.Module | None = None,
        timing: Mapping[str, Any] | None = None,
    ) -> Policy:
        """The mean action μ_θ(s) as a `Policy` (on the CPU), the form policy files take;
        `mean` stands in for the policy's own mean network (e.g. an average of its iterates,
        of the same architecture); `timing`, a timed student's settings (`agents.timing`,
        "Continuous students": `observation_space` is then the env's, without the previous
        action its network also reads)."""
        return make_policy(
            copy.deepcopy(self.policy.mean if mean is None else mean).cpu(),
            game=game_name(env_id),
            env_id=env_id,
            observation_space=observation_space,
            action_space=action_space,
            algorithm=algorithm,
            outputs="actions",
            network_spec=self.policy.mean_spec,
            hyperparameters=hyperparameters,
            alpha=alpha,
            demo_episode_ids=demo_episode_ids,
            timing=timing,
        )


def iteration_row(env_steps: int, stats: Mapping[str, float], rollout: Rollout) -> dict[str, float]:
    """One point of a TRPO learner's learning curve: the env steps so far, the update's stats and
    the mean env return of the episodes the rollout finished (NaN when none)."""
    returns = rollout.episode_returns
    return {
        "env_steps": float(env_steps),
        **stats,
        "mean_env_return": float(np.mean(returns)) if returns else float("nan"),
    }


def train(
    config: TRPOConfig,
    demos: Demonstrations | None = None,
    *,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    checkpoint: Checkpoint | None = None,
) -> TrainResult:
    """Plain TRPO on the env's rewards: the mean-action policy, metrics and learning curve.

    TRPO learns from its own rollouts: `demos` must be None. `progress` gets each iteration's
    stats as a learning-curve point; `should_stop` is asked after each, and `checkpoint` saves
    the whole state then when due and on a stop (a run resumes from it).
    """
    if demos is not None:
        raise ValueError("TRPO learns from its own rollouts: it takes no demonstrations")
    saved = load_checkpoint(checkpoint, config)
    torch.manual_seed(config.seed)
    envs = make_box_vector_env(config.env_id, config.num_envs, config.env_kwargs)
    obs_space, act_space = box_spaces(envs)
    learner = TRPO(config, obs_space, act_space)
    collector = RolloutCollector(
        envs, learner.policy, learner.device, config.seed, stagger=config.stagger_episodes
    )
    rollout_steps = config.steps_per_iteration // config.num_envs
    episode_returns: list[float] = []
    curve: list[dict[str, float]] = []
    env_steps, earlier_s = 0, 0.0
    if saved is not None:
        learner.restore(saved["learner"])
        collector.restore(saved["collector"])
        episode_returns, curve = saved["episode_returns"], saved["curve"]
        env_steps, earlier_s = saved["env_steps"], saved["elapsed_s"]
        restore_generators(saved["random"], device=learner.device)
    started = time.perf_counter()

    def state() -> dict[str, Any]:
        return {
            "config": config_dict(config),
            "learner": learner.state(),
            "collector": collector.state(),
            "episode_returns": episode_returns,
            "curve": curve,
            "env_steps": env_steps,
            "elapsed_s": earlier_s + time.perf_counter() - started,
            "random": generator_states(device=learner.device),
        }

    stopped = False
    while env_steps < config.total_steps and not stopped:
        rollout = collector.collect(rollout_steps)
        env_steps += rollout_steps * config.num_envs
        stats = learner.update(rollout, rollout.env_rewards)
        episode_returns.extend(rollout.episode_returns)
        curve.append(iteration_row(env_steps, stats, rollout))
        wall_s = earlier_s + time.perf_counter() - started
        if progress is not None:
            speed = env_steps / wall_s
            progress(Progress(env_steps, config.total_steps, "trpo", "env_steps", speed, curve[-1]))
        stopped = env_steps < config.total_steps and end_of_unit(checkpoint, should_stop, state)
    wall_s = earlier_s + time.perf_counter() - started
    policy = learner.as_policy(
        config.env_id,
        obs_space,
        act_space,
        algorithm="trpo",
        hyperparameters=config_dict(config),
    )
    collector.envs.close()
    return TrainResult(policy, training_metrics(env_steps, wall_s, episode_returns), curve, stopped)
