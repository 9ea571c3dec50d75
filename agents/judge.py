"""A machine judge: a classifier that tells human play from machine play, as the panel does.

The panel sees clips of `WINDOW_S` seconds (15 s of Apple and Gopher, 30 s of the racer) and says
whether each looks human. The machine judge sees the same windows, not as pixels but as what was
played: each window of an episode (consecutive, non-overlapping, `window_s` long at the
episode's control rate; a trailing shorter part is dropped) becomes a feature vector
(`window_features`): the mean and standard deviation of every behaviour statistic of
`agents.behaviour` computed on the window alone, and the action mix (the share of each action
for a discrete game; for the racer the mean, standard deviation and mean absolute change of
steering and pedal). A class-balanced logistic regression with L2 penalty on standardised
features (`LogisticJudge`; a missing statistic, e.g. no apple collected in a window, is imputed
with the training mean) tells human (1) from machine (0).

Scoring (`judge_sources`), leave-one-source-out and split by episode:

- the human episodes are dealt into `folds` folds by a seeded permutation;
- to score source S with fold f held out, the judge is trained on the human windows of the
  other folds against the windows of every source *other than S*; it then scores every window of
  S and the human windows of fold f. So no scored window's episode was ever trained on, and S is
  judged by a judge that has never seen S, as the panel has never seen the source before;
- a source window's probability is the mean of its folds' probabilities, and it is judged human
  when that is at least 0.5.

Per source it reports the rate of windows judged human with a percentile bootstrap interval
over the source's episodes (seeded), the same for the held-out human windows under the same
judges (what a source indistinguishable from people would get), and the pairwise rate: the
chance that a random source window looks more human than a random held-out human window (0.5
when the judge cannot tell them apart, 0 when it always can), and the held-out balanced accuracy
(the mean of the source's windows' share judged machine and the held-out human windows' share
judged human; 0.5 at chance) with an interval resampling the episodes of both sides.
`JudgeReport.records` lists, per trained judge, the episodes it trained on and the ones it
scored.

Synthetic machines (`synthetic=True`, the default). A judge learns machine play only from the
machines in its pool; a pool of skilled bots teaches it nothing about timing, and a student that
jitters is then judged human. So every judge also learns from machines made of the human
episodes themselves (`synthetic_machines`), each keeping the people's observations and action
mix and destroying one thing about *when* they acted:

- `SYNTHETIC_RESAMPLED`, timing removed: each step's action is drawn from the actions people
  took in the most similar states (one of the `NEIGHBOURS` nearest human steps, by the
  standardised observations reduced to their first principal components): a Markov player of
  the people's state-conditional actions, which is what a Markov student learns to be;
- `SYNTHETIC_SHUFFLED`, holds kept but placed at random: the episode's holds (runs of one action;
  the racer's half-second pieces) in a random order: the hold lengths are the people's, their
  timing against the game is not;
- `SYNTHETIC_NO_DELAY`, reactions removed: the episode's actions moved earlier by the people's
  median reaction (the game's `reaction_s`), so each change comes as the game changes, not a
  reaction time later.

They are built per fold from the human episodes the judge trains on, never from the held-out
ones it scores; each is also reported as a source ("synthetic: …"), scored on the synthetic
versions of the held-out human episodes: a judge that rates them human cannot see time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from agents.behaviour import (
    behaviour,
    episode_statistics,
    hold_bounds,
    statistics_of,
    steps_per_second,
)
from agents.demonstrations import Demonstrations, Episode, gopher_agent_steps
from games import gopher

WINDOW_S = {"apple": 15.0, "gopher": 15.0, "racer": 30.0}
"""The study's clip length per game, in seconds."""
DISCRETE_ACTIONS = {"apple": 9, "gopher": 8}
HUMAN = "human"
"""The label of the human windows; no source may be called so."""

SYNTHETIC_RESAMPLED = "synthetic: resampled actions"
SYNTHETIC_SHUFFLED = "synthetic: shuffled holds"
SYNTHETIC_NO_DELAY = "synthetic: no reaction delay"
SYNTHETIC = (SYNTHETIC_RESAMPLED, SYNTHETIC_SHUFFLED, SYNTHETIC_NO_DELAY)
NEIGHBOURS = 8
NEIGHBOUR_COMPONENTS = 8
DEFAULT_REACTION_S = 0.25
"""The reaction removed when the people's episodes show none."""
RACER_PIECE_S = 0.5

