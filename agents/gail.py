"""GAIL and the paper's hybrid GAIL: a TRPO policy taught by a discriminator (paper §3.2.2).

Generative adversarial imitation learning (Ho & Ermon 2016) trains a discriminator
D(s, a) ∈ (0, 1) to tell the student policy's state-action pairs from a demonstrator's, and the
policy (TRPO, `agents.trpo`) to fool it. The paper's hybrid (its Eq. (1)) has *two*
demonstrators, the RL teacher (DDPG, τ_RL) and the human expert (τ_HE), and the discriminator
maximises

    E_{τ∼π}[log D(s,a)] + α·E_{τ_RL}[log(1 − D(s,a))] + (1 − α)·E_{τ_HE}[log(1 − D(s,a))]

so it learns to separate the policy from the α-mixture of the two demonstrators' occupancy
measures, and the policy converges towards that mixture. α = 0 is plain GAIL on the human demos,
α = 1 plain GAIL on the teacher's. The two sources are sampled independently (as in the paper)
and *both* are in every discriminator batch, each term averaged over its own samples and weighted
by α or 1 − α (`hybrid_discriminator_loss`): a weighted loss, not a lottery over which source
fills a batch, so the weights hold exactly in every update.

Sign convention: as in the paper, D is high for the *policy* (D → 1 means "the student did this").
Its logit ℓ(s, a) = log D − log(1 − D). The policy's reward is

    r(s, a) = log(1 − D(s,a)) − log D(s,a) = −ℓ(s, a)

(`learned_rewards`), the log density ratio log ρ_demo/ρ_π at the optimal discriminator: positive
where the pair looks like the demonstrators', negative where it looks like the student's, zero
where the two are indistinguishable.

Episode ends must not bias this reward towards dying early or living long for its own sake.
GAIL's usual rewards have a constant sign: −log D > 0 pays the car for every step it survives,
log(1 − D) < 0 pays it to crash at once. Here:

- the reward −ℓ has no constant offset: its sign says only which demonstrator-likeness the pair
  has;
- a time limit (`truncated`) is not an end of value: TRPO bootstraps it with V of the true final
  observation;
- a termination (a crash) moves the car into an *absorbing state* s_∅ (Kostrikov et al. 2019,
  "Discriminator-Actor-Critic") that the discriminator judges like any other pair, from an
  indicator input: each terminated episode adds one absorbing sample to its source's samples.
  The value of s_∅ is r(s_∅)/(1 − γ) (it loops forever), which TRPO uses as the terminal value.
  So crashing is worth exactly what the discriminator says the demonstrators' crashes are worth:
  penalised when demonstrators do not crash and the student does, neutral when both do alike,
  and never a free exit from negative rewards.

Rewards are clipped to ±`reward_clip` so a discriminator that has become certain cannot blow up
the value targets. `gradient_penalty` > 0 adds DAC's gradient penalty to the discriminator's loss
(`gradient_penalty`), which keeps the reward a smooth function of the pair; the paper's
discriminator is unregularised, and so is the default.

`policy_averaging` > 0 scores and returns an exponential moving average of the policy's
iterates rather than the last one (off by default: the paper scores one iterate).

`bc_warm_start_steps` > 0 first regresses the policy's mean on the demonstrators (α-weighted like
Eq. (1), both sources in every batch): a shortcut for CPU budgets far below the paper's 5e6 steps,
off by default.

    human = demonstrations_from_bot(games.GAMES["racer"], "humanlike", num_episodes=20)
    teacher = record_policy_demonstrations(ddpg_policy, "humanlike/Racer-v0", num_episodes=20)
    policy, metrics = train(GAILConfig(alpha=0.5), human=human.demos, teacher=teacher.demos)

Written by hand: the `imitation` package pins gymnasium 0.29 and SB3 2.2 and does not install
beside gymnasium 1.x, and the hybrid objective needs the discriminator loss itself.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from agents.bot_demos import play_bot
from agents.continuous import action_to_unit, make_box_vector_env, unit_to_action
from agents.evaluate import CheckpointSelection
from agents.networks import build_network, mlp_spec
from agents.policy import Policy
from agents.trpo import TRPO, GaussianPolicy, RolloutCollector, TRPOConfig
from games import GAMES, GameSpec

MIN_BC_STD = 0.05
"""Floor of the policy's σ after a behaviour-cloning warm start (a deterministic demonstrator's
residuals can be near zero, and TRPO still needs to explore)."""
MIN_FEATURE_STD = 1e-2
"""Floor of the per-feature standard deviation the discriminator standardises with."""


@dataclass
class Demonstrations:
    """One demonstrator's transitions, flat over its episodes."""

    observations: np.ndarray
    """(n, obs_dim): what the demonstrator saw before each action."""
    actions: np.ndarray
    """(n, act_dim): its actions in the unit box [-1, 1]^act_dim."""
    terminated: np.ndarray
    """(n,) bool: True on the last transition of an episode that ended by termination (a crash),
    not by the time limit."""

    def __post_init__(self) -> None:
        count = len(self.observations)
        if self.observations.ndim != 2 or self.actions.ndim != 2:
            raise ValueError(
                "demonstrations need (n, obs_dim) observations and (n, act_dim) actions, got "
                f"shapes {self.observations.shape} and {self.actions.shape}"
            )
        if len(self.actions) != count or self.terminated.shape != (count,):
            raise ValueError(
                f"demonstrations disagree on their length: {count} observations, "
                f"{len(self.actions)} actions, {self.terminated.shape} termination flags"
            )
        if count == 0:
            raise ValueError("demonstrations are empty")


