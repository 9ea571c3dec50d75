"""A Bradley–Terry ranking of a paired study's sources by "looks more human", with intervals.

Every judged item of a paired (2AFC) study is a comparison of two sources: the machine clip's
and the human clip's. The source whose clip was picked as the one a human played wins it. The
Bradley–Terry model gives each source a worth π (log-worth θ = log π) with
P(i beats j) = π_i / (π_i + π_j).

- `bradley_terry(wins)`: the log-worths from a matrix of wins (`wins[..., i, j]`: how often i
  beat j; any number of leading axes, each fitted on its own, so a bootstrap's replicates are
  fitted at once). Fitted by maximum likelihood with Newton's method on θ, written here in numpy
  (each step at most 1 in every log-worth; about ten steps, where Hunter's (2004) MM iteration
  took some 800 on the same panels). Each source also plays one virtual win and one virtual
  loss against a fixed source of worth 1 (a weak prior, as Hunter regularises): it fixes the
  scale, makes the log-likelihood strictly concave (one maximum, which Newton's method finds),
  and keeps finite the worth of a source that won or lost every comparison (where the plain
  likelihood has no maximum), at the cost of shrinking worths a little towards the virtual
  source when comparisons are few.
- `rank_sources(comparisons, sources, humans, seed=..., bootstrap=...)`: the ranking. Worths
  are given relative to the human sources (their mean log-worth is 0), so a source's
  `p_vs_human` = 1 / (1 + e^−θ) is the modelled chance that its clip is picked over a human's.
  Intervals (95 %, percentile) and rank intervals come from a bootstrap over participants
  (participants drawn with replacement, every comparison of a drawn participant kept:
  a participant's answers are not independent of each other), seeded, so the same answers give
  the same intervals.

Only human-against-machine pairs exist in a paired study, so machines are compared through the
humans; the ranking holds the human sources too.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

BOOTSTRAP = 1000
"""Bootstrap replicates of a ranking's intervals."""
MAX_ITERATIONS = 100
TOLERANCE = 1e-10


@dataclass(frozen=True)
class Comparison:
    """One judged paired item: the source picked as the human's beat the other."""

    participant: int
    winner: int
    loser: int


@dataclass
class RankedSource:
    source: int
    """The source's id."""
    rank: int
    """1 for the source that looks most human."""
    wins: int
    comparisons: int
    strength: float
    """Bradley–Terry log-worth, relative to the human sources' mean (0)."""
    strength_low: float
    strength_high: float
    p_vs_human: float
    """1 / (1 + e^−strength): the modelled chance it is picked as human over a human's clip."""
    p_low: float
    p_high: float
    rank_low: int
    rank_high: int


def bradley_terry(wins: np.ndarray) -> np.ndarray:
    """Log-worths θ (shape `wins.shape[:-1]`) of the sources in `wins[..., i, j]` (i beat j):
    the maximum of the likelihood with one virtual win and loss per source against a fixed
    worth of 1, by Newton's method on θ."""
    wins = np.asarray(wins, dtype=float)
    if wins.ndim < 2 or wins.shape[-1] != wins.shape[-2]:
        raise ValueError(f"wins must be a square matrix of sources, not of shape {wins.shape}")
    if (wins < 0).any() or not np.isfinite(wins).all():
        raise ValueError("wins must be finite counts, none negative")
    games = wins + np.swapaxes(wins, -1, -2)
    won = wins.sum(axis=-1)
    theta = np.zeros(wins.shape[:-1])
    for _ in range(MAX_ITERATIONS):
        beats = 1 / (1 + np.exp(theta[..., None, :] - theta[..., :, None]))  # P(i beats j)
        virtual = 1 / (1 + np.exp(-theta))
        gradient = won - (games * beats).sum(axis=-1) + 1 - 2 * virtual
        weight = games * beats * (1 - beats)
        curvature = weight.sum(axis=-1) + 2 * virtual * (1 - virtual)
        hessian = weight - curvature[..., None] * np.eye(wins.shape[-1])
        step = np.clip(np.linalg.solve(hessian, gradient[..., None])[..., 0], -1.0, 1.0)
        theta = theta - step
        if float(np.max(np.abs(step), initial=0.0)) < TOLERANCE:
            break
    return theta


def _ranks(strengths: np.ndarray) -> np.ndarray:
    """Rank 1 for the largest strength along the last axis (ties take the better rank)."""
    return (strengths[..., None, :] > strengths[..., :, None]).sum(axis=-1) + 1


def rank_sources(
    comparisons: Sequence[Comparison],
    sources: Sequence[int],
    humans: Sequence[int],
    *,
    seed: int,
    bootstrap: int = BOOTSTRAP,
) -> list[RankedSource]:
    """The sources ranked by Bradley–Terry worth, most human-looking first; empty without a
    comparison. `humans` (a subset of `sources`) anchor the worths at 0."""
    if not comparisons:
        return []
    index = {source: place for place, source in enumerate(sources)}
    unknown = {c.winner for c in comparisons} | {c.loser for c in comparisons}
    if unknown - set(index):
        raise ValueError(f"comparisons name sources outside the ranking: {unknown - set(index)}")
    people = sorted({c.participant for c in comparisons})
    person = {participant: place for place, participant in enumerate(people)}
    size = len(sources)
    per_person = np.zeros((len(people), size, size))
    for c in comparisons:
        per_person[person[c.participant], index[c.winner], index[c.loser]] += 1
    anchor = [index[source] for source in humans if source in index]

    def relative(theta: np.ndarray) -> np.ndarray:
        return theta - theta[..., anchor].mean(axis=-1, keepdims=True) if anchor else theta

    wins = per_person.sum(axis=0)
    strength = relative(bradley_terry(wins))
    rng = np.random.default_rng(seed)
    draws = rng.multinomial(len(people), np.full(len(people), 1 / len(people)), size=bootstrap)
    replicated = relative(bradley_terry(np.einsum("bp,pij->bij", draws, per_person)))
    low, high = np.percentile(replicated, [2.5, 97.5], axis=0)
    ranks = _ranks(replicated)
    rank_low, rank_high = np.percentile(ranks, [2.5, 97.5], axis=0, method="nearest")
    order = _ranks(strength)
    played = wins + wins.T

    def logistic(value: float) -> float:
        return float(1 / (1 + np.exp(-value)))

    ranked = [
        RankedSource(
            source=source,
            rank=int(order[place]),
            wins=int(wins[place].sum()),
            comparisons=int(played[place].sum()),
            strength=float(strength[place]),
            strength_low=float(low[place]),
            strength_high=float(high[place]),
            p_vs_human=logistic(strength[place]),
            p_low=logistic(low[place]),
            p_high=logistic(high[place]),
            rank_low=int(rank_low[place]),
            rank_high=int(rank_high[place]),
        )
        for source, place in index.items()
    ]
    return sorted(ranked, key=lambda row: (row.rank, -row.strength))
