"""Score tables: Max, Min, Average and Std of a game's score, the columns of the paper's Tables 1-2.

- `evaluate_policy` runs a policy (anything with `act(batch_of_observations) -> actions`; a
  `Policy` is seeded with the evaluation seed first) for N whole episodes on the game's batched
  env (paper: 400 Apple episodes) and scores each episode with the game's `score(rewards, infos)`.
- `summarize_demonstrations` does the same for recorded episodes (`agents.demonstrations`: the
  demonstrator's row), from the score each complete episode carries.
- `CheckpointSelection` scores a trainer's policy every so many env steps and keeps the best
  (DDPG and GAIL use it).

All are generic over games: the score function and the info keys it needs come from
`games.GAMES[name]` unless given, so the racer's score works the same way as Apple's. A
`Policy` plays at its own control rate (`agents.control_rate.policy_env`: a Gopher student of
60 Hz demos on the agent env at frame skip 1, its 120 s session then 7,200 steps).

Episodes are spread evenly over the batched env's games (game i gets seed `seed + i`) so that
every env contributes whole episodes and short episodes are not over-counted. Std is the
population standard deviation (ddof = 0) of the episode scores.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from agents.control_rate import policy_env
from agents.demonstrations import Demonstrations
from agents.envs import VectorStepper, make_vector_env
from agents.policy import Policy
from games import GAMES

ScoreFunction = Callable[[Sequence[float], Sequence[Mapping[str, Any]]], float]


class Actor(Protocol):
    def act(self, observation: np.ndarray) -> Any: ...


@dataclass(frozen=True)
class ScoreSummary:
    episodes: int
    max: float
    min: float
    average: float
    std: float

    def as_row(self) -> dict[str, float]:
        return asdict(self)


def summarize_scores(scores: Sequence[float]) -> ScoreSummary:
    if len(scores) == 0:
        raise ValueError("no episodes to summarize")
    values = np.asarray(scores, dtype=np.float64)
    return ScoreSummary(
        episodes=len(values),
        max=float(values.max()),
        min=float(values.min()),
        average=float(values.mean()),
        std=float(values.std()),
    )


def summarize_demonstrations(demos: Demonstrations) -> ScoreSummary:
    """The score table row of recorded episodes: those that ran to their end, each scored by the
    game's `score` when it was recorded."""
    return summarize_scores(demos.scores())


def _info_of_game(infos: Mapping[str, Any], game: int, keys: Sequence[str]) -> dict[str, Any]:
    return {key: infos[key][game] for key in keys if key in infos and infos[f"_{key}"][game]}