EpisodeKey = tuple[str, str]
"""(source name, episode id): what identifies an episode across sources."""


def window_features(episode: Episode, start: int, stop: int) -> np.ndarray:
    """The judge's features of steps [start, stop) of an episode (see the module docstring)."""
    stats = episode_statistics(episode, start=start, stop=stop)
    features: list[float] = []
    for statistic in statistics_of(episode.game):
        values = stats[statistic.name]
        features += [float(values.mean()), float(values.std())] if len(values) else [np.nan] * 2
    actions = np.asarray(episode.actions[start:stop])
    if episode.game in DISCRETE_ACTIONS:
        counts = np.bincount(
            actions.astype(np.int64).reshape(-1), minlength=DISCRETE_ACTIONS[episode.game]
        )
        features += (counts / counts.sum()).tolist()
    else:
        values = actions.reshape(len(actions), -1).astype(np.float64)
        changes = np.abs(np.diff(values, axis=0)) if len(values) > 1 else np.zeros_like(values)
        features += values.mean(axis=0).tolist() + values.std(axis=0).tolist()
        features += changes.mean(axis=0).tolist()
    return np.asarray(features, dtype=np.float64)


@dataclass(frozen=True)
class Windows:
    """Every window of some episodes: features and where each came from."""

    features: np.ndarray
    """(n, features)."""
    episodes: tuple[EpisodeKey, ...]
    """(n,): the episode of each window."""
    starts: np.ndarray

    def __len__(self) -> int:
        return len(self.episodes)

    def of(self, keys: set[EpisodeKey] | frozenset[EpisodeKey]) -> np.ndarray:
        """The mask of the windows of these episodes."""
        return np.array([key in keys for key in self.episodes], dtype=bool)


def at_agent_rate(
    demos: Demonstrations, frame_skip: int = gopher.AGENT_FRAME_SKIP
) -> Demonstrations:
    """Gopher's episodes recorded on the play env (60 steps/s: people, bots and policies through
    the play session) blocked into steps of `frame_skip` frames
    (`games.gopher.demo_to_agent_steps`; the agent env's 4, 15 steps/s, unless told) as the
    policies judged beside them act, so that every source's windows hold the same kind of step;
    at frame skip 1 nothing is blocked. An episode already at that rate, and every other game's,
    is returned as it is."""
    if demos.game != "gopher" or frame_skip == 1:
        return demos
    return Demonstrations(
        tuple(
            gopher_agent_steps(episode, frame_skip)
            if steps_per_second(episode) == gopher.FPS
            else episode
            for episode in demos
        )
    )


def window_steps(episode: Episode, window_s: float) -> int:
    return max(1, round(window_s * steps_per_second(episode)))


def make_windows(demos: Demonstrations, source: str, window_s: float | None = None) -> Windows:
    """The windows of every episode of `demos`, tagged with the source name."""
    seconds = WINDOW_S[demos.game] if window_s is None else window_s
    rows, keys, starts = [], [], []
    for episode in demos:
        length = window_steps(episode, seconds)
        for start in range(0, len(episode) - length + 1, length):
            rows.append(window_features(episode, start, start + length))
            keys.append((source, episode.id))
            starts.append(start)
    if not rows:
        raise ValueError(f"{source}: no episode is as long as one {seconds:g} s window")
    return Windows(np.stack(rows), tuple(keys), np.asarray(starts))


def _holds(actions: np.ndarray, continuous: bool, piece: int) -> list[tuple[int, int]]:
    """[start, end) of each hold: a run of one action, or a racer's fixed-length piece."""
    if continuous:
        return [
            (start, min(start + piece, len(actions))) for start in range(0, len(actions), piece)
        ]
    return hold_bounds(actions)


