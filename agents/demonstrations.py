"""Demonstrations: the one shape recorded play takes on its way to every learner.

An `Episode` follows the Minari dataset standard: N steps have N+1 observations (the last is
what the player saw after the final action), N actions, N rewards, and terminations and
truncations kept apart (a crash is not a time limit). The seed, the source (`human`, `bot`,
`policy`) and the game's score stay with the episode; `infos` keeps, per step, only the info
entries the game's `score` needs (`games.GameSpec.info_keys`), and `extras` carries per-step
arrays a recording adds (the play service's input ids, latency stamps and wall times).

`Demonstrations` is a sequence of episodes of one game. Every producer makes it: the database
export (`app.demos.load_demonstrations`), the scripted bots (`record_bot`) and policy rollouts
(`record_policy`, τ_RL with optional action noise). Every consumer reads it: distillation and
behaviour cloning (`transitions()`), GAIL and hybrid GAIL (the same, with the episode ends), and
evaluation (`scores()`).

Actions are stored as the env takes them (a Discrete index, a Box vector in the env's bounds);
a learner that works in another unit (the continuous agents' [-1, 1] box) converts on reading.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np

from agents.continuous import action_to_unit, unit_to_action
from agents.control_rate import policy_env
from agents.policy import Policy
from games import GAMES, GameSpec, gopher, spec_for_env

SOURCES = ("human", "bot", "policy")


@dataclass(frozen=True)
class Episode:
    """One recorded episode."""

    id: str
    game: str
    """A `games.GAMES` name, or the env id of an env outside the registry (tests' Pendulum)."""
    source: str
    """`human`, `bot` or `policy`."""
    observations: np.ndarray
    """(N+1, *observation shape)."""
    actions: np.ndarray
    """(N, *action shape), as the env takes them."""
    rewards: np.ndarray
    """(N,) float64."""
    terminations: np.ndarray
    """(N,) bool."""
    truncations: np.ndarray
    """(N,) bool."""
    seed: int | None = None
    score: float | None = None
    """The game's metric of the episode (None: not known, e.g. cut short before its end)."""
    infos: tuple[Mapping[str, Any], ...] = ()
    """Per step (N entries, or none at all), the info entries the game's score reads."""
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)
    """Per-step arrays of N entries each that a recording adds."""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    """Where the episode came from: status, participant, bot, policy id, ..."""

    def __post_init__(self) -> None:
        steps = len(self.actions)
        if steps < 1:
            raise ValueError(f"episode {self.id}: an episode needs at least one step")
        if self.source not in SOURCES:
            raise ValueError(f"episode {self.id}: source {self.source!r} is not one of {SOURCES}")
        if len(self.observations) != steps + 1:
            raise ValueError(
                f"episode {self.id}: {steps} steps need {steps + 1} observations, "
                f"got {len(self.observations)}"
            )
        for name in ("rewards", "terminations", "truncations"):
            if getattr(self, name).shape != (steps,):
                raise ValueError(
                    f"episode {self.id}: {name} has shape {getattr(self, name).shape}, "
                    f"expected ({steps},)"
                )
        if self.infos and len(self.infos) != steps:
            raise ValueError(f"episode {self.id}: {len(self.infos)} infos for {steps} steps")
        for name, values in self.extras.items():
            if len(values) != steps:
                raise ValueError(f"episode {self.id}: extra {name!r} has {len(values)} entries")

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def complete(self) -> bool:
        """True when the episode ran to its end (terminated or truncated on its last step)."""
        return bool(self.terminations[-1] or self.truncations[-1])


@dataclass(frozen=True)
class Transitions:
    """Every step of some episodes, flat: what a learner samples from."""

    observations: np.ndarray
    """(n, *observation shape): what was seen before each action."""
    actions: np.ndarray
    next_observations: np.ndarray
    terminated: np.ndarray
    """(n,) bool: True on an episode's last step when it ended by termination."""
    episode_index: np.ndarray
    """(n,) int: which episode of the demonstrations each step belongs to."""