@dataclass
class Recording:
    """Demonstrations and the game's score of each recorded episode."""

    demos: Demonstrations
    episode_scores: list[float]
    episode_ids: list[str]


@dataclass
class GAILConfig:
    alpha: float = 0.0
    """Trade-off between the RL teacher (α) and the human expert (1 − α); 0 is plain GAIL."""
    trpo: TRPOConfig = field(default_factory=TRPOConfig)
    """The generator; its `total_steps` is the training length."""
    discriminator_lr: float = 1e-3
    discriminator_hidden_sizes: tuple[int, ...] = (100, 100)
    discriminator_epochs: int = 1
    """Passes over each rollout's policy samples per iteration."""
    discriminator_batch_size: int = 512
    """Policy samples per discriminator batch; each batch also draws as many samples from each
    demonstrator with a positive weight."""
    reward_clip: float = 10.0
    gradient_penalty: float = 0.0
    """Weight λ of the discriminator's gradient penalty (`gradient_penalty`; DAC uses 10). The
    paper trains an unregularised discriminator: 0."""
    bc_warm_start_steps: int = 0
    """Gradient steps of behaviour cloning before the adversarial phase (0: none, as in plain
    GAIL). Each step regresses the policy's mean on both demonstrators, α-weighted like Eq. (1)."""
    bc_lr: float = 1e-3
    bc_batch_size: int = 256
    policy_averaging: float = 0.0
    """Decay β of an exponential moving average of the policy's mean network over the TRPO
    iterations, θ̄ ← βθ̄ + (1 − β)θ, started at the (warm-started) initial policy; with β > 0 the
    student evaluated and returned is the average θ̄, while training goes on with θ (0: the last
    iterate, as in the paper). GAN generators oscillate around the game's equilibrium, and an
    average of their iterates lies nearer it than any one of them (Yazıcı et al. 2019); on the
    racer the student's score swings by ±15 between iterates 100,000 steps apart."""
    eval_every: int = 0
    """Environment steps between evaluations of the mean-action policy (0: none). With an
    `evaluate` callback, `train` returns the best evaluated policy rather than the last one: the
    adversarial game does not converge to a point, and the student's score drifts with it. A
    behaviour-cloning warm start is evaluated too, as the iterate of 0 env steps."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if self.gradient_penalty < 0:
            raise ValueError(f"gradient_penalty must be >= 0, got {self.gradient_penalty}")
        if self.reward_clip <= 0:
            raise ValueError(f"reward_clip must be positive, got {self.reward_clip}")
        if self.discriminator_batch_size < 1 or self.discriminator_epochs < 1:
            raise ValueError("discriminator_batch_size and discriminator_epochs must be >= 1")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0, got {self.eval_every}")
        if not 0.0 <= self.policy_averaging < 1.0:
            raise ValueError(f"policy_averaging must be in [0, 1), got {self.policy_averaging}")
        if self.bc_warm_start_steps < 0 or self.bc_batch_size < 1:
            raise ValueError("bc_warm_start_steps must be >= 0 and bc_batch_size >= 1")


@dataclass
class PairBatch:
    """Discriminator inputs: observations, unit-box actions, absorbing-state indicators."""

    obs: torch.Tensor
    actions: torch.Tensor
    absorbing: torch.Tensor

    def __len__(self) -> int:
        return len(self.obs)

    def take(self, index: torch.Tensor) -> PairBatch:
        return PairBatch(self.obs[index], self.actions[index], self.absorbing[index])

    def sample(self, count: int, generator: torch.Generator) -> PairBatch:
        index = torch.randint(0, len(self), (count,), generator=generator)
        return self.take(index)


def pairs_with_absorbing(obs: np.ndarray, actions: np.ndarray, terminated: np.ndarray) -> PairBatch:
    """The transitions' pairs plus one absorbing-state pair (zero observation and action,
    indicator 1) for every termination among them."""
    absorbing_count = int(np.count_nonzero(terminated))
    zeros_obs = np.zeros((absorbing_count, obs.shape[1]), dtype=np.float32)
    zeros_act = np.zeros((absorbing_count, actions.shape[1]), dtype=np.float32)
    indicator = np.concatenate([np.zeros(len(obs)), np.ones(absorbing_count)])
    return PairBatch(
        obs=torch.as_tensor(np.concatenate([obs, zeros_obs]), dtype=torch.float32),
        actions=torch.as_tensor(np.concatenate([actions, zeros_act]), dtype=torch.float32),
        absorbing=torch.as_tensor(indicator, dtype=torch.float32),
    )


class Discriminator(nn.Module):
    """D(s, a) as a logit, high for the policy. Observations are standardised with the
    demonstrations' statistics; the absorbing state has its own indicator input."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: tuple[int, ...],
        obs_mean: np.ndarray,
        obs_std: np.ndarray,
    ) -> None:
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.net = build_network(mlp_spec(obs_dim + act_dim + 1, 1, hidden_sizes))
        self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.as_tensor(obs_std, dtype=torch.float32))

    def features(self, pairs: PairBatch) -> torch.Tensor:
        """The network's inputs: standardised observation, action, absorbing indicator."""
        real = 1.0 - pairs.absorbing[:, None]
        obs = (pairs.obs - self.obs_mean) / self.obs_std * real
        return torch.cat([obs, pairs.actions * real, pairs.absorbing[:, None]], dim=-1)

    def logits_of_features(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features).squeeze(-1)

    def logits(self, pairs: PairBatch) -> torch.Tensor:
        return self.logits_of_features(self.features(pairs))


