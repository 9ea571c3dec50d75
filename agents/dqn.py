"""Deep Q-Network (Mnih et al. 2015), the paper's RL teacher for Apple and Gopher.

CleanRL style: the hyperparameters are one dataclass, `train` reads top to bottom. What differs
from CleanRL's `dqn.py` is throughput: the agent steps a *batched* environment (`num_envs` games
in one NumPy vector env where the game has one, `agents.envs.make_vector_env`),
acts for all of them with one forward pass, stores their transitions with one slice assignment
into a replay buffer preallocated on the training device, and takes `updates_per_step` gradient
steps per vector step. Everything else is the textbook algorithm:

- ε-greedy exploration, ε decaying linearly from `start_epsilon` to `end_epsilon` over the first
  `exploration_fraction` of the env steps (paper: 1.0 → 0.1 on Apple, 1.0 → 0.01 on Gopher);
- a replay buffer of the last `buffer_size` transitions, sampled uniformly;
- the Huber loss between Q(s, a) and r + γ · max_a' Q_target(s', a') (no bootstrap past a
  termination; a truncation, e.g. Apple's 30 s limit, still bootstraps); with `double_q`, the
  Double DQN target of van Hasselt et al. 2016, r + γ · Q_target(s', argmax_a' Q(s', a')), which
  curbs the max operator's overestimation (off by default: the paper's teacher is plain DQN;
  Gopher's recipe, `agents.pipelines.discrete.GOPHER`, turns on this and the next two);
- with `n_step` n > 1, the multi-step target of Sutton 1988 that Rainbow (Hessel et al. 2018)
  found among DQN's most useful extensions: Σ_{k<n} γ^k r_{t+k} + γ^n · max_a' Q_target(s_{t+n},
  a'), the sum cut short where the episode ends (`NStepTransitions`); the buffer stores each
  transition's bootstrap factor (γ^m, 0 after a termination) instead of a termination flag;
- `reward_scale` multiplies the rewards the network learns from (not the returns reported):
  Gopher pays 20 and 100 points, which puts the TD errors far past the Huber loss's quadratic
  zone of ±1; scaling keeps the objective (unlike the Nature DQN's clipping to ±1, which would
  value a filled hole like a bonked gopher) and brings the errors back into it;
- a target network copied from the online one every `target_update_interval` env steps;
- Adam (torch's fused kernel), gradients clipped to `max_grad_norm`.

The network follows the observation space (`agents.networks.spec_for_observations`): an MLP on
Apple's vector and on Gopher's RAM (bytes scaled by 1/255), the Nature CNN on Gopher's stacked
frames (`gopher_config(env_kwargs={"obs_type": "frames"}, buffer_size=100_000)`: the buffer
keeps both s and s' as bytes, 56 KB per transition, so the paper's 1e6 needs 56 GB).

The envs are stepped through `agents.envs.VectorStepper` (NEXT_STEP autoreset): the step after
an episode ends resets that game and its "transition" is not stored.

`train` follows the trainer contract of `agents.training`: progress per logged block, a stop
request between blocks, and with a `Checkpoint` the whole run (networks, optimiser, replay
buffer, random generators, envs) saved so that a resumed run ends with the same weights as one
never interrupted.

Example::

    result = train(apple_config())
    save_policy(result.policy, "apple-dqn.pt")
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from agents.configs import DQNConfig
from agents.demonstrations import Demonstrations
from agents.envs import VectorStepper, make_vector_env
from agents.evaluate import CheckpointSelection
from agents.networks import build_network, resolve_device, spec_for_observations
from agents.policy import Policy, make_policy
from agents.training import (
    Checkpoint,
    Progress,
    ProgressCallback,
    StopCallback,
    TrainResult,
    config_dict,
    generator_states,
    load_checkpoint,
    restore_generators,
    stop_requested,
)


def apple_config(**overrides: Any) -> DQNConfig:
    """The paper's Apple teacher (replay 2e5, ε 1.0 → 0.1) at a CPU-sized step budget."""
    return DQNConfig(**{"env_id": "humanlike/Apple-v0", **overrides})