def synthetic_machines(people: Demonstrations, seed: int = 0) -> dict[str, Demonstrations]:
    """The three synthetic machines of the module docstring, made of `people`'s episodes."""
    rng = np.random.default_rng(seed)
    continuous = people.game not in DISCRETE_ACTIONS
    frames = people.transitions()
    observations = frames.observations.reshape(len(frames.observations), -1).astype(np.float64)
    actions = np.asarray(frames.actions)
    scale = observations.std(axis=0)
    standard = (observations - observations.mean(axis=0)) / np.where(scale > 1e-12, scale, 1.0)
    components = min(NEIGHBOUR_COMPONENTS, standard.shape[1])
    _, _, axes = np.linalg.svd(standard[:: max(1, len(standard) // 5000)], full_matrices=False)
    reduced = standard @ axes[:components].T
    neighbours = min(NEIGHBOURS, len(reduced))
    _, nearest = cKDTree(reduced).query(reduced, k=neighbours)
    nearest = nearest.reshape(len(reduced), neighbours)
    picks = nearest[np.arange(len(reduced)), rng.integers(0, neighbours, len(reduced))]
    resampled_actions = actions[picks]
    reactions = behaviour(people)["reaction_s"]
    reaction_s = float(np.median(reactions.values)) if len(reactions.values) else DEFAULT_REACTION_S
    made: dict[str, list[Episode]] = {name: [] for name in SYNTHETIC}
    first = 0
    for episode in people:
        steps = len(episode)
        own = np.asarray(episode.actions)
        made[SYNTHETIC_RESAMPLED].append(
            replace(
                episode,
                id=f"{episode.id}~resampled",
                actions=resampled_actions[first : first + steps],
            )
        )
        first += steps
        rate = steps_per_second(episode)
        flat = own.reshape(steps, -1)
        holds = _holds(flat, continuous, max(1, round(RACER_PIECE_S * rate)))
        order = rng.permutation(len(holds))
        shuffled = np.concatenate([own[holds[i][0] : holds[i][1]] for i in order])
        made[SYNTHETIC_SHUFFLED].append(
            replace(episode, id=f"{episode.id}~shuffled", actions=shuffled)
        )
        delay = min(steps - 1, round(reaction_s * rate))
        early = np.concatenate([own[delay:], np.repeat(own[-1:], delay, axis=0)])
        made[SYNTHETIC_NO_DELAY].append(replace(episode, id=f"{episode.id}~early", actions=early))
    return {name: Demonstrations(tuple(episodes)) for name, episodes in made.items()}


class LogisticJudge:
    """Class-balanced L2 logistic regression on standardised features (L-BFGS)."""

    def __init__(self, l2: float = 1.0) -> None:
        self.l2 = l2
        self.mean = np.zeros(0)
        self.scale = np.ones(0)
        self.weights = np.zeros(0)
        self.bias = 0.0

    def _standardise(self, features: np.ndarray) -> np.ndarray:
        filled = np.where(np.isnan(features), self.mean, features)
        return (filled - self.mean) / self.scale

    def fit(self, features: np.ndarray, labels: np.ndarray) -> LogisticJudge:
        labels = np.asarray(labels, dtype=np.float64)
        if not (labels == 1).any() or not (labels == 0).any():
            raise ValueError("the judge needs windows of both classes to train on")
        with np.errstate(invalid="ignore"):
            mean = np.nanmean(np.where(np.isnan(features), np.nan, features), axis=0)
        self.mean = np.nan_to_num(mean, nan=0.0)
        filled = np.where(np.isnan(features), self.mean, features)
        scale = filled.std(axis=0)
        self.scale = np.where(scale > 1e-12, scale, 1.0)
        x = self._standardise(features)
        positives = labels.mean()
        weight = np.where(labels == 1, 0.5 / positives, 0.5 / (1 - positives)) / len(labels)

        def loss(parameters: np.ndarray) -> tuple[float, np.ndarray]:
            w, b = parameters[:-1], parameters[-1]
            z = x @ w + b
            p = 1.0 / (1.0 + np.exp(-z))
            value = float(np.sum(weight * (np.logaddexp(0.0, z) - labels * z)))
            value += 0.5 * self.l2 * float(w @ w) / len(labels)
            residual = weight * (p - labels)
            gradient = np.concatenate(
                [x.T @ residual + self.l2 * w / len(labels), [residual.sum()]]
            )
            return value, gradient

        start = np.zeros(x.shape[1] + 1)
        result = minimize(loss, start, jac=True, method="L-BFGS-B")
        self.weights, self.bias = result.x[:-1], float(result.x[-1])
        return self

    def probability(self, features: np.ndarray) -> np.ndarray:
        """P(human) of each window."""
        z = self._standardise(features) @ self.weights + self.bias
        return np.asarray(1.0 / (1.0 + np.exp(-z)))


@dataclass(frozen=True)
class TrainingRecord:
    """One trained judge: which source it scored, and the episodes it trained on and scored."""

    scored_source: str
    fold: int
    trained_on: frozenset[EpisodeKey]
    scored: frozenset[EpisodeKey]


@dataclass(frozen=True)
class SourceJudgement:
    source: str
    rate: float
    """Share of the source's windows judged human."""
    interval: tuple[float, float]
    mean_probability: float
    human_rate: float
    """Share of the held-out human windows judged human by the same judges."""
    human_interval: tuple[float, float]
    pairwise: float
    """P(a source window looks more human than a held-out human window); 0.5 is chance."""
    accuracy: float
    """Held-out balanced accuracy: the mean of the share of the source's windows judged machine
    and the share of the held-out human windows judged human (0.5: the judges cannot tell them
    apart; 1: they always can)."""
    accuracy_interval: tuple[float, float]
    windows: int
    episodes: int
    trained_against: tuple[str, ...]
    """The sources whose windows were the machine class."""


@dataclass(frozen=True)
class JudgeReport:
    judgements: dict[str, SourceJudgement]
    records: tuple[TrainingRecord, ...]
    window_s: float


def _pairwise(source: np.ndarray, human: np.ndarray) -> float:
    if len(source) == 0 or len(human) == 0:
        return float("nan")
    greater = (source[:, None] > human[None, :]).mean()
    ties = (source[:, None] == human[None, :]).mean()
    return float(greater + 0.5 * ties)


def _cluster_bootstrap(
    judged: np.ndarray, groups: np.ndarray, draws: int, rng: np.random.Generator, tail: float
) -> tuple[float, float]:
    names = np.unique(groups)
    by_group = [judged[groups == name] for name in names]
    rates = []
    for _ in range(draws):
        picks = rng.integers(0, len(by_group), len(by_group))
        rates.append(np.concatenate([by_group[i] for i in picks]).mean())
    return float(np.quantile(rates, tail)), float(np.quantile(rates, 1 - tail))


def _accuracy_bootstrap(
    judged: np.ndarray,
    groups: np.ndarray,
    human_judged: np.ndarray,
    human_groups: np.ndarray,
    draws: int,
    rng: np.random.Generator,
    tail: float,
) -> tuple[float, float]:
    """Percentile interval of the balanced accuracy, resampling the source's episodes and the
    human episodes independently, with replacement."""
    sides = []
    for values, names in ((1.0 - judged, groups), (human_judged, human_groups)):
        sides.append([values[names == name] for name in np.unique(names)])
    accuracies = []
    for _ in range(draws):
        shares = [
            np.concatenate([side[i] for i in rng.integers(0, len(side), len(side))]).mean()
            for side in sides
        ]
        accuracies.append((shares[0] + shares[1]) / 2)
    return float(np.quantile(accuracies, tail)), float(np.quantile(accuracies, 1 - tail))


def judge_sources(
    human: Demonstrations,
    sources: Mapping[str, Demonstrations],
    *,
    window_s: float | None = None,
    folds: int = 2,
    l2: float = 1.0,
    bootstrap: int = 200,
    confidence: float = 0.95,
    seed: int = 0,
    synthetic: bool = True,
) -> JudgeReport:
    """P(judged human) of each named source's windows, leave-one-source-out and split by
    episode (see the module docstring). The others are what the judge learns machine play from,
    with the synthetic machines unless `synthetic` is False (then at least two sources are
    needed); `folds` ≥ 2 human episodes."""
    if len(sources) < (1 if synthetic else 2):
        raise ValueError("leave-one-source-out needs at least two sources")
    if HUMAN in sources or any(name in sources for name in SYNTHETIC):
        raise ValueError(f"no source may be called {HUMAN!r} or after a synthetic machine")
    if folds < 2 or len(human) < folds:
        raise ValueError(f"{folds} folds need at least {max(folds, 2)} human episodes")
    for name, demos in sources.items():
        if demos.game != human.game:
            raise ValueError(f"{name} plays {demos.game}, the humans {human.game}")
    seconds = WINDOW_S[human.game] if window_s is None else window_s
    rng = np.random.default_rng(seed)
    fold_of = {
        (HUMAN, human[int(i)].id): number % folds
        for number, i in enumerate(rng.permutation(len(human)))
    }
    if len(fold_of) != len(human):
        raise ValueError("human episode ids are not unique")
    human_windows = make_windows(human, HUMAN, seconds)
    human_fold = np.array([fold_of[key] for key in human_windows.episodes])
    machine = {name: make_windows(demos, name, seconds) for name, demos in sources.items()}
    # Per fold, the synthetic machines made of the training folds' people (what its judges learn
    # from) and of the held-out fold's (what is scored as the synthetic sources).
    trained_synthetic: list[dict[str, Windows]] = []
    scored_synthetic: list[dict[str, Windows]] = []
    for fold in range(folds):
        if not synthetic:
            trained_synthetic.append({})
            scored_synthetic.append({})
            continue
        sides = []
        for held in (False, True):
            people = Demonstrations(
                tuple(e for e in human if (fold_of[(HUMAN, e.id)] == fold) == held)
            )
            sides.append(
                {
                    name: make_windows(demos, name, seconds)
                    for name, demos in synthetic_machines(people, seed=seed + fold).items()
                }
            )
        trained_synthetic.append(sides[0])
        scored_synthetic.append(sides[1])
    tail = (1 - confidence) / 2
    # The accuracy's draws have their own stream, so the rates' intervals are those of the seed.
    accuracy_rng = np.random.default_rng([seed, 1])
    judgements, records = {}, []
    for scored_name in [*machine, *(SYNTHETIC if synthetic else ())]:
        others = [name for name in machine if name != scored_name]
        trained_against = [*others, *(n for n in SYNTHETIC if synthetic and n != scored_name)]
        # A real source's windows are scored by every fold's judge and their probabilities
        # averaged; a synthetic one's are each fold's own (made of that fold's held-out people).
        real = scored_name in machine
        parts: list[Windows] = []
        fold_probabilities: list[np.ndarray] = []
        human_probability = np.full(len(human_windows), np.nan)
        for fold in range(folds):
            negatives_of = [machine[name] for name in others] + [
                windows for name, windows in trained_synthetic[fold].items() if name != scored_name
            ]
            negatives = np.concatenate([windows.features for windows in negatives_of])
            train_human = human_fold != fold
            judge = LogisticJudge(l2).fit(
                np.concatenate([human_windows.features[train_human], negatives]),
                np.concatenate([np.ones(train_human.sum()), np.zeros(len(negatives))]),
            )
            scored = machine[scored_name] if real else scored_synthetic[fold][scored_name]
            if not real or not parts:
                parts.append(scored)
            fold_probabilities.append(judge.probability(scored.features))
            held_out = ~train_human
            human_probability[held_out] = judge.probability(human_windows.features[held_out])
            records.append(
                TrainingRecord(
                    scored_source=scored_name,
                    fold=fold,
                    trained_on=frozenset(
                        {k for k, t in zip(human_windows.episodes, train_human, strict=True) if t}
                        | {key for windows in negatives_of for key in windows.episodes}
                    ),
                    scored=frozenset(
                        set(scored.episodes)
                        | {k for k, h in zip(human_windows.episodes, held_out, strict=True) if h}
                    ),
                )
            )
        source_probability = (
            np.mean(fold_probabilities, axis=0) if real else np.concatenate(fold_probabilities)
        )
        scored_episodes = tuple(key for part in parts for key in part.episodes)
        judged = (source_probability >= 0.5).astype(np.float64)
        human_judged = (human_probability >= 0.5).astype(np.float64)
        source_groups = np.array([key[1] for key in scored_episodes])
        human_groups = np.array([key[1] for key in human_windows.episodes])
        judgements[scored_name] = SourceJudgement(
            source=scored_name,
            rate=float(judged.mean()),
            interval=_cluster_bootstrap(judged, source_groups, bootstrap, rng, tail),
            mean_probability=float(source_probability.mean()),
            human_rate=float(human_judged.mean()),
            human_interval=_cluster_bootstrap(human_judged, human_groups, bootstrap, rng, tail),
            pairwise=_pairwise(source_probability, human_probability),
            accuracy=float(((1.0 - judged).mean() + human_judged.mean()) / 2),
            accuracy_interval=_accuracy_bootstrap(
                judged, source_groups, human_judged, human_groups, bootstrap, accuracy_rng, tail
            ),
            windows=len(source_probability),
            episodes=len(set(scored_episodes)),
            trained_against=tuple(trained_against),
        )
    return JudgeReport(judgements=judgements, records=tuple(records), window_s=seconds)


__all__: Sequence[str] = (
    "WINDOW_S",
    "JudgeReport",
    "LogisticJudge",
    "SourceJudgement",
    "TrainingRecord",
    "Windows",
    "at_agent_rate",
    "judge_sources",
    "make_windows",
    "synthetic_machines",
    "window_features",
)
