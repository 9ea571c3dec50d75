"""The statistics of a closed study (scipy and statsmodels; hand-checked in tests).

- `wilson(k, n)`: the Wilson score 95 % interval of a proportion (statsmodels').
- `binomial_p(k, n, p)`: the exact two-sided binomial test of k of n against p.
- `dprime_yes_no(hits, signals, false_alarms, noises)`: d′ = z(H) − z(F) and c = −(z(H)+z(F))/2
  with the log-linear correction (0.5 added to each count, 1 to each total), so rates of 0 and 1
  stay finite.
- `dprime_2afc(...)`: the same for two-interval forced choice (a paired study: "is the human the
  left one?"): d′ = (z(H) − z(F)) / √2, c = −(z(H) + z(F)) / 2, where H is "left" when the human
  was left and F is "left" when the human was right.
- `fleiss_kappa(table)`: Fleiss' κ of an items × categories count table; items may have different
  numbers of ratings (Fleiss' P_i per item, averaged over items rated at least twice).
- `answers_for_power(p1, p2)`: the answers per source that tell two judged-human rates apart
  at α = 0.05 two-sided and 80 % power: statsmodels' `NormalIndPower` on Cohen's h (the normal
  approximation n = ((z₀.₉₇₅ + z₀.₈) / h)² for one sample against a fixed rate, twice that per
  group for two samples, plus the far tail's sliver of power). `detectable_h(answers)` is the
  inverse: the smallest |h| those answers detect. `participants_for_power(p1, p2,
  items_per_participant)`: the participants giving that many answers per source.
- `score_summary(scores)`: Max, Min, Average, Std (population std, as `agents.evaluate`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats
from statsmodels.stats.power import NormalIndPower
from statsmodels.stats.proportion import proportion_confint, proportion_effectsize


def wilson(k: int, n: int) -> tuple[float, float]:
    """The Wilson score 95 % interval of k of n (statsmodels'); (nan, nan) when n is 0."""
    if n == 0:
        return (math.nan, math.nan)
    low, high = proportion_confint(k, n, alpha=0.05, method="wilson")
    return (max(0.0, float(low)), min(1.0, float(high)))


def binomial_p(k: int, n: int, p: float) -> float:
    if n == 0 or not 0 <= p <= 1 or math.isnan(p):
        return math.nan
    return float(stats.binomtest(k, n, p, alternative="two-sided").pvalue)


def _z(count: float, total: float) -> float:
    return float(stats.norm.ppf((count + 0.5) / (total + 1)))


def dprime_yes_no(hits: int, signals: int, false_alarms: int, noises: int) -> tuple[float, float]:
    if signals == 0 or noises == 0:
        return (math.nan, math.nan)
    z_hit, z_fa = _z(hits, signals), _z(false_alarms, noises)
    return (z_hit - z_fa, -(z_hit + z_fa) / 2)


def dprime_2afc(
    left_when_left: int, human_left: int, left_when_right: int, human_right: int
) -> tuple[float, float]:
    if human_left == 0 or human_right == 0:
        return (math.nan, math.nan)
    z_hit, z_fa = _z(left_when_left, human_left), _z(left_when_right, human_right)
    return ((z_hit - z_fa) / math.sqrt(2), -(z_hit + z_fa) / 2)


def fleiss_kappa(table: Sequence[Sequence[int]]) -> float:
    counts = np.asarray(table, dtype=float)
    if counts.ndim != 2 or counts.size == 0:
        return math.nan
    raters = counts.sum(axis=1)
    rated = raters >= 2
    if not rated.any():
        return math.nan
    counts, raters = counts[rated], raters[rated]
    agreement = ((counts * counts).sum(axis=1) - raters) / (raters * (raters - 1))
    p_bar = float(agreement.mean())
    shares = counts.sum(axis=0) / counts.sum()
    p_e = float((shares * shares).sum())
    if p_e >= 1:
        return math.nan
    return (p_bar - p_e) / (1 - p_e)


SOLVER_FLOOR = 2.0
"""statsmodels' `solve_power` looks for a sample size from 2 up and gives NaN below; under 2
answers `answers_for_power` gives the normal approximation's ((z₀.₉₇₅ + z₀.₈) / h)² (twice that
for two samples), which leaves out only the far tail's sliver of power."""


def _power_ratio(one_sample: bool) -> float:
    """statsmodels' `ratio`: 0 for one sample against a fixed rate, 1 for two equal samples."""
    return 0.0 if one_sample else 1.0


def answers_for_power(
    p1: float, p2: float, power: float = 0.8, alpha: float = 0.05, one_sample: bool = False
) -> float | None:
    """Answers per source to tell p1 from p2 (two samples of that size, or, `one_sample`, one
    against the fixed rate p2), unrounded; None when the rates are equal or missing."""
    if any(math.isnan(p) for p in (p1, p2)) or p1 == p2:
        return None
    effect = abs(float(proportion_effectsize(p1, p2)))
    if effect == 0:
        return None
    z = float(stats.norm.ppf(1 - alpha / 2) + stats.norm.ppf(power))
    approximate = (z / effect) ** 2 * (1 if one_sample else 2)
    if approximate < SOLVER_FLOOR:
        return approximate
    answers = NormalIndPower().solve_power(
        effect_size=effect, alpha=alpha, power=power, ratio=_power_ratio(one_sample)
    )
    return float(answers)


def detectable_h(
    answers: float, power: float = 0.8, alpha: float = 0.05, one_sample: bool = False
) -> float:
    """The smallest Cohen's |h| that `answers` per source detect (the inverse of
    `answers_for_power`)."""
    effect = NormalIndPower().solve_power(
        effect_size=None, nobs1=answers, alpha=alpha, power=power, ratio=_power_ratio(one_sample)
    )
    return float(effect)


def participants_for_power(
    p1: float,
    p2: float,
    items_per_participant: int,
    power: float = 0.8,
    alpha: float = 0.05,
    one_sample: bool = False,
) -> int | None:
    """Participants (answers per source: `items_per_participant`) to tell p1 from p2: two
    samples of that size, or (`one_sample`) one sample against the fixed rate p2."""
    if items_per_participant < 1:
        return None
    answers = answers_for_power(p1, p2, power, alpha, one_sample)
    if answers is None:
        return None
    return math.ceil(answers / items_per_participant)


def score_summary(scores: Sequence[float]) -> dict[str, float]:
    if not scores:
        return {"max": math.nan, "min": math.nan, "average": math.nan, "std": math.nan}
    values = np.asarray(scores, dtype=float)
    return {
        "max": float(values.max()),
        "min": float(values.min()),
        "average": float(values.mean()),
        "std": float(values.std()),
    }


def median(values: Sequence[float]) -> float:
    return float(np.median(values)) if values else math.nan


def finite(value: Any) -> Any:
    """None for NaN (JSON and CSV cells), the value otherwise."""
    if isinstance(value, float) and math.isnan(value):
        return None
    return value
