"""Behaviour statistics: how a source plays, as distributions, and how far each is from people.

The study asks a panel whether a clip looks human. Before a panel, these statistics say *how* a
source's play differs from the human demonstrations: each is a distribution over the source's
episodes (a histogram and quantiles, `Distribution`), not a mean, and `behaviour_distances`
measures each one's distance from the human distribution (Wasserstein, and Jensen–Shannon on
shared bins) with a bootstrap interval over episodes.

Everything is read from an `Episode`'s observations and actions (N + 1 observations, N actions:
observation t is what the player saw before action t), at the episode's control rate
(`steps_per_second`). The statistics of each game, and how each is computed:

Apple (observation layout in `games.apple`: avatar x, y, apple x, y, apple time left, ...;
action i moves by `(i % 3 - 1, i // 3 - 1)` × 5 px, 4 is still):

- `reaction_s`, one value per apple: an apple *appears* at observation t when its position
  differs from observation t − 1 (and at t = 0); the reaction is the number of steps k ≥ 0 until
  the first action a[t + k] that both differs from the action before it (a[t + k − 1]; any
  action at t = 0) and points toward it (a positive dot product of the move with the
  avatar-to-apple offset), divided by the rate: a player who keeps doing what it did, or stands
  still, for k steps and then turns to the apple reacts in k steps. A player already moving
  toward it has no reaction until it changes its move. An apple that goes before such an action
  is left out (censored).
- `diagonal_share`, per episode: the share of the moving actions (all but 4) that are diagonal.
- `action_changes_per_s`, per episode: steps whose action differs from the previous one, per
  second.
- `path_efficiency`, one value per collected apple: the straight-line distance from where the
  avatar was when the apple appeared to where it was when it collected it, over the length of
  the path it travelled in between (1 = a straight line; the shortest path with these moves is
  diagonal then straight, so even the optimal player is below 1 off the diagonals).
- `idle_share`, per episode: the share of steps with action 4.
- `hold_s`, one value per hold: the length of each run of steps with the same action, in
  seconds (a run cut by the end of the episode or of the window counts as far as it goes).

Racer (observation layout `games.racer.dynamics.OBS_*`; action `[steering, pedal]`):

- `speed_in_turns_mps` / `speed_on_straights_mps`, per step: the speed along the heading
  (`OBS_SPEED_FORWARD` × 50 m/s) on the steps where the curvature at the car
  (`OBS_CURVATURE`[0], × 10 m) is at least `TURN_CURVATURE` (a radius of 100 m or less), and on
  the others.
- `steering_jerk`, per step: |second difference of the steering| × rate², in 1/s² (a constant
  or linearly ramped steering has none).
- `steering_side_changes_per_s`, per episode: how often the steering's sign flips, counting only
  values beyond a dead band of ±`STEER_DEAD_BAND`, per second.
- `full_lock_share`, per episode: the share of steps with |steering| ≥ `FULL_LOCK`.
- `passing_distance_m`, one value per encounter: an encounter is a stretch of steps on which the
  nearest stationary car's centre (the smallest of the 36 obstacle sensors `OBS_OBSTACLE_SECTORS`,
  × 200 m) is within `ENCOUNTER_M`; its value is the smallest such distance in it, the gap kept
  while passing (the sensors measure centre to centre, so a crash reads about 2 m).
- `steering_rate`, per step: |first difference of the steering| × rate, in 1/s: how fast the
  wheel turns.
- `reaction_s`, one value per obstacle coming into range: a car comes into range at the first
  step of a run of steps on which the nearest stationary car's centre is within `SIGHT_M`; the
  reaction is the steps until the steering first differs from its value at that step by more
  than `STEER_REACTION`, over the rate. Cars passed with no such change are left out.
- `speed_into_turns_mps`, one value per turn entered: the speed at the first step of a run of
  turn steps minus the speed `TURN_APPROACH_S` earlier (negative: it slowed down before the
  turn). Turns entered in the first `TURN_APPROACH_S` are left out.

Gopher (RAM observations of the play env or the RAM agent env; actions NOOP, FIRE, UP, RIGHT,
LEFT, UPFIRE, RIGHTFIRE, LEFTFIRE):

- `reaction_s`, one value per event: no RAM byte for the holes is known (the bot reads only the
  farmer's x, `FARMER_X_RAM`, and the gopher's x, `GOPHER_X_RAM`), so instead of the reaction to a
  new hole this measures the reaction to the gopher changing side: an event is an observation at
  which the gopher is more than `GOPHER_SIDE_PX` px from the farmer on the other side than at the
  previous event (or the first time it is that far), and the reaction the steps until the first
  action that walks toward it, over the rate. Events with no such action before the next event
  are left out. With frame observations (no RAM) there are no events.
- `left_share`, `right_share`, `idle_share`, per episode: the shares of steps walking left
  (LEFT, LEFTFIRE), right (RIGHT, RIGHTFIRE) or not walking.
- `run_length_s`, one value per run: the length of each run of steps walking the same way
  (left, right or not at all), in seconds.
- `fire_per_s`, per episode: presses of fire (a step with fire after one without) per second.
- `action_changes_per_s` and `hold_s`: as Apple's, over the eight actions.

The rate is the rate the episode was decided at (`agents.control_rate.steps_per_second`): 30
steps/s for Apple and Racer, 60 for Gopher's play env, on which people and bots play, and for a
Gopher policy 60 / its frame skip (15 on the agent env); a Gopher episode's
`metadata["frame_skip"]` (a demo blocked into agent steps, a rollout of a policy or a bot on the
agent env) gives 60 / frame skip, and `Episode.metadata["fps"]` overrides either.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.distance import jensenshannon
from scipy.stats import wasserstein_distance

from agents.control_rate import steps_per_second
from agents.demonstrations import Demonstrations, Episode
from agents.timing import SIGHT_M, gopher_side, nearest_car_m
from games import apple
from games.racer import dynamics as racer

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
HISTOGRAM_BINS = 20

TURN_CURVATURE = 0.1
"""Curvature feature (× 10 m) from which the car is in a turn: radius ≤ 100 m."""
STEER_DEAD_BAND = 0.05
FULL_LOCK = 0.95
ENCOUNTER_M = 20.0
STEER_REACTION = 0.1
TURN_APPROACH_S = 1.0
SPEED_SCALE_MPS = 50.0
CURVATURE_SCALE_M = 10.0


@dataclass(frozen=True)
class Statistic:
    name: str
    unit: str
    description: str


_ACTION_CHANGES = Statistic("action_changes_per_s", "1/s", "changes of action per second")
_HOLD = Statistic("hold_s", "s", "length of each run of one action")
"""The two timing statistics Apple and Gopher share, read off their discrete actions alike."""

STATISTICS: dict[str, tuple[Statistic, ...]] = {
    "apple": (
        Statistic("reaction_s", "s", "steps from an apple's appearance to a move toward it"),
        Statistic("diagonal_share", "share", "diagonal moves among the moving actions"),
        _ACTION_CHANGES,
        Statistic("path_efficiency", "ratio", "straight distance / path length per apple"),
        Statistic("idle_share", "share", "steps standing still"),
        _HOLD,
    ),
    "racer": (
        Statistic("speed_in_turns_mps", "m/s", "speed along the heading in turns"),
        Statistic("speed_on_straights_mps", "m/s", "speed along the heading off turns"),
        Statistic("steering_jerk", "1/s²", "|second difference of steering| × rate²"),
        Statistic("steering_side_changes_per_s", "1/s", "steering sign flips per second"),
        Statistic("full_lock_share", "share", "steps at full steering lock"),
        Statistic("passing_distance_m", "m", "closest approach to a stationary car"),
        Statistic("steering_rate", "1/s", "|first difference of steering| × rate"),
        Statistic("reaction_s", "s", "steps from a car coming into range to steering"),
        Statistic("speed_into_turns_mps", "m/s", "speed change over the second before a turn"),
    ),
    "gopher": (
        Statistic("reaction_s", "s", "steps from the gopher changing side to walking toward it"),
        Statistic("left_share", "share", "steps walking left"),
        Statistic("right_share", "share", "steps walking right"),
        Statistic("idle_share", "share", "steps not walking"),
        Statistic("run_length_s", "s", "length of runs walking the same way"),
        Statistic("fire_per_s", "1/s", "presses of fire per second"),
        _ACTION_CHANGES,
        _HOLD,
    ),
}


def statistics_of(game: str) -> tuple[Statistic, ...]:
    if game not in STATISTICS:
        raise ValueError(f"no behaviour statistics for {game!r}; known: {sorted(STATISTICS)}")
    return STATISTICS[game]


# --- Apple ---------------------------------------------------------------------------------

_APPLE_MOVES = np.array([(i % 3 - 1, i // 3 - 1) for i in range(9)], dtype=np.float64)
_APPLE_STILL = 4
_APPLE_DIAGONAL = np.array([0, 2, 6, 8])


def _apple(
    observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, fps: float
) -> dict[str, np.ndarray]:
    actions = actions.astype(np.int64).reshape(-1)
    steps = len(actions)
    avatar = observations[:, 0:2].astype(np.float64) * (apple.WIDTH, apple.HEIGHT)
    target = observations[:, 2:4].astype(np.float64) * (apple.WIDTH, apple.HEIGHT)
    moved = np.any(np.abs(np.diff(target, axis=0)) > 1e-3, axis=1)
    appearances = np.concatenate([[0], np.flatnonzero(moved[: steps - 1]) + 1])
    reactions, efficiencies = [], []
    for number, start in enumerate(appearances):
        end = appearances[number + 1] if number + 1 < len(appearances) else steps
        offset = target[start] - avatar[start]
        for k in range(start, end):
            before = actions[k - 1] if k > 0 else -1
            if actions[k] != before and float(_APPLE_MOVES[actions[k]] @ offset) > 0:
                reactions.append((k - start) / fps)
                break
        # Collected on the step before the next appearance when that step scored: the trip runs
        # from observation `start` to observation `end`, the first with the new apple.
        if end < steps and rewards[end - 1] > 0:
            trip = avatar[start : end + 1]
            length = float(np.linalg.norm(np.diff(trip, axis=0), axis=1).sum())
            if length > 0:
                efficiencies.append(float(np.linalg.norm(trip[-1] - trip[0])) / length)
    moving = actions != _APPLE_STILL
    return {
        "reaction_s": np.asarray(reactions, dtype=np.float64),
        "diagonal_share": _scalar(
            np.isin(actions[moving], _APPLE_DIAGONAL).mean() if moving.any() else np.nan
        ),
        "action_changes_per_s": _action_changes_per_s(actions, fps),
        "path_efficiency": np.asarray(efficiencies, dtype=np.float64),
        "idle_share": _scalar(np.mean(~moving)),
        "hold_s": _holds(actions, fps),
    }


# --- Racer ---------------------------------------------------------------------------------


def _racer(
    observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, fps: float
) -> dict[str, np.ndarray]:
    seen = observations[:-1].astype(np.float64)
    steering = actions[:, 0].astype(np.float64)
    steps = len(steering)
    speed = seen[:, racer.OBS_SPEED_FORWARD] * SPEED_SCALE_MPS
    curvature = seen[:, racer.OBS_CURVATURE.start]
    in_turn = np.abs(curvature) >= TURN_CURVATURE
    jerk = np.abs(np.diff(steering, n=2)) * fps**2
    sides = np.sign(steering[np.abs(steering) > STEER_DEAD_BAND])
    nearest = nearest_car_m(seen)
    close = nearest <= ENCOUNTER_M
    passing = [float(nearest[a:b].min()) for a, b in _runs(close)]
    reactions = []
    for start, end in _runs(nearest <= SIGHT_M):
        turned = np.flatnonzero(np.abs(steering[start:end] - steering[start]) > STEER_REACTION)
        if len(turned):
            reactions.append(float(turned[0]) / fps)
    approach = round(TURN_APPROACH_S * fps)
    into_turns = [
        float(speed[start] - speed[start - approach])
        for start, _ in _runs(in_turn)
        if start >= approach
    ]
    return {
        "speed_in_turns_mps": speed[in_turn],
        "speed_on_straights_mps": speed[~in_turn],
        "steering_jerk": jerk,
        "steering_side_changes_per_s": _scalar(np.count_nonzero(np.diff(sides)) / (steps / fps)),
        "full_lock_share": _scalar(np.mean(np.abs(steering) >= FULL_LOCK)),
        "passing_distance_m": np.asarray(passing, dtype=np.float64),
        "steering_rate": np.abs(np.diff(steering)) * fps,
        "reaction_s": np.asarray(reactions, dtype=np.float64),
        "speed_into_turns_mps": np.asarray(into_turns, dtype=np.float64),
    }


# --- Gopher --------------------------------------------------------------------------------

_GOPHER_RIGHT = np.array([3, 6])
_GOPHER_LEFT = np.array([4, 7])
_GOPHER_FIRE = np.array([1, 5, 6, 7])


def _gopher(
    observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray, fps: float
) -> dict[str, np.ndarray]:
    actions = actions.astype(np.int64).reshape(-1)
    steps = len(actions)
    right, left = np.isin(actions, _GOPHER_RIGHT), np.isin(actions, _GOPHER_LEFT)
    walk = np.where(right, 1, np.where(left, -1, 0))
    reactions: list[float] = []
    if observations.ndim == 2 and observations.shape[1] == 128:
        side = gopher_side(observations[:-1])
        events: list[tuple[int, int]] = []
        last = 0
        for t in np.flatnonzero(side):
            if side[t] != last:
                events.append((int(t), int(side[t])))
                last = int(side[t])
        for number, (start, direction) in enumerate(events):
            end = events[number + 1][0] if number + 1 < len(events) else steps
            toward = np.flatnonzero(walk[start:end] == direction)
            if len(toward):
                reactions.append(float(toward[0]) / fps)
    fire = np.isin(actions, _GOPHER_FIRE)
    presses = int(fire[0]) + np.count_nonzero(fire[1:] & ~fire[:-1])
    runs = [(b - a) / fps for value in (-1, 0, 1) for a, b in _runs(walk == value)]
    return {
        "reaction_s": np.asarray(reactions, dtype=np.float64),
        "left_share": _scalar(np.mean(walk == -1)),
        "right_share": _scalar(np.mean(walk == 1)),
        "idle_share": _scalar(np.mean(walk == 0)),
        "run_length_s": np.asarray(runs, dtype=np.float64),
        "fire_per_s": _scalar(presses / (steps / fps)),
        "action_changes_per_s": _action_changes_per_s(actions, fps),
        "hold_s": _holds(actions, fps),
    }


def _scalar(value: float | np.floating) -> np.ndarray:
    value = float(value)
    return np.array([value]) if np.isfinite(value) else np.zeros(0)


def _action_changes_per_s(actions: np.ndarray, fps: float) -> np.ndarray:
    """Steps whose discrete action differs from the one before, per second of the episode."""
    return _scalar(np.count_nonzero(np.diff(actions)) / (len(actions) / fps))


def hold_bounds(actions: np.ndarray) -> list[tuple[int, int]]:
    """The [start, end) of each hold, a run of steps with one action (a discrete index or a
    whole action vector)."""
    flat = np.asarray(actions).reshape(len(actions), -1)
    changes = np.flatnonzero(np.any(np.diff(flat, axis=0) != 0, axis=1)) + 1
    edges = np.concatenate([[0], changes, [len(actions)]])
    return list(zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True))


def _holds(actions: np.ndarray, fps: float) -> np.ndarray:
    """The length in seconds of each run of one action."""
    return np.asarray([end - start for start, end in hold_bounds(actions)], np.float64) / fps


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The [start, end) of each run of True."""
    padded = np.concatenate([[False], mask.astype(bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


_GAMES: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray, float], dict[str, np.ndarray]]] = {
    "apple": _apple,
    "racer": _racer,
    "gopher": _gopher,
}


