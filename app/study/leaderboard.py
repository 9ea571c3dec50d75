"""A game's leaderboard: its agents ranked by humanness ratio across its closed studies.

An agent is a trained policy (by id) or a bot (by name), whatever label each study gave it.
In each closed study of the game that judged it, its humanness ratio is its judged-human rate
over the humans' in the same study, from the counts `app.study.labels.study_results` gives
(excluded participants and attention items left out):

- single design: (k / n) / (k_h / n_h), the agent's clips called human over the human clips';
- paired design: k / (n − k), since in its n pairs the humans were picked n − k times: the
  odds of the agent's clip being picked as the human. 1 is as human as the humans in both.

Each ratio's 95 % interval is exp(log ratio ± 1.96 se), se by the delta method with ½ added
to every count (so no count of 0 makes it infinite): var = 1/k − 1/n + 1/k_h − 1/n_h (single),
1/k + 1/(n − k) (paired). Across the studies of one agent the log ratios are pooled by a
random-effects meta-analysis, DerSimonian–Laird (statsmodels' `combine_effects`,
`method_re="dl"`): the studies may differ (panels, clips, designs) beyond their sampling error,
and τ² says by how much. An agent in one study keeps that study's estimate. Agents are ranked
by the pooled ratio, the most human first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.stats import norm
from sqlalchemy.orm import Session
from statsmodels.stats.meta_analysis import combine_effects

from app.models import EpisodeSource, Policy, Study, StudyStatus, User
from app.study.labels import study_results
from app.study.studies import list_studies

Z95 = float(norm.ppf(0.975))
METHOD = "DerSimonian–Laird random effects on the log humanness ratio"


@dataclass
class StudyRatio:
    study: str
    design: str
    label: str
    """The label the study gave the agent."""
    n: int
    judged_human: int
    ratio: float
    low: float
    high: float
    log_ratio: float
    variance: float


@dataclass
class AgentRow:
    key: str
    """`policy:ID` or `bot:NAME`."""
    name: str
    kind: str
    policy_id: int | None
    bot: str | None
    studies: list[StudyRatio] = field(default_factory=list)
    rank: int = 0
    ratio: float = math.nan
    low: float = math.nan
    high: float = math.nan
    tau2: float = math.nan
    """Between-study variance of the log ratio (DerSimonian–Laird); NaN with one study."""


def log_ratio(design: str, k: int, n: int, human_k: int, human_n: int) -> tuple[float, float]:
    """The log humanness ratio and its delta-method variance (½ added to each count)."""
    if design == "paired":
        picked, passed = k + 0.5, n - k + 0.5
        return math.log(picked / passed), 1 / picked + 1 / passed
    a, b, c, d = k + 0.5, n + 1.0, human_k + 0.5, human_n + 1.0
    return math.log((a / b) / (c / d)), 1 / a - 1 / b + 1 / c - 1 / d


def _interval(estimate: float, variance: float) -> tuple[float, float, float]:
    half = Z95 * math.sqrt(variance)
    return math.exp(estimate), math.exp(estimate - half), math.exp(estimate + half)


def pooled(rows: list[StudyRatio]) -> tuple[float, float, float, float]:
    """The ratio, its 95 % interval and τ² over an agent's studies (`METHOD`)."""
    if len(rows) == 1:
        return (*_interval(rows[0].log_ratio, rows[0].variance), math.nan)
    combined = combine_effects(
        np.array([row.log_ratio for row in rows]),
        np.array([row.variance for row in rows]),
        method_re="dl",
    )
    low, high = combined.conf_int(use_t=False)[2]
    mean = float(combined.mean_effect_re)
    return math.exp(mean), math.exp(float(low)), math.exp(float(high)), float(combined.tau2)


def closed_studies(session: Session, game: str, user: User | None) -> list[Study]:
    """The closed studies of `game` that `user` may see, the oldest first."""
    studies = [
        study
        for study in list_studies(session, user)
        if study.game == game and study.status == StudyStatus.CLOSED
    ]
    return sorted(studies, key=lambda study: (study.closed_at or study.created_at, study.id))


def leaderboard(session: Session, studies: list[Study]) -> list[AgentRow]:
    """The agents of `studies` (`closed_studies`) ranked by pooled humanness ratio."""
    agents: dict[str, AgentRow] = {}
    for study in studies:
        results = study_results(session, study)
        humans = [row for row in results["sources"] if row.source.source == EpisodeSource.HUMAN]
        human_k = sum(row.judged_human for row in humans)
        human_n = sum(row.n for row in humans)
        for row in results["sources"]:
            source = row.source
            if source.source == EpisodeSource.HUMAN or row.n == 0:
                continue
            if study.design != "paired" and human_n == 0:
                continue
            if source.source == EpisodeSource.POLICY:
                key, name = f"policy:{source.policy_id}", f"policy {source.policy_id}"
                policy = session.get(Policy, source.policy_id)
                if policy is not None:
                    name = f"{policy.name} (policy {policy.id})"
            else:
                key, name = f"bot:{source.bot_name}", f"bot {source.bot_name}"
            agent = agents.setdefault(
                key,
                AgentRow(key, name, source.source.value, source.policy_id, source.bot_name),
            )
            estimate, variance = log_ratio(study.design, row.judged_human, row.n, human_k,
                                           human_n)  # fmt: skip
            ratio, low, high = _interval(estimate, variance)
            agent.studies.append(
                StudyRatio(
                    study.name,
                    study.design,
                    source.name,
                    row.n,
                    row.judged_human,
                    ratio,
                    low,
                    high,
                    estimate,
                    variance,
                )  # fmt: skip
            )
    for agent in agents.values():
        agent.ratio, agent.low, agent.high, agent.tau2 = pooled(agent.studies)
    ranked = sorted(agents.values(), key=lambda agent: (-agent.ratio, agent.key))
    for place, agent in enumerate(ranked, start=1):
        agent.rank = place
    return ranked


def leaderboard_rows(agents: list[AgentRow]) -> list[dict[str, Any]]:
    """The leaderboard as rows (leaderboard.csv): per agent its pooled row, then one per study."""
    rows = []
    for agent in agents:
        common = {"rank": agent.rank, "agent": agent.name, "agent_kind": agent.kind,
                  "policy_id": agent.policy_id, "bot": agent.bot}  # fmt: skip
        rows.append(
            common
            | {
                "estimate": "pooled" if len(agent.studies) > 1 else "single study",
                "studies": len(agent.studies),
                "n": sum(study.n for study in agent.studies),
                "judged_human": sum(study.judged_human for study in agent.studies),
                "humanness_ratio": agent.ratio,
                "ratio_low": agent.low,
                "ratio_high": agent.high,
                "tau2": agent.tau2,
            }
        )
        for study in agent.studies:
            rows.append(
                common
                | {
                    "estimate": study.study,
                    "design": study.design,
                    "source_label": study.label,
                    "studies": 1,
                    "n": study.n,
                    "judged_human": study.judged_human,
                    "humanness_ratio": study.ratio,
                    "ratio_low": study.low,
                    "ratio_high": study.high,
                }
            )
    return rows