Source = TypeVar("Source")
"""A demonstrator's samples in any form: `Demonstrations`, `PairBatch`."""


def weighted_sources(
    teacher: Source | None, human: Source | None, alpha: float
) -> list[tuple[float, Source]]:
    """The demonstrators Eq. (1) weighs, with their weights α and 1 − α; a source with zero
    weight may be None and is left out, one with a positive weight must be given."""
    sources: list[tuple[float, Source]] = []
    for weight, source, name in ((alpha, teacher, "teacher"), (1.0 - alpha, human, "human")):
        if weight == 0.0:
            continue
        if source is None:
            raise ValueError(f"alpha = {alpha} weighs the {name} demonstrations, but none given")
        sources.append((weight, source))
    return sources


def hybrid_discriminator_loss(
    discriminator: Discriminator,
    policy: PairBatch,
    teacher: PairBatch | None,
    human: PairBatch | None,
    alpha: float,
) -> torch.Tensor:
    """The negated Eq. (1), for gradient descent:

    −( E_π[log D] + α·E_RL[log(1 − D)] + (1 − α)·E_HE[log(1 − D)] ),

    with log D = −softplus(−ℓ) and log(1 − D) = −softplus(ℓ) on the logits ℓ. A source with zero
    weight may be None (and is not evaluated at all).
    """
    loss = nn.functional.softplus(-discriminator.logits(policy)).mean()
    for weight, source in weighted_sources(teacher, human, alpha):
        loss = loss + weight * nn.functional.softplus(discriminator.logits(source)).mean()
    return loss


