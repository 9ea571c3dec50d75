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

Both demonstrators come as `agents.demonstrations.Demonstrations` (the human's from the database
or a bot, the teacher's from `agents.demonstrations.record_policy`); their actions are read in the
unit box, as the policy acts.

`timing="previous_action"` makes a student that carries time (smooth steering): the policy, its
value baseline and the discriminator read each observation with the previous action appended,
the student's own in its rollouts (`agents.timing.PreviousActionVectorEnv`), each
demonstrator's own in its pairs, so the learned reward judges how the wheel moves from one step
to the next as well as where it points; the policy file carries its previous action at run time
(`agents.timing`, "Continuous students").

`bc_warm_start_steps` > 0 first regresses the policy's mean on the demonstrators (α-weighted like
Eq. (1), both sources in every batch): a shortcut for CPU budgets far below the paper's 5e6 steps,
off by default.

    human = record_bot(games.GAMES["racer"], "humanlike", num_episodes=20)
    teacher = record_policy(ddpg_policy, "humanlike/Racer-v0", num_episodes=20, action_noise=0.2)
    result = train(GAILConfig(alpha=0.5), human, teacher_demos=teacher)

Written by hand: the `imitation` package pins gymnasium 0.29 and SB3 2.2 and does not install
beside gymnasium 1.x, and the hybrid objective needs the discriminator loss itself.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from agents.configs import GAILConfig
from agents.continuous import action_to_unit, box_spaces, game_name, make_box_vector_env
from agents.demonstrations import Demonstrations
from agents.evaluate import CheckpointSelection
from agents.networks import build_network, mlp_spec
from agents.policy import Policy
from agents.timing import (
    PreviousActionVectorEnv,
    previous_actions,
    with_previous_actions,
)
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
from agents.trpo import TRPO, GaussianPolicy, Rollout, RolloutCollector, iteration_row

MIN_BC_STD = 0.05
"""Floor of the policy's σ after a behaviour-cloning warm start (a deterministic demonstrator's
residuals can be near zero, and TRPO still needs to explore)."""
MIN_FEATURE_STD = 1e-2
"""Floor of the per-feature standard deviation the discriminator standardises with."""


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

    obs_mean: torch.Tensor
    obs_std: torch.Tensor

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
            weighted = [
                weight
                * (policy.mean(pairs.obs.to(device)) - pairs.actions.to(device)).square().mean(0)
                for weight, pairs in sources
            ]
            squared = torch.stack(weighted).sum(0) / sum(weight for weight, _ in sources)
            policy.log_std.copy_(squared.sqrt().clamp(min=MIN_BC_STD).log())
    return loss.item()


def demonstration_pairs(
    demos: Demonstrations, action_space: gym.spaces.Box, timing: str = "markov"
) -> PairBatch:
    """A demonstrator's pairs as the discriminator reads them: float32 observations (with the
    demonstrator's previous action appended for a `"previous_action"` student, as the student's
    own observations carry its own), actions in the unit box, one absorbing pair per terminated
    episode."""
    transitions = demos.transitions()
    actions = action_to_unit(transitions.actions, action_space)
    observations = transitions.observations.astype(np.float32)
    if timing == "previous_action":
        previous = previous_actions(actions, transitions.episode_index)
        observations = with_previous_actions(observations, previous)
    return pairs_with_absorbing(observations, actions, transitions.terminated)


def rollout_pairs(rollout: Rollout) -> PairBatch:
    """The policy's pairs of a rollout: its transitions (not the reset rows), with the actions
    as executed (the sampled ones clipped to the unit box)."""
    executed = np.clip(rollout.actions, -1.0, 1.0)
    valid = rollout.valid
    return pairs_with_absorbing(rollout.obs[valid], executed[valid], rollout.terminated[valid])