def episode_statistics(
    episode: Episode, *, start: int = 0, stop: int | None = None
) -> dict[str, np.ndarray]:
    """Each statistic's values in one episode, or in its steps [start, stop) (a window)."""
    statistics_of(episode.game)
    stop = len(episode) if stop is None else stop
    if not 0 <= start < stop <= len(episode):
        raise ValueError(f"steps [{start}, {stop}) are not inside {len(episode)} steps")
    fps = steps_per_second(episode)
    values = _GAMES[episode.game](
        np.asarray(episode.observations[start : stop + 1]),
        np.asarray(episode.actions[start:stop]),
        np.asarray(episode.rewards[start:stop]),
        fps,
    )
    return values


@dataclass(frozen=True)
class Distribution:
    """One statistic of one source: every value, which episode each came from, its summary."""

    statistic: Statistic
    values: np.ndarray
    episode_index: np.ndarray
    """(len(values),): the index, in the source's episodes, of the episode each value is from."""
    episodes: int

    @property
    def quantiles(self) -> dict[float, float]:
        if len(self.values) == 0:
            return {q: float("nan") for q in QUANTILES}
        return dict(zip(QUANTILES, np.quantile(self.values, QUANTILES).tolist(), strict=True))

    @property
    def mean(self) -> float:
        return float(self.values.mean()) if len(self.values) else float("nan")

    def histogram(self, bins: int | np.ndarray = HISTOGRAM_BINS) -> tuple[np.ndarray, np.ndarray]:
        """(counts, edges) over the values' range, or over `bins` when it is the edges."""
        if len(self.values) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        counts, edges = np.histogram(self.values, bins=bins)
        return counts, edges

    def per_episode(self) -> list[np.ndarray]:
        return [self.values[self.episode_index == i] for i in range(self.episodes)]

    def summary(self) -> dict[str, Any]:
        """The distribution as plain values, to store with a result and show in a table: the
        number of values and of episodes, the mean, each quantile under `quantile_key` (`q05`,
        `q25`, `q50`, `q75`, `q95`; NaN without values) and the histogram (`counts` on `edges`,
        `HISTOGRAM_BINS` bins over the values' range; empty without values)."""
        counts, edges = self.histogram()
        return {
            "unit": self.statistic.unit,
            "values": len(self.values),
            "episodes": self.episodes,
            "mean": self.mean,
            **{quantile_key(q): value for q, value in self.quantiles.items()},
            "histogram": {"counts": counts.tolist(), "edges": edges.tolist()},
        }