def gopher_config(**overrides: Any) -> DQNConfig:
    """The paper's Gopher teacher (replay 1e6, ε 1.0 → 0.01) on RAM; the paper's budget is 1e7
    frames = 2.5e6 agent steps at frame skip 4."""
    defaults: dict[str, Any] = {
        "env_id": "humanlike/Gopher-v0",
        "buffer_size": 1_000_000,
        "end_epsilon": 0.01,
        "exploration_fraction": 0.1,
        "learning_rate": 1e-4,
        "gamma": 0.99,
        "hidden_sizes": (256, 256),
    }
    return DQNConfig(**{**defaults, **overrides})


def linear_schedule(start: float, end: float, duration: int, step: int) -> float:
    """`start` at step 0, `end` from step `duration` on, linear in between."""
    return end + (start - end) * max(0.0, 1.0 - step / duration)


class ReplayBuffer:
    """The last `capacity` transitions, in tensors preallocated on `device` (observations kept in
    the env's dtype, so Atari bytes stay bytes)."""

    def __init__(self, capacity: int, observation_space: spaces.Box, device: torch.device) -> None:
        dtype = torch.from_numpy(np.zeros(0, dtype=observation_space.dtype)).dtype
        shape = (capacity, *observation_space.shape)
        self.observations = torch.zeros(shape, dtype=dtype, device=device)
        self.next_observations = torch.zeros(shape, dtype=dtype, device=device)
        self.actions = torch.zeros(capacity, dtype=torch.int64, device=device)
        self.rewards = torch.zeros(capacity, dtype=torch.float32, device=device)
        self.discounts = torch.zeros(capacity, dtype=torch.float32, device=device)
        self.capacity = capacity
        self.device = device
        self.position = 0
        self.size = 0

    def add(
        self,
        observations: np.ndarray,
        next_observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        discounts: np.ndarray,
    ) -> None:
        """Store transitions; `discounts` are their bootstrap factors (γ^m, 0 if terminated)."""
        count = len(actions)
        slots = (self.position + torch.arange(count, device=self.device)) % self.capacity
        self.observations[slots] = torch.as_tensor(observations, device=self.device)
        self.next_observations[slots] = torch.as_tensor(next_observations, device=self.device)
        self.actions[slots] = torch.as_tensor(actions, device=self.device)
        self.rewards[slots] = torch.as_tensor(rewards, dtype=torch.float32, device=self.device)
        self.discounts[slots] = torch.as_tensor(discounts, dtype=torch.float32, device=self.device)
        self.position = (self.position + count) % self.capacity
        self.size = min(self.size + count, self.capacity)

    def state_dict(self) -> dict[str, Any]:
        """The stored transitions (the filled slots only) and the write position."""
        filled = slice(0, self.size)
        return {
            "observations": self.observations[filled].clone(),
            "next_observations": self.next_observations[filled].clone(),
            "actions": self.actions[filled].clone(),
            "rewards": self.rewards[filled].clone(),
            "discounts": self.discounts[filled].clone(),
            "position": self.position,
            "size": self.size,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        size = state["size"]
        if size > self.capacity:
            raise ValueError(f"{size} stored transitions do not fit a buffer of {self.capacity}")
        for name in ("observations", "next_observations", "actions", "rewards", "discounts"):
            getattr(self, name)[:size] = state[name].to(self.device)
        self.position, self.size = state["position"], size

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        index = torch.randint(self.size, (batch_size,), generator=generator, device=self.device)
        return (
            self.observations[index],
            self.actions[index],
            self.rewards[index],
            self.next_observations[index],
            self.discounts[index],
        )


class NStepTransitions:
    """Each game's steps as n-step transitions: (s_t, a_t, Σ_{k<m} γ^k r_{t+k}, s_{t+m}, γ^m),
    with m = n, or fewer where the episode ends first; after a termination the bootstrap
    factor is 0, after a truncation it stays γ^m (the game did not end, the clock did).

    A step enters a game's queue; once the queue holds n steps its oldest leaves as a
    transition, and when the episode ends the whole queue leaves. With n = 1 every valid step
    leaves at once, the one-step transitions of plain DQN. Hand-written: gymnasium and
    Stable-Baselines3 2.9 have no n-step buffer for a batched env with NEXT_STEP autoreset."""

    def __init__(self, n: int, gamma: float, num_envs: int) -> None:
        self.n, self.gamma = n, gamma
        self.queues: list[list[tuple[np.ndarray, int, float]]] = [[] for _ in range(num_envs)]

    def add(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        valid: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One batched step in; the transitions it completes out, as (observations, actions,
        returns, next observations, discounts). Games whose step is not `valid` (the reset
        after an episode's end) are skipped."""
        if self.n == 1:
            discounts = np.where(terminated, 0.0, self.gamma)
            return (
                observations[valid],
                actions[valid],
                rewards[valid],
                next_observations[valid],
                discounts[valid],
            )
        out: list[tuple[np.ndarray, int, float, np.ndarray, float]] = []
        for game in np.flatnonzero(valid):
            queue = self.queues[game]
            queue.append((observations[game], int(actions[game]), float(rewards[game])))
            ended = bool(terminated[game] or truncated[game])
            if not ended and len(queue) < self.n:
                continue
            leaving = queue if ended else queue[:1]
            for start in range(len(leaving)):
                steps = queue[start:]
                ret = sum(self.gamma**k * reward for k, (_, _, reward) in enumerate(steps))
                discount = 0.0 if terminated[game] else self.gamma ** len(steps)
                first_obs, first_action, _ = steps[0]
                out.append((first_obs, first_action, ret, next_observations[game], discount))
            del queue[: len(leaving)]
        if not out:
            empty = np.zeros((0, *observations.shape[1:]), dtype=observations.dtype)
            none = np.zeros(0)
            return empty, np.zeros(0, dtype=actions.dtype), none, empty.copy(), none.copy()
        obs, acts, rets, nexts, discounts = zip(*out, strict=True)
        return (
            np.stack(obs),
            np.asarray(acts, dtype=actions.dtype),
            np.asarray(rets),
            np.stack(nexts),
            np.asarray(discounts),
        )

    def state(self) -> list[list[tuple[np.ndarray, int, float]]]:
        return [list(queue) for queue in self.queues]

    def restore(self, queues: list[list[tuple[np.ndarray, int, float]]]) -> None:
        if len(queues) != len(self.queues):
            raise ValueError(f"{len(queues)} saved n-step queues for {len(self.queues)} games")
        self.queues = [list(queue) for queue in queues]


def td_targets(
    target_network: nn.Module,
    rewards: torch.Tensor,
    next_observations: torch.Tensor,
    discounts: torch.Tensor,
    online_network: nn.Module | None = None,
) -> torch.Tensor:
    """r + d · max_a' Q_target(s', a'), d the transition's bootstrap factor (γ^m, 0 after a
    termination); given `online_network`, the Double DQN target
    r + d · Q_target(s', argmax_a' Q_online(s', a'))."""
    with torch.no_grad():
        next_q = target_network(next_observations)
        if online_network is None:
            next_values = next_q.max(dim=1).values
        else:
            chosen = online_network(next_observations).argmax(dim=1, keepdim=True)
            next_values = next_q.gather(1, chosen).squeeze(1)
    return rewards + discounts * next_values


def train(
    config: DQNConfig,
    demos: Demonstrations | None = None,
    *,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
    checkpoint: Checkpoint | None = None,
    evaluate: Callable[[Policy], float] | None = None,
) -> TrainResult:
    """Train a DQN (see `agents.training` for the contract).

    The curve has one point per `log_interval` env steps: env steps, training seconds
    (evaluation time excluded), steps/s, ε, mean loss, mean return of the last 100 training
    episodes, episodes, target syncs. `evaluate(policy)` scores a copy of the greedy policy at
    the first log row at or after every `config.eval_every` env steps and at the end; the result
    is then the best evaluated policy (`agents.evaluate.CheckpointSelection`), else the final
    greedy policy. DQN learns from its own play only: `demos` must be None."""
    if demos is not None:
        raise ValueError("DQN learns from its own play; it takes no demonstrations")
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    generator = torch.Generator(device=device).manual_seed(config.seed)

    saved = load_checkpoint(checkpoint, config)
    if saved is not None:
        stepper = VectorStepper.restore(saved["stepper"])
    else:
        stepper = VectorStepper(make_vector_env(config.env_id, config.num_envs, config.env_kwargs))
    envs = stepper.envs
    observation_space, action_space = envs.single_observation_space, envs.single_action_space
    if not isinstance(action_space, spaces.Discrete):
        envs.close()
        raise ValueError(f"DQN needs a Discrete action space, {config.env_id} has {action_space}")
    if not isinstance(observation_space, spaces.Box):
        envs.close()
        raise ValueError(f"DQN needs Box observations, {config.env_id} has {observation_space}")
    num_actions = int(action_space.n)

    network_spec = spec_for_observations(observation_space, num_actions, config.hidden_sizes)
    q_network = build_network(network_spec).to(device)
    target_network = build_network(network_spec).to(device)
    target_network.load_state_dict(q_network.state_dict())
    # The fused kernel is torch's fastest Adam on both CPU and CUDA; same update rule.
    optimizer = torch.optim.Adam(q_network.parameters(), lr=config.learning_rate, fused=True)
    buffer = ReplayBuffer(config.buffer_size, observation_space, device)
    n_step = NStepTransitions(config.n_step, config.gamma, config.num_envs)

    def greedy_policy(network: nn.Module) -> Policy:
        return make_policy(
            network,
            game=config.game,
            env_id=config.env_id,
            observation_space=observation_space,
            action_space=action_space,
            algorithm="dqn",
            outputs="q_values",
            network_spec=network_spec,
            hyperparameters=dataclasses.asdict(config),
            device=str(device),
            # The rate of the env it trained on (Gopher's agent env: 4 unless its kwargs say).
            frame_skip=config.env_kwargs.get("frame_skip"),
        )

    def snapshot() -> Policy:
        return greedy_policy(copy.deepcopy(q_network))

    selection = CheckpointSelection(evaluate, config.eval_every)
    episode_returns = np.zeros(config.num_envs)
    finished_returns: deque[float] = deque(maxlen=100)
    losses: list[torch.Tensor] = []
    history: list[dict[str, float]] = []
    env_steps = episodes = target_syncs = 0
    next_target_sync = config.learning_starts + config.target_update_interval
    next_log = config.log_interval
    decay_steps = max(1, int(config.exploration_fraction * config.total_steps))
    training_seconds = 0.0
    if saved is None:
        observations = stepper.reset(seed=config.seed)
    else:
        q_network.load_state_dict(saved["q_network"])
        target_network.load_state_dict(saved["target_network"])
        optimizer.load_state_dict(saved["optimizer"])
        buffer.load_state_dict(saved["buffer"])
        n_step.restore(saved["n_step"])
        restore_generators(saved["generators"], rng, generator)
        observations = saved["observations"]
        episode_returns = saved["episode_returns"]
        finished_returns.extend(saved["finished_returns"])
        losses = list(saved["losses"])
        history = saved["history"]
        env_steps, episodes, target_syncs = saved["counters"]
        next_target_sync, next_log = saved["next_target_sync"], saved["next_log"]
        training_seconds = saved["training_seconds"]
        selection.restore(saved["selection"])
    logged_steps = env_steps
    started = time.perf_counter()
    stopped = False

    while env_steps < config.total_steps:
        # ε-greedy actions for every game at once; the network runs in eval mode.
        epsilon = linear_schedule(config.start_epsilon, config.end_epsilon, decay_steps, env_steps)
        with torch.no_grad():
            q_values = q_network(torch.as_tensor(observations, device=device))
        actions = q_values.argmax(dim=1).cpu().numpy() + int(action_space.start)
        explore = rng.random(config.num_envs) < epsilon
        actions[explore] = rng.integers(num_actions, size=int(explore.sum())) + action_space.start

        step = stepper.step(actions)
        # A game that ended on the previous step was reset by this one: not a transition.
        stored = step.valid
        new_obs, new_actions, new_returns, new_next_obs, new_discounts = n_step.add(
            observations,
            actions - int(action_space.start),
            step.rewards * config.reward_scale,
            step.obs,
            step.terminated,
            step.truncated,
            stored,
        )
        buffer.add(new_obs, new_next_obs, new_actions, new_returns, new_discounts)
        episode_returns += np.where(stored, step.rewards, 0.0)
        for game in np.flatnonzero(step.terminated | step.truncated):
            finished_returns.append(float(episode_returns[game]))
            episode_returns[game] = 0.0
            episodes += 1
        observations = step.obs
        env_steps += config.num_envs

        if env_steps >= config.learning_starts:
            for _ in range(config.updates_per_step):
                batch_obs, batch_actions, batch_rewards, batch_next_obs, batch_discounts = (
                    buffer.sample(config.batch_size, generator)
                )
                targets = td_targets(
                    target_network,
                    batch_rewards,
                    batch_next_obs,
                    batch_discounts,
                    online_network=q_network if config.double_q else None,
                )
                predicted = q_network(batch_obs).gather(1, batch_actions[:, None]).squeeze(1)
                loss = F.smooth_l1_loss(predicted, targets)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(q_network.parameters(), config.max_grad_norm)
                optimizer.step()
                losses.append(loss.detach())
            if env_steps >= next_target_sync:
                target_network.load_state_dict(q_network.state_dict())
                target_syncs += 1
                next_target_sync += config.target_update_interval

        if env_steps >= next_log or env_steps >= config.total_steps:
            training_seconds += time.perf_counter() - started
            selection.maybe_evaluate(env_steps, env_steps - logged_steps, snapshot)
            logged_steps = env_steps
            row = {
                "env_steps": float(env_steps),
                "seconds": training_seconds,
                "steps_per_second": env_steps / training_seconds,
                "epsilon": epsilon,
                "loss": torch.stack(losses).mean().item() if losses else float("nan"),
                "mean_return": float(np.mean(finished_returns)) if finished_returns else 0.0,
                "episodes": float(episodes),
                "target_syncs": float(target_syncs),
            }
            history.append(row)
            losses.clear()
            next_log += config.log_interval
            if progress is not None:
                progress(
                    Progress(
                        done=env_steps,
                        total=config.total_steps,
                        phase="dqn",
                        steps_per_second=row["steps_per_second"],
                        point=row,
                    )
                )
            unfinished = env_steps < config.total_steps
            stopped = unfinished and stop_requested(should_stop)
            if checkpoint is not None and unfinished and (stopped or checkpoint.due()):
                checkpoint.save(
                    {
                        "q_network": q_network.state_dict(),
                        "target_network": target_network.state_dict(),
                        "optimizer": optimizer.state_dict(),
                        "buffer": buffer.state_dict(),
                        "n_step": n_step.state(),
                        "generators": generator_states(rng, generator),
                        "config": config_dict(config),
                        "stepper": stepper.state(),
                        "observations": observations,
                        "episode_returns": episode_returns,
                        "finished_returns": list(finished_returns),
                        "losses": list(losses),
                        "history": history,
                        "counters": (env_steps, episodes, target_syncs),
                        "next_target_sync": next_target_sync,
                        "next_log": next_log,
                        "training_seconds": training_seconds,
                        "selection": selection.state(),
                    }
                )
            started = time.perf_counter()
            if stopped:
                break

    envs.close()
    policy = selection.finish(env_steps, snapshot) if evaluate else greedy_policy(q_network)
    return TrainResult(
        policy=policy,
        metrics={
            "env_steps": env_steps,
            "wall_s": training_seconds,
            "steps_per_second": env_steps / training_seconds if training_seconds else 0.0,
            "episodes": episodes,
            "target_syncs": target_syncs,
            "evaluations": selection.evaluations,
            "best_evaluation": selection.best_evaluation,
        },
        curve=history,
        stopped=stopped,
    )