@dataclass(frozen=True)
class Demonstrations(Sequence[Episode]):
    """Episodes of one game, in order."""

    episodes: tuple[Episode, ...]

    def __post_init__(self) -> None:
        if not self.episodes:
            raise ValueError("demonstrations hold no episode")
        games = {episode.game for episode in self.episodes}
        if len(games) != 1:
            raise ValueError(f"demonstrations hold one game; these hold {sorted(games)}")
        shapes = {episode.observations.shape[1:] for episode in self.episodes}
        if len(shapes) != 1:
            raise ValueError(f"episodes disagree on the observation shape: {sorted(shapes)}")

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return iter(self.episodes)

    def __getitem__(self, index: int) -> Episode:  # type: ignore[override]
        return self.episodes[index]

    @property
    def game(self) -> str:
        return self.episodes[0].game

    @property
    def episode_ids(self) -> list[str]:
        return [episode.id for episode in self.episodes]

    @property
    def num_steps(self) -> int:
        return sum(len(episode) for episode in self.episodes)

    def transitions(self) -> Transitions:
        """Every step of every episode, flat and in order."""
        return Transitions(
            observations=np.concatenate([episode.observations[:-1] for episode in self]),
            actions=np.concatenate([episode.actions for episode in self]),
            next_observations=np.concatenate([episode.observations[1:] for episode in self]),
            terminated=np.concatenate([episode.terminations for episode in self]),
            episode_index=np.concatenate(
                [np.full(len(episode), index) for index, episode in enumerate(self)]
            ),
        )

    def complete_episodes(self) -> list[Episode]:
        """The episodes that ran to their end (the ones a score table may count)."""
        return [episode for episode in self if episode.complete]

    def scores(self) -> list[float]:
        """The score of each complete episode (an error when one is unknown)."""
        scores = []
        for episode in self.complete_episodes():
            if episode.score is None:
                raise ValueError(f"episode {episode.id} has no score")
            scores.append(episode.score)
        return scores


def concatenate(parts: Sequence[Demonstrations]) -> Demonstrations:
    """One set of demonstrations from several of the same game."""
    return Demonstrations(tuple(episode for part in parts for episode in part))


def gopher_agent_steps(episode: Episode, frame_skip: int = gopher.AGENT_FRAME_SKIP) -> Episode:
    """A Gopher episode recorded on the play env (60 frames/s: people, bots through the play
    session) blocked into agent steps (`games.gopher.demo_to_agent_steps`, frame skip 4 unless
    told) as its policies play: what students of agent steps learn from and what the judge
    compares with such policies' rollouts. The per-frame infos and extras do not survive the
    blocking; the episode's score does, and its metadata says `frame_skip` (and no longer the
    play env's `fps`)."""
    steps = gopher.demo_to_agent_steps(
        episode.observations,
        np.asarray(episode.actions).astype(np.int64).reshape(-1),
        episode.rewards,
        episode.terminations,
        episode.truncations,
        frame_skip=frame_skip,
    )
    metadata = {key: value for key, value in episode.metadata.items() if key != "fps"}
    return replace(
        episode,
        observations=steps.observations,
        actions=steps.actions,
        rewards=steps.rewards,
        terminations=steps.terminations,
        truncations=steps.truncations,
        infos=(),
        extras={},
        metadata={**metadata, "frame_skip": frame_skip},
    )


def episode_score(
    game: GameSpec | None, rewards: Sequence[float], infos: Sequence[Mapping[str, Any]]
) -> float:
    """The game's metric of one episode; the return for envs that are not one of the games."""
    return float(game.score(rewards, infos)) if game is not None else float(np.sum(rewards))


ChooseAction = Callable[[Any, Mapping[str, Any]], Any]
"""Given the observation and the info the env returned, the action to take."""


def record(
    env: gym.Env,
    game: str,
    source: str,
    choose: Callable[[int], ChooseAction],
    *,
    num_episodes: int | None = None,
    num_steps: int | None = None,
    seed: int = 0,
    seed_every_episode: bool = False,
    id_prefix: str,
    metadata: Mapping[str, Any] | None = None,
) -> Demonstrations:
    """Play `env` with the actor `choose(episode)` returns for each episode, for
    `num_episodes` whole episodes or `num_steps` steps (the last episode may be cut short).

    The env is reset with `seed` once, then continues its own random stream (the way a vector
    env's games do), or with `seed_every_episode` episode k is reset with `seed + k` (so that
    any one episode can be replayed alone); episode k's actor is told k so that it can reseed
    itself."""
    if (num_steps is None) == (num_episodes is None):
        raise ValueError("give exactly one of num_steps and num_episodes")
    if (num_steps or num_episodes or 0) <= 0:
        raise ValueError("num_steps / num_episodes must be positive")
    spec = GAMES.get(game)
    info_keys = spec.info_keys if spec is not None else ()
    episodes: list[Episode] = []
    steps_taken = 0

    def budget_left() -> bool:
        if num_steps is not None:
            return steps_taken < num_steps
        return len(episodes) < (num_episodes or 0)

    while budget_left():
        index = len(episodes)
        act = choose(index)
        episode_seed = seed + index if seed_every_episode else (seed if index == 0 else None)
        observation, info = env.reset(seed=episode_seed)
        observations, actions, rewards = [observation], [], []
        terminations: list[bool] = []
        truncations: list[bool] = []
        infos: list[dict[str, Any]] = []
        done = False
        while not done and (num_steps is None or steps_taken < num_steps):
            action = act(observation, info)
            observation, reward, terminated, truncated, info = env.step(action)
            observations.append(observation)
            actions.append(action)
            rewards.append(float(reward))
            terminations.append(bool(terminated))
            truncations.append(bool(truncated))
            infos.append({key: info[key] for key in info_keys if key in info})
            done = terminated or truncated
            steps_taken += 1
        episodes.append(
            Episode(
                id=f"{id_prefix}-episode{index}",
                game=game,
                source=source,
                observations=np.stack(observations),
                actions=np.asarray(actions),
                rewards=np.asarray(rewards, dtype=np.float64),
                terminations=np.asarray(terminations, dtype=bool),
                truncations=np.asarray(truncations, dtype=bool),
                seed=episode_seed,
                score=episode_score(spec, rewards, infos) if done else None,
                infos=tuple(infos),
                metadata=dict(metadata or {}),
            )
        )
    return Demonstrations(tuple(episodes))