def quantile_key(quantile: float) -> str:
    """The name of a quantile in `Distribution.summary` and the CSVs: 0.05 → `q05`."""
    return f"q{round(quantile * 100):02d}"


def behaviour(demos: Demonstrations) -> dict[str, Distribution]:
    """Every statistic of the game over the episodes of `demos`, by statistic name."""
    stats = statistics_of(demos.game)
    per_episode = [episode_statistics(episode) for episode in demos]
    result = {}
    for statistic in stats:
        parts = [values[statistic.name] for values in per_episode]
        result[statistic.name] = Distribution(
            statistic=statistic,
            values=np.concatenate(parts) if parts else np.zeros(0),
            episode_index=np.concatenate(
                [np.full(len(part), index) for index, part in enumerate(parts)]
            ),
            episodes=len(parts),
        )
    return result


TIMING_STATISTICS: dict[str, tuple[str, ...]] = {
    "apple": ("hold_s", "reaction_s", "action_changes_per_s"),
    "gopher": ("hold_s", "reaction_s", "action_changes_per_s"),
    "racer": ("steering_rate", "reaction_s"),
}
"""The statistics of each game that say how a source plays in time, drawn beside its
demonstrators' on the staff pages (`timing_histograms`)."""
TIMING_TOP_QUANTILE = 0.95