def update_discriminator(
    discriminator: Discriminator,
    optimizer: torch.optim.Optimizer,
    policy: PairBatch,
    teacher: PairBatch | None,
    human: PairBatch | None,
    config: GAILConfig,
    generator: torch.Generator,
) -> float:
    """`discriminator_epochs` passes over the policy's pairs in batches, each with as many pairs
    of every weighted demonstrator, descending the negated Eq. (1) (plus the gradient penalty);
    returns the last batch's loss."""
    loss_value = 0.0
    for _ in range(config.discriminator_epochs):
        order = torch.randperm(len(policy), generator=generator)
        for batch in order.split(config.discriminator_batch_size):
            policy_batch = policy.take(batch)
            teacher_batch, human_batch = (
                None if pairs is None else pairs.sample(len(batch), generator)
                for pairs in (teacher, human)
            )
            loss = hybrid_discriminator_loss(
                discriminator, policy_batch, teacher_batch, human_batch, config.alpha
            )
            if config.gradient_penalty > 0:
                loss = loss + config.gradient_penalty * gradient_penalty(
                    discriminator, policy_batch, teacher_batch, human_batch, config.alpha, generator
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            loss_value = loss.item()
    return loss_value


def rollout_rewards(
    discriminator: Discriminator, rollout: Rollout, config: GAILConfig
) -> tuple[np.ndarray, float]:
    """The learned reward of every row of a rollout, shaped (steps, num_envs), and the value of
    the absorbing state a termination leads to."""
    obs_dim, act_dim = rollout.obs.shape[-1], rollout.actions.shape[-1]
    rows = rollout.obs.shape[0] * rollout.obs.shape[1]
    pairs = PairBatch(
        obs=torch.as_tensor(rollout.obs.reshape(-1, obs_dim)),
        actions=torch.as_tensor(np.clip(rollout.actions, -1.0, 1.0).reshape(-1, act_dim)),
        absorbing=torch.zeros(rows),
    )
    rewards = learned_rewards(discriminator, pairs, config.reward_clip)
    terminal_value = absorbing_value(discriminator, config.trpo.gamma, config.reward_clip)
    return rewards.reshape(rollout.env_rewards.shape).numpy(), terminal_value


def train(
    config: GAILConfig,
    demos: Demonstrations | None,
    *,
    teacher_demos: Demonstrations | None = None,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    checkpoint: Checkpoint | None = None,
    evaluate: Callable[[Policy], float] | None = None,
) -> TrainResult:
    """Train a (hybrid) GAIL student: its mean-action policy, metrics and learning curve.

    `demos` are the human expert's (None only for α = 1), `teacher_demos` the RL teacher's (None
    only for α = 0); the policy lists the episodes of each one Eq. (1) weighs. `progress` gets
    each TRPO iteration's stats as a learning-curve point; `should_stop` is asked after each,
    and `checkpoint` saves the whole state then when due and on a stop (a run resumes from it).
    `evaluate(policy)` scores the current policy every `config.eval_every` env steps (and once
    at the end); the best-scoring one is returned (a stopped run returns the best so far, else
    its current policy).
    """
    alpha, trpo_config = config.alpha, config.trpo
    used = weighted_sources(teacher_demos, demos, alpha)
    saved = load_checkpoint(checkpoint, config)
    torch.manual_seed(trpo_config.seed)
    generator = torch.Generator().manual_seed(trpo_config.seed)
    envs = make_box_vector_env(trpo_config.env_id, trpo_config.num_envs, trpo_config.env_kwargs)
    obs_space, act_space = box_spaces(envs)
    for _, source in used:
        shapes = (source[0].observations.shape[1:], source[0].actions.shape[1:])
        if source.game != game_name(trpo_config.env_id) or shapes != (
            obs_space.shape,
            act_space.shape,
        ):
            envs.close()
            raise ValueError(
                f"demonstrations of {source.game} with observations and actions of shapes "
                f"{shapes[0]} / {shapes[1]} do not fit {trpo_config.env_id}'s spaces "
                f"{obs_space.shape} / {act_space.shape}"
            )
    if config.timing == "previous_action":
        # Every input the student learns from carries its previous action (`agents.timing`).
        envs = PreviousActionVectorEnv(envs)
    learner_space, _ = box_spaces(envs)
    # Each weighted demonstrator's pairs; None for one that Eq. (1) does not weigh.
    teacher_pairs, human_pairs = (
        demonstration_pairs(source, act_space, config.timing)
        if weight > 0 and source is not None
        else None
        for weight, source in ((alpha, teacher_demos), (1.0 - alpha, demos))
    )
    all_obs = np.concatenate(
        [
            pairs.obs[pairs.absorbing == 0].numpy()
            for pairs in (teacher_pairs, human_pairs)
            if pairs is not None
        ]
    )
    discriminator = Discriminator(
        learner_space.shape[0],
        act_space.shape[0],
        config.discriminator_hidden_sizes,
        obs_mean=all_obs.mean(axis=0),
        # A feature the demonstrators barely vary must not become a giveaway of the student.
        obs_std=np.maximum(all_obs.std(axis=0), MIN_FEATURE_STD),
    )
    optimizer = torch.optim.Adam(discriminator.parameters(), lr=config.discriminator_lr)
    learner = TRPO(trpo_config, learner_space, act_space)
    bc_loss = 0.0
    if saved is None:
        bc_loss = behaviour_cloning_warm_start(
            learner.policy, teacher_pairs, human_pairs, config, generator
        )
    collector = RolloutCollector(
        envs, learner.policy, learner.device, trpo_config.seed, stagger=trpo_config.stagger_episodes
    )
    rollout_steps = trpo_config.steps_per_iteration // trpo_config.num_envs
    # The averaged student (policy_averaging): a copy of the mean network that follows the
    # iterates; training never reads it.
    averaged_mean = copy.deepcopy(learner.policy.mean) if config.policy_averaging else None
    demo_episode_ids = tuple(
        episode_id
        for weight, source in ((1.0 - alpha, demos), (alpha, teacher_demos))
        if weight > 0 and source is not None
        for episode_id in source.episode_ids
    )

    def as_policy() -> Policy:
        return learner.as_policy(
            trpo_config.env_id,
            obs_space,
            act_space,
            algorithm="gail" if alpha in (0.0, 1.0) else "hybrid_gail",
            hyperparameters=config_dict(config),
            alpha=alpha,
            demo_episode_ids=demo_episode_ids,
            mean=averaged_mean,
            timing={"design": config.timing} if config.timing != "markov" else None,
        )

    selection = CheckpointSelection(evaluate, config.eval_every)
    episode_returns: list[float] = []
    curve: list[dict[str, float]] = []
    env_steps, earlier_s = 0, 0.0
    if saved is None:
        if config.bc_warm_start_steps > 0 and config.eval_every:
            # The warm start is a candidate like any later iterate: the adversarial phase does
            # not always improve on it (on the racer it drifts away from a teacher it cloned).
            selection.evaluate_now(0, as_policy)
    else:
        learner.restore(saved["learner"])
        collector.restore(saved["collector"])
        discriminator.load_state_dict(saved["discriminator"])
        optimizer.load_state_dict(saved["discriminator_optimizer"])
        if averaged_mean is not None:
            averaged_mean.load_state_dict(saved["averaged_mean"])
        selection.restore(saved["selection"])
        episode_returns, curve = saved["episode_returns"], saved["curve"]
        env_steps, earlier_s, bc_loss = saved["env_steps"], saved["elapsed_s"], saved["bc_loss"]
        restore_generators(saved["random"], generator=generator, device=learner.device)
    started = time.perf_counter()

    def wall_s() -> float:
        # Training time only: the evaluations are the caller's episodes.
        return earlier_s + time.perf_counter() - started - selection.seconds

    def state() -> dict[str, Any]:
        return {
            "config": config_dict(config),
            "learner": learner.state(),
            "collector": collector.state(),
            "discriminator": discriminator.state_dict(),
            "discriminator_optimizer": optimizer.state_dict(),
            "averaged_mean": None if averaged_mean is None else averaged_mean.state_dict(),
            "selection": selection.state(),
            "episode_returns": episode_returns,
            "curve": curve,
            "env_steps": env_steps,
            "bc_loss": bc_loss,
            "elapsed_s": earlier_s + time.perf_counter() - started,
            "random": generator_states(generator=generator, device=learner.device),
        }

    stopped = False
    while env_steps < trpo_config.total_steps and not stopped:
        rollout = collector.collect(rollout_steps)
        env_steps += rollout_steps * trpo_config.num_envs
        episode_returns.extend(rollout.episode_returns)
        discriminator_loss = update_discriminator(
            discriminator,
            optimizer,
            rollout_pairs(rollout),
            teacher_pairs,
            human_pairs,
            config,
            generator,
        )
        rewards, terminal_value = rollout_rewards(discriminator, rollout, config)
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
            mean_learned_reward=float(rewards[rollout.valid].mean()),
            terminal_value=terminal_value,
        )
        curve.append(iteration_row(env_steps, stats, rollout))
        if progress is not None:
            speed = env_steps / wall_s()
            total = trpo_config.total_steps
            progress(Progress(env_steps, total, "gail", "env_steps", speed, curve[-1]))
        selection.maybe_evaluate(env_steps, rollout_steps * trpo_config.num_envs, as_policy)
        stopped = env_steps < trpo_config.total_steps and end_of_unit(
            checkpoint, should_stop, state
        )
    if stopped:
        policy = selection.best if selection.best is not None else as_policy()
    else:
        policy = selection.finish(env_steps, as_policy)
    collector.envs.close()
    metrics = training_metrics(
        env_steps,
        wall_s(),
        episode_returns,
        bc_loss=bc_loss,
        evaluations=selection.evaluations,
        best_evaluation=selection.best_evaluation,
    )
    return TrainResult(policy, metrics, curve, stopped)