def record_bot(
    game: GameSpec,
    bot_name: str,
    *,
    num_episodes: int | None = None,
    num_steps: int | None = None,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    make_env: Callable[[], gym.Env] | None = None,
) -> Demonstrations:
    """The game's scripted bot playing as a person does: it sees what the env returns and
    answers with the keys it holds, and the game's key map turns them into the action. It plays
    `gym.make(game.env_id, **env_kwargs)`, or the env `make_env()` returns (e.g.
    `game.make_play_env`, the env people play). Bot episode k is seeded `seed + k`."""
    if bot_name not in game.bots:
        raise ValueError(f"{game.name} has no bot {bot_name!r}; it has {sorted(game.bots)}")
    if make_env is not None and env_kwargs:
        raise ValueError("give env_kwargs or make_env, not both")
    env = make_env() if make_env is not None else gym.make(game.env_id, **dict(env_kwargs or {}))
    bot, key_map = game.bots[bot_name](), game.make_key_map()

    def choose(episode: int) -> ChooseAction:
        bot.reset(seed=seed + episode)
        key_map.reset()
        return lambda observation, info: key_map(bot.held_keys(observation, info))

    try:
        return record(
            env,
            game.name,
            "bot",
            choose,
            num_episodes=num_episodes,
            num_steps=num_steps,
            seed=seed,
            id_prefix=f"{game.name}-{bot_name}-seed{seed}",
            metadata={"bot": bot_name},
        )
    finally:
        env.close()


def record_policy(
    policy: Policy,
    env_id: str,
    num_episodes: int,
    *,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    action_noise: float = 0.0,
    policy_id: int | str | None = None,
) -> Demonstrations:
    """τ_RL: roll out a (teacher) policy for `num_episodes` episodes, episode k reset with seed
    `seed + k`.

    `action_noise` σ > 0 adds N(0, σ²) to every Box action in the unit box [-1, 1] (clipped to
    it) before it is executed, and the executed action is what is recorded: the teacher becomes
    a stochastic demonstrator. A deterministic teacher's pairs lie on the curve a = μ(s), which
    a discriminator tells from any Gaussian student by the student's spread alone; and its
    trajectories never leave the line it races, so a student imitating it has never seen the
    way back from its own errors (the noise injection of DART, Laskey et al. 2017)."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be at least 1, got {num_episodes}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    # At the policy's own rate (`agents.control_rate`): a Gopher student of 60 Hz demos decides
    # every frame, one of agent steps every 4.
    env_id, kwargs = policy_env(policy, env_id, env_kwargs)
    env = gym.make(env_id, **kwargs)
    policy.check_env(env)
    if action_noise > 0 and not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise ValueError(f"action_noise needs Box actions; {env_id} has {env.action_space}")
    noise = np.random.default_rng(seed)
    space = env.action_space

    def act(observation: Any, info: Mapping[str, Any]) -> Any:
        action = policy.act(observation)
        if action_noise > 0 and isinstance(space, gym.spaces.Box):
            unit = action_to_unit(np.asarray(action), space)
            action = unit_to_action(unit + noise.normal(0.0, action_noise, unit.shape), space)
        return action

    def start_episode(episode: int) -> ChooseAction:
        policy.reset()  # a timed student starts each episode with nothing held
        return act

    spec = spec_for_env(env_id)
    game = spec.name if spec is not None else env_id
    algorithm = policy.metadata["algorithm"]
    try:
        return record(
            env,
            game,
            "policy",
            start_episode,
            num_episodes=num_episodes,
            seed=seed,
            seed_every_episode=True,
            id_prefix=f"{game}-{algorithm}-seed{seed}",
            metadata={
                "policy": policy_id,
                "algorithm": algorithm,
                "action_noise": action_noise,
                "frame_skip": kwargs.get("frame_skip", 1),
            },
        )
    finally:
        env.close()