def timing_histograms(
    policy: Demonstrations, demonstrators: Demonstrations, bins: int = HISTOGRAM_BINS
) -> dict[str, dict[str, Any]]:
    """Each `TIMING_STATISTICS` statistic of a policy's episodes and of its demonstrators',
    as two histograms on shared bin edges, so that the two can be drawn side by side.

    The `bins` bins run from the smallest value of either side to the larger of the two sides'
    95th percentiles, and the last bin also counts every value above it: a few long holds
    would otherwise squeeze the bulk of both sides into the first bin. Per statistic:
    `{"unit", "description", "edges", "policy": side, "demonstrators": side}`, each side
    `{"counts", "median", "values", "episodes"}` with the median of its raw values (NaN
    without values); `edges` and `counts` are empty when neither side has a value."""
    if policy.game != demonstrators.game:
        raise ValueError(f"the policy plays {policy.game}, its demonstrators {demonstrators.game}")
    ours, theirs = behaviour(policy), behaviour(demonstrators)
    result = {}
    for name in TIMING_STATISTICS[policy.game]:
        sides = {"policy": ours[name], "demonstrators": theirs[name]}
        pooled = np.concatenate([side.values for side in sides.values()])
        edges = np.zeros(0)
        if len(pooled):
            top = max(
                float(np.quantile(side.values, TIMING_TOP_QUANTILE))
                for side in sides.values()
                if len(side.values)
            )
            edges = np.histogram_bin_edges(pooled, bins=bins, range=(float(pooled.min()), top))
        entry: dict[str, Any] = {
            "unit": ours[name].statistic.unit,
            "description": ours[name].statistic.description,
            "edges": edges.tolist(),
        }
        for key, side in sides.items():
            clipped = np.clip(side.values, edges[0], edges[-1]) if len(edges) else side.values
            counts = np.histogram(clipped, bins=edges)[0] if len(edges) else np.zeros(0)
            entry[key] = {
                "counts": counts.astype(int).tolist(),
                "median": side.quantiles[0.5],
                "values": len(side.values),
                "episodes": side.episodes,
            }
        result[name] = entry
    return result