def run_episodes(
    actor: Actor,
    env_id: str,
    num_episodes: int,
    score: ScoreFunction,
    info_keys: Sequence[str] = (),
    num_envs: int = 50,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
) -> list[float]:
    """The scores of `num_episodes` whole episodes of `actor` on the batched env `env_id`."""
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}")
    num_envs = min(num_envs, num_episodes)
    if isinstance(actor, Policy):
        # At the policy's own rate (`agents.control_rate`), whatever env settings were asked.
        env_id, env_kwargs = policy_env(actor, env_id, env_kwargs)
    envs = make_vector_env(env_id, num_envs, env_kwargs)
    if isinstance(actor, Policy):
        actor.seed(seed)
        actor.reset()
    quota = np.full(num_envs, num_episodes // num_envs)
    quota[: num_episodes % num_envs] += 1
    rewards: list[list[float]] = [[] for _ in range(num_envs)]
    infos: list[list[dict[str, Any]]] = [[] for _ in range(num_envs)]
    scores: list[float] = []
    stepper = VectorStepper(envs, reward_dtype=None)
    observations = stepper.reset(seed=seed)
    while (quota > 0).any():
        step = stepper.step(np.asarray(actor.act(observations)))
        observations = step.obs
        if isinstance(actor, Policy):
            actor.start_episodes(~step.valid)
        recording = step.valid & (quota > 0)
        for game in np.flatnonzero(recording):
            rewards[game].append(float(step.rewards[game]))
            infos[game].append(_info_of_game(step.infos, int(game), info_keys))
        for game in np.flatnonzero((step.terminated | step.truncated) & recording):
            scores.append(float(score(rewards[game], infos[game])))
            rewards[game], infos[game] = [], []
            quota[game] -= 1
    envs.close()
    return scores


def evaluate_policy(
    actor: Actor,
    game: str,
    num_episodes: int = 400,
    *,
    env_id: str | None = None,
    num_envs: int = 50,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    score: ScoreFunction | None = None,
    info_keys: Sequence[str] | None = None,
) -> ScoreSummary:
    """Max, Min, Average and Std of the game's score over `num_episodes` whole episodes.

    `game` names an entry of `games.GAMES`, whose env id, score and info keys are used unless
    given (an env outside the registry, e.g. CartPole in tests, passes all three)."""
    spec = GAMES.get(game)
    if spec is not None:
        env_id, score = env_id or spec.env_id, score or spec.score
        info_keys = spec.info_keys if info_keys is None else info_keys
    if env_id is None or score is None:
        raise ValueError(
            f"unknown game {game!r} (known: {sorted(GAMES)}); pass env_id and score for an "
            "env outside the registry"
        )
    scores = run_episodes(
        actor,
        env_id=env_id,
        num_episodes=num_episodes,
        score=score,
        info_keys=info_keys or (),
        num_envs=num_envs,
        seed=seed,
        env_kwargs=env_kwargs,
    )
    return summarize_scores(scores)


class CheckpointSelection:
    """Score a trainer's current policy every `every` env steps and keep the best one.

    Adversarial and actor-critic training (DDPG, GAIL) does not settle on a point: the score
    swings between nearby updates, so the trainers return the best evaluated policy rather than
    the last. `evaluate` is the caller's score of a policy (e.g. `evaluate_policy(...).average` on
    selection episodes); None turns the selection off. The time spent evaluating is summed in
    `seconds`, so the trainers can leave it out of their speed.

        selection = CheckpointSelection(evaluate, every=25_000)
        for ...:  # training iterations of `steps` env steps each
            selection.maybe_evaluate(env_steps, steps, current_policy)
        policy = selection.finish(env_steps, current_policy)  # the current one without `evaluate`
    """

    def __init__(self, evaluate: Callable[[Policy], float] | None, every: int) -> None:
        self.evaluate = evaluate
        self.every = every
        self.evaluations: list[tuple[int, float]] = []
        self.best: Policy | None = None
        self.seconds = 0.0

    def state(self) -> dict[str, Any]:
        """The evaluations so far, the best policy and the time spent, for a trainer's
        checkpoint (the policy is pickled whole: a checkpoint is trusted, written by this code)."""
        return {"evaluations": list(self.evaluations), "best": self.best, "seconds": self.seconds}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Continue from `state()` of a selection with the same `evaluate` and `every`."""
        self.evaluations = [(int(steps), float(score)) for steps, score in state["evaluations"]]
        self.best = state["best"]
        self.seconds = float(state["seconds"])

    def maybe_evaluate(
        self, env_steps: int, steps: int, current_policy: Callable[[], Policy]
    ) -> None:
        """Evaluate when the last `steps` env steps crossed a multiple of `every`."""
        if self.evaluate is None or not self.every:
            return
        if env_steps // self.every > (env_steps - steps) // self.every:
            self._evaluate(env_steps, current_policy())

    def evaluate_now(self, env_steps: int, current_policy: Callable[[], Policy]) -> None:
        """Evaluate the current policy whatever the step count (e.g. a warm start, at 0)."""
        if self.evaluate is not None:
            self._evaluate(env_steps, current_policy())

    def finish(self, env_steps: int, current_policy: Callable[[], Policy]) -> Policy:
        """Evaluate the final policy (unless just done) and return the best; without
        `evaluate`, the final policy."""
        if self.evaluate is None:
            return current_policy()
        if not self.evaluations or self.evaluations[-1][0] != env_steps:
            self._evaluate(env_steps, current_policy())
        assert self.best is not None
        return self.best

    @property
    def best_evaluation(self) -> tuple[int, float] | None:
        return max(self.evaluations, key=lambda item: item[1]) if self.evaluations else None

    def _evaluate(self, env_steps: int, candidate: Policy) -> None:
        assert self.evaluate is not None
        started = time.perf_counter()
        score = float(self.evaluate(candidate))
        self.seconds += time.perf_counter() - started
        # The policy file then says which iterate it is and what it scored when it was chosen.
        candidate.metadata["checkpoint"] = {"env_steps": env_steps, "selection_score": score}
        if self.best is None or score > max(value for _, value in self.evaluations):
            self.best = candidate
        self.evaluations.append((env_steps, score))