def gradient_penalty(
    discriminator: Discriminator,
    policy: PairBatch,
    teacher: PairBatch | None,
    human: PairBatch | None,
    alpha: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """The discriminator's gradient penalty of DAC (Kostrikov et al. 2019, after WGAN-GP):
    E[(‖∇ℓ(x̂)‖₂ − 1)²] at points x̂ drawn uniformly on the segments between policy and
    demonstrator inputs, each demonstrator's term weighted by its α weight as in Eq. (1).

    It keeps the logit ℓ, and so the policy's reward −ℓ, a smooth function of the state and
    action: unpenalised, a discriminator that can separate the student from the demonstrators
    sharpens into a step, and a student that strays a little from the demonstrated pairs sees the
    same clipped penalty wherever it is, with no slope back towards them. Each source batch
    must hold as many pairs as the policy batch.
    """
    policy_features = discriminator.features(policy)
    penalty = torch.zeros((), device=policy_features.device)
    for weight, source in weighted_sources(teacher, human, alpha):
        if len(source) != len(policy):
            raise ValueError(
                f"gradient penalty pairs {len(policy)} policy samples with {len(source)} "
                "demonstrated ones; they must be as many"
            )
        mix = torch.rand((len(policy), 1), generator=generator).to(policy_features.device)
        points = (mix * policy_features + (1.0 - mix) * discriminator.features(source)).detach()
        points.requires_grad_(True)
        (gradient,) = torch.autograd.grad(
            discriminator.logits_of_features(points).sum(), points, create_graph=True
        )
        penalty = penalty + weight * (gradient.norm(dim=-1) - 1.0).square().mean()
    return penalty


def learned_rewards(discriminator: Discriminator, pairs: PairBatch, clip: float) -> torch.Tensor:
    """r = log(1 − D) − log D = −ℓ, clipped to ±clip: positive where a pair looks demonstrated."""
    with torch.no_grad():
        return (-discriminator.logits(pairs)).clamp(-clip, clip)


def absorbing_value(discriminator: Discriminator, gamma: float, clip: float) -> float:
    """V(s_∅) = r(s_∅) / (1 − γ): the absorbing state loops on itself forever."""
    absorbing = PairBatch(
        obs=torch.zeros((1, discriminator.obs_dim)),
        actions=torch.zeros((1, discriminator.act_dim)),
        absorbing=torch.ones(1),
    )
    reward = learned_rewards(discriminator, absorbing, clip).item()
    return reward / (1.0 - gamma) if gamma < 1.0 else reward


def behaviour_cloning_warm_start(
    policy: GaussianPolicy,
    teacher: PairBatch | None,
    human: PairBatch | None,
    config: GAILConfig,
    generator: torch.Generator,
) -> float:
    """Regress the policy's mean on α·(teacher's actions) and (1 − α)·(human's actions), both
    sources in every batch (absorbing pairs left out), then set its σ to the residuals' RMS;
    returns the last loss.

    A CPU-budget shortcut, off by default: it starts the adversarial phase near the
    demonstrators instead of at a car that does not move, which the paper's 5e6 GAIL steps
    would otherwise have to cover."""
    optimizer = torch.optim.Adam(policy.mean.parameters(), lr=config.bc_lr)
    device = policy.log_std.device
    sources = [
        (weight, pairs.take(pairs.absorbing == 0))
        for weight, pairs in weighted_sources(teacher, human, config.alpha)
    ]
    loss = torch.zeros(())
    for _ in range(config.bc_warm_start_steps):
        loss = torch.zeros((), device=device)
        for weight, pairs in sources:
            batch = pairs.sample(config.bc_batch_size, generator)
            predicted = policy.mean(batch.obs.to(device))
            loss = loss + weight * nn.functional.mse_loss(predicted, batch.actions.to(device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    if config.bc_warm_start_steps > 0:
        # The Gaussian's maximum-likelihood spread around the fitted mean: the residuals' RMS per
        # action dimension, α-weighted like the mean. Left at its initial σ, a policy whose mean
        # now drives like the demonstrators would explore with σ ≈ 0.6 in the unit box, crash,
        # and unlearn the warm start in the first adversarial iterations.
        with torch.no_grad():
            squared = sum(
                weight
                * (policy.mean(pairs.obs.to(device)) - pairs.actions.to(device)).square().mean(0)
                for weight, pairs in sources
            ) / sum(weight for weight, _ in sources)
            policy.log_std.copy_(squared.sqrt().clamp(min=MIN_BC_STD).log())
    return loss.item()


def train(
    config: GAILConfig,
    human: Demonstrations | None,
    teacher: Demonstrations | None = None,
    on_iteration: Callable[[int, dict[str, float]], None] | None = None,
    demo_episode_ids: tuple[str, ...] = (),
    evaluate: Callable[[Policy], float] | None = None,
) -> tuple[Policy, dict[str, Any]]:
    """Train a (hybrid) GAIL student; returns its mean-action policy and the metrics.

    `human` may be None only for α = 1 and `teacher` only for α = 0. `evaluate(policy)` scores
    the current policy every `config.eval_every` env steps (and once at the end); the
    best-scoring one is returned.
    """
    alpha, trpo_config = config.alpha, config.trpo
    used = [demos for _, demos in weighted_sources(teacher, human, alpha)]
    torch.manual_seed(trpo_config.seed)
    generator = torch.Generator().manual_seed(trpo_config.seed)
    envs = make_box_vector_env(trpo_config.env_id, trpo_config.num_envs, trpo_config.env_kwargs)
    obs_space, act_space = envs.single_observation_space, envs.single_action_space
    for demos in used:
        if demos.observations.shape[1:] != obs_space.shape or (
            demos.actions.shape[1:] != act_space.shape
        ):
            raise ValueError(
                f"demonstrations of shapes {demos.observations.shape[1:]} / "
                f"{demos.actions.shape[1:]} do not fit {trpo_config.env_id}'s spaces "
                f"{obs_space.shape} / {act_space.shape}"
            )
    all_obs = np.concatenate([demos.observations for demos in used])
    discriminator = Discriminator(
        obs_space.shape[0],
        act_space.shape[0],
        config.discriminator_hidden_sizes,
        obs_mean=all_obs.mean(axis=0),
        # A feature the demonstrators barely vary must not become a giveaway of the student.
        obs_std=np.maximum(all_obs.std(axis=0), MIN_FEATURE_STD),
    )
    optimizer = torch.optim.Adam(discriminator.parameters(), lr=config.discriminator_lr)
    # Each weighted demonstrator's pairs; None for one that Eq. (1) does not weigh.
    demo_pairs = {
        name: pairs_with_absorbing(demos.observations, demos.actions, demos.terminated)
        if weight > 0 and demos is not None
        else None
        for name, weight, demos in (("teacher", alpha, teacher), ("human", 1.0 - alpha, human))
    }

    learner = TRPO(trpo_config, obs_space, act_space)
    bc_loss = behaviour_cloning_warm_start(
        learner.policy, demo_pairs["teacher"], demo_pairs["human"], config, generator
    )
    collector = RolloutCollector(
        envs, learner.policy, learner.device, trpo_config.seed, stagger=trpo_config.stagger_episodes
    )
    rollout_steps = trpo_config.steps_per_iteration // trpo_config.num_envs
    history: list[dict[str, float]] = []
    episode_returns: list[float] = []

    # The averaged student (policy_averaging): a copy of the mean network that follows the
    # iterates; training never reads it.
    averaged_mean = copy.deepcopy(learner.policy.mean) if config.policy_averaging else None

    def as_policy() -> Policy:
        return learner.as_policy(
            trpo_config.env_id,
            obs_space,
            act_space,
            algorithm="gail" if alpha in (0.0, 1.0) else "hybrid_gail",
            hyperparameters=dataclasses.asdict(config),
            alpha=alpha,
            demo_episode_ids=demo_episode_ids,
            mean=averaged_mean,
        )

    selection = CheckpointSelection(evaluate, config.eval_every)
    if config.bc_warm_start_steps > 0 and config.eval_every:
        # The warm start is a candidate like any later iterate: the adversarial phase does not
        # always improve on it (on the racer it drifts away from a DDPG teacher it cloned well).
        selection.evaluate_now(0, as_policy)

    env_steps = 0
    started = time.perf_counter()
    while env_steps < trpo_config.total_steps:
        rollout = collector.collect(rollout_steps)
        env_steps += rollout_steps * trpo_config.num_envs
        episode_returns.extend(rollout.episode_returns)
        executed = np.clip(rollout.actions, -1.0, 1.0)
        valid = rollout.valid
        policy_pairs = pairs_with_absorbing(
            rollout.obs[valid], executed[valid], rollout.terminated[valid]
        )
        discriminator_loss = 0.0
        for _ in range(config.discriminator_epochs):
            order = torch.randperm(len(policy_pairs), generator=generator)
            for batch in order.split(config.discriminator_batch_size):
                policy_batch = policy_pairs.take(batch)
                teacher_batch, human_batch = (
                    None if pairs is None else pairs.sample(len(batch), generator)
                    for pairs in (demo_pairs["teacher"], demo_pairs["human"])
                )
                loss = hybrid_discriminator_loss(
                    discriminator, policy_batch, teacher_batch, human_batch, alpha
                )
                if config.gradient_penalty > 0:
                    loss = loss + config.gradient_penalty * gradient_penalty(
                        discriminator, policy_batch, teacher_batch, human_batch, alpha, generator
                    )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                discriminator_loss = loss.item()

        step_pairs = PairBatch(
            obs=torch.as_tensor(rollout.obs.reshape(-1, obs_space.shape[0])),
            actions=torch.as_tensor(executed.reshape(-1, act_space.shape[0])),
            absorbing=torch.zeros(rollout.obs.shape[0] * rollout.obs.shape[1]),
        )
        rewards = learned_rewards(discriminator, step_pairs, config.reward_clip)
        rewards = rewards.reshape(rollout.env_rewards.shape).numpy()
        terminal_value = absorbing_value(discriminator, trpo_config.gamma, config.reward_clip)
        stats = learner.update(rollout, rewards, terminal_value=terminal_value)
        if averaged_mean is not None:
            with torch.no_grad():
                torch._foreach_lerp_(
                    list(averaged_mean.parameters()),
                    list(learner.policy.mean.parameters()),
                    1.0 - config.policy_averaging,
                )
        stats.update(
            discriminator_loss=discriminator_loss,
            mean_learned_reward=float(rewards[valid].mean()),
            terminal_value=terminal_value,
            mean_env_return=float(np.mean(rollout.episode_returns))
            if rollout.episode_returns
            else float("nan"),
        )
        history.append({"env_steps": float(env_steps), **stats})
        if on_iteration is not None:
            on_iteration(env_steps, stats)
        selection.maybe_evaluate(env_steps, rollout_steps * trpo_config.num_envs, as_policy)
    # Training speed leaves the evaluations out: they are the caller's episodes.
    wall_s = time.perf_counter() - started - selection.seconds
    policy = selection.finish(env_steps, as_policy)
    envs.close()
    metrics = {
        "env_steps": env_steps,
        "wall_s": wall_s,
        "steps_per_second": env_steps / wall_s,
        "episode_returns": episode_returns,
        "history": history,
        "bc_loss": bc_loss,
        "evaluations": selection.evaluations,
        "best_evaluation": selection.best_evaluation,
    }
    return policy, metrics


def record_policy_demonstrations(
    policy: Policy,
    env_id: str,
    num_episodes: int,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    action_noise: float = 0.0,
) -> Recording:
    """τ_RL: roll out a (teacher) policy for `num_episodes` episodes.

    `action_noise` σ > 0 adds N(0, σ²) to every action in the unit box (clipped to it) before it
    is executed, and the executed action is what is recorded: the teacher becomes a stochastic
    demonstrator. A deterministic teacher's pairs lie on the curve a = μ(s), which a
    discriminator tells from any Gaussian student by the student's spread alone, whatever it
    drives like; and its trajectories never leave the line it races, so a student imitating it
    has never seen the way back from its own errors (the noise injection of DART, Laskey et al.
    2017). 0 records the deterministic policy.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be at least 1, got {num_episodes}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    env = gym.make(env_id, **dict(env_kwargs or {}))
    policy.check_env(env)
    noise = np.random.default_rng(seed)
    spec = next((game for game in GAMES.values() if game.env_id == env_id), None)
    observations: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    terminated_flags: list[bool] = []
    scores: list[float] = []
    for episode in range(num_episodes):
        observation, _ = env.reset(seed=seed + episode)
        rewards: list[float] = []
        infos: list[dict[str, Any]] = []
        done = False
        while not done:
            action = policy.act(observation)
            if action_noise > 0:
                unit = action_to_unit(action, env.action_space)
                action = unit_to_action(
                    unit + noise.normal(0.0, action_noise, unit.shape), env.action_space
                )
            observations.append(observation)
            actions.append(action_to_unit(action, env.action_space))
            observation, reward, terminated, truncated, info = env.step(action)
            rewards.append(float(reward))
            infos.append(info)
            terminated_flags.append(bool(terminated))
            done = terminated or truncated
        scores.append(_episode_score(spec, rewards, infos))
    env.close()
    demos = Demonstrations(
        observations=np.stack(observations).astype(np.float32),
        actions=np.stack(actions).astype(np.float32),
        terminated=np.asarray(terminated_flags),
    )
    ids = [f"{env_id}-{policy.metadata['algorithm']}-seed{seed + i}" for i in range(num_episodes)]
    return Recording(demos=demos, episode_scores=scores, episode_ids=ids)


def demonstrations_from_bot(
    game: GameSpec,
    bot_name: str,
    num_episodes: int,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
) -> Recording:
    """τ_HE stand-in: the game's scripted bot played through its key map (`agents.bot_demos`)
    on `gym.make(game.env_id, **env_kwargs)`."""
    played = play_bot(game, bot_name, num_episodes=num_episodes, seed=seed, env_kwargs=env_kwargs)
    action_space = gym.make(game.env_id, **dict(env_kwargs or {})).action_space
    ends = np.flatnonzero(np.diff(played.episode_of_frame, append=-1) != 0)
    terminated = np.zeros(len(played.actions), dtype=bool)
    terminated[ends] = np.asarray(played.episode_terminated)
    demos = Demonstrations(
        observations=played.observations.astype(np.float32),
        actions=action_to_unit(played.actions, action_space).astype(np.float32),
        terminated=terminated,
    )
    scores = [
        _episode_score(game, rewards, infos)
        for rewards, infos in zip(played.episode_rewards, played.episode_infos, strict=True)
    ]
    return Recording(demos=demos, episode_scores=scores, episode_ids=list(played.episode_ids))


def _episode_score(
    game: GameSpec | None, rewards: list[float] | np.ndarray, infos: list[dict[str, Any]]
) -> float:
    """The game's metric of one episode; the return for envs that are not one of the games."""
    return float(game.score(rewards, infos)) if game is not None else float(np.sum(rewards))