def jensen_shannon(a: np.ndarray, b: np.ndarray, bins: int = HISTOGRAM_BINS) -> float:
    """Jensen–Shannon distance (base 2, in [0, 1]) of two samples' histograms on shared bins
    spanning both."""
    low, high = float(min(a.min(), b.min())), float(max(a.max(), b.max()))
    if high <= low:
        return 0.0
    edges = np.linspace(low, high, bins + 1)
    p, _ = np.histogram(a, bins=edges)
    q, _ = np.histogram(b, bins=edges)
    return float(jensenshannon(p, q, base=2))


@dataclass(frozen=True)
class DistanceEstimate:
    """A source's distance from the human distribution of one statistic."""

    statistic: str
    wasserstein: float
    """In the statistic's unit; NaN when either side has no value."""
    wasserstein_interval: tuple[float, float]
    jensen_shannon: float
    jensen_shannon_interval: tuple[float, float]
    source_mean: float
    human_mean: float


def _resample(distribution: Distribution, picks: np.ndarray) -> np.ndarray:
    parts = distribution.per_episode()
    chosen = [parts[i] for i in picks]
    return np.concatenate(chosen) if chosen else np.zeros(0)


def behaviour_distances(
    source: Demonstrations,
    human: Demonstrations,
    *,
    bootstrap: int = 200,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, DistanceEstimate]:
    """Per statistic, the source's distance from the human demonstrations: the Wasserstein
    distance of the pooled values and the Jensen–Shannon distance of their histograms on shared
    bins, each with a percentile bootstrap interval from resampling the episodes of both sides
    with replacement (`bootstrap` draws, seeded)."""
    if source.game != human.game:
        raise ValueError(f"the source plays {source.game}, the humans {human.game}")
    ours, theirs = behaviour(source), behaviour(human)
    rng = np.random.default_rng(seed)
    draws = [
        (rng.integers(0, len(source), len(source)), rng.integers(0, len(human), len(human)))
        for _ in range(bootstrap)
    ]
    tail = (1 - confidence) / 2
    result = {}
    for name, mine in ours.items():
        other = theirs[name]
        point = _distances(mine.values, other.values)
        samples = np.array(
            [_distances(_resample(mine, a), _resample(other, b)) for a, b in draws]
        ).reshape(-1, 2)
        intervals = []
        for column in range(2):
            finite = samples[:, column][np.isfinite(samples[:, column])]
            intervals.append(
                (float(np.quantile(finite, tail)), float(np.quantile(finite, 1 - tail)))
                if len(finite)
                else (float("nan"), float("nan"))
            )
        result[name] = DistanceEstimate(
            statistic=name,
            wasserstein=point[0],
            wasserstein_interval=intervals[0],
            jensen_shannon=point[1],
            jensen_shannon_interval=intervals[1],
            source_mean=mine.mean,
            human_mean=other.mean,
        )
    return result


def _distances(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    if len(a) == 0 or len(b) == 0:
        return float("nan"), float("nan")
    return float(wasserstein_distance(a, b)), jensen_shannon(a, b)


def behaviour_table(
    sources: Mapping[str, Demonstrations],
    human: Demonstrations,
    *,
    bootstrap: int = 200,
    seed: int = 0,
) -> dict[str, dict[str, DistanceEstimate]]:
    """`behaviour_distances` of each named source from the humans."""
    return {
        name: behaviour_distances(demos, human, bootstrap=bootstrap, seed=seed)
        for name, demos in sources.items()
    }


def summary_row(distributions: Mapping[str, Distribution]) -> dict[str, float]:
    """Mean and median of each statistic, flat (for a table or a CSV)."""
    row = {}
    for name, distribution in distributions.items():
        row[f"{name}_mean"] = distribution.mean
        row[f"{name}_median"] = distribution.quantiles[0.5]
    return row


__all__: Sequence[str] = (
    "STATISTICS",
    "TIMING_STATISTICS",
    "DistanceEstimate",
    "Distribution",
    "Statistic",
    "behaviour",
    "behaviour_distances",
    "behaviour_table",
    "episode_statistics",
    "hold_bounds",
    "jensen_shannon",
    "quantile_key",
    "statistics_of",
    "steps_per_second",
    "summary_row",
    "timing_histograms",
)
