"""The machine judge beside the panel: a `judge` job (`app.tasks.judge`) run with `study=SLUG`.

`study_judge(session, study)` finds the newest succeeded `judge` job whose parameters name the
study and whose frozen episodes are exactly the study's (the human sources' episodes as its
demos, every other judged source's as the selection of its label); None when there is none.
`judge_beside_panel(job, study, panel)` gives per study source the judge's rate (a machine
source's P(judged human) with its interval; a human source's the held-out human windows' rate,
averaged over the machine sources' judges, without an interval) and Spearman's rank correlation
(`scipy.stats.spearmanr`, with its two-sided p-value) between the panel's and the judge's rates
over the sources where both exist; it needs three such sources and rates that are not all
tied, else it is None. Beside them, per source and statistic, the behaviour statistics the job
stored (its distribution's quantiles and its distance from the human demos with their
intervals; a human source has the pooled human demos' distribution and no distance), read
from the result rather than computed at page load.

`study_sources(study)` (the episodes a study's `judge` job is given) and `behaviour_cells` (a
stored judge result's statistic as the `BEHAVIOUR_COLUMNS` cells of the results page, the
behaviour CSV export and the job's own behaviour CSV) are the study's, and the job kind reads
them from here.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import EpisodeSource, Job, JobStatus, Study

MIN_SOURCES = 3


def _ids(values: Any) -> set[str]:
    return {str(value) for value in values or []}


def study_sources(study: Any) -> tuple[list[Any], dict[str, list[Any]]]:
    """A study's human episode ids, and each other judged source's, by label (attention checks
    left out)."""
    human: list[Any] = []
    machines: dict[str, list[Any]] = {}
    for source in study.sources:
        if source.attention_answer is not None:
            continue
        if source.source == EpisodeSource.HUMAN:
            human += list(source.episode_ids or [])
        else:
            machines[source.name] = list(source.episode_ids or [])
    return human, machines


BEHAVIOUR_COLUMNS = (
    "statistic", "unit", "values", "episodes", "mean", "q05", "q25", "q50", "q75", "q95",
    "wasserstein", "wasserstein_low", "wasserstein_high",
    "jensen_shannon", "jensen_shannon_low", "jensen_shannon_high",
)  # fmt: skip
"""Per statistic of a source: its distribution's summary (`Distribution.summary`) and its
distances from the human demos with their intervals (empty for the human demos themselves)."""


def behaviour_cells(
    statistic: str, summary: dict[str, Any], distance: dict[str, Any] | None
) -> dict[str, Any]:
    """The `BEHAVIOUR_COLUMNS` of one statistic of one source, from a stored judge result's
    `behaviour` and `distances` entries (None: no distance, the human demos' own row)."""
    distance = distance or {}
    low_w, high_w = distance.get("wasserstein_interval") or (None, None)
    low_js, high_js = distance.get("jensen_shannon_interval") or (None, None)
    return {
        "statistic": statistic,
        **{name: summary.get(name) for name in BEHAVIOUR_COLUMNS[1:10]},
        "wasserstein": distance.get("wasserstein"),
        "wasserstein_low": low_w,
        "wasserstein_high": high_w,
        "jensen_shannon": distance.get("jensen_shannon"),
        "jensen_shannon_low": low_js,
        "jensen_shannon_high": high_js,
    }


def judges_study(job: Job, study: Study) -> bool:
    params = job.params or {}
    if params.get("study") != study.name:
        return False
    human, machines = study_sources(study)
    selections = params.get("selections") or {}
    if _ids(job.demo_episode_ids) != _ids(human) or set(selections) != set(machines):
        return False
    return all(
        _ids((selections[name] or {}).get("episodes")) == _ids(ids)
        for name, ids in machines.items()
    )


def study_judge(session: Session, study: Study) -> Job | None:
    jobs = session.scalars(
        select(Job)
        .where(Job.kind == "judge", Job.status == JobStatus.SUCCEEDED)
        .order_by(Job.finished_at.desc(), Job.id.desc())
    )
    return next((job for job in jobs if judges_study(job, study)), None)


def spearman(panel: list[float], judge: list[float]) -> dict[str, Any] | None:
    from scipy import stats

    pairs = [
        (a, b) for a, b in zip(panel, judge, strict=True) if math.isfinite(a) and math.isfinite(b)
    ]
    if len(pairs) < MIN_SOURCES:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = stats.spearmanr([a for a, _ in pairs], [b for _, b in pairs])
    rho, p = float(result.statistic), float(result.pvalue)
    if not math.isfinite(rho):
        return None
    return {"rho": rho, "p_value": p if math.isfinite(p) else None, "sources": len(pairs)}


def judge_beside_panel(job: Job, study: Study, panel: Mapping[str, float]) -> dict[str, Any]:
    """Per source label, the judge's `{"rate", "low", "high"}` (`rates`) and its behaviour
    statistics (`behaviour`: label → statistic → `behaviour_cells`, in the order
    of `statistics`); and the Spearman correlation with the panel's rates (`panel`: label →
    rate)."""
    result = job.result or {}
    by_label = {row.get("source"): row for row in result.get("sources") or []}
    human = result.get("human") or {}
    human_rate = human.get("rate")
    statistics = [name for name in result.get("statistics") or [] if isinstance(name, str)]
    rates: dict[str, dict[str, float]] = {}
    behaviour: dict[str, dict[str, dict[str, Any]]] = {}
    for source in study.sources:
        if source.attention_answer is not None:
            continue
        if source.source == EpisodeSource.HUMAN:
            value = math.nan if human_rate is None else float(human_rate)
            rates[source.name] = {"rate": value, "low": math.nan, "high": math.nan}
            behaviour[source.name] = _behaviour(statistics, human.get("behaviour"), None)
            continue
        row = by_label.get(source.name) or {}
        behaviour[source.name] = _behaviour(statistics, row.get("behaviour"), row.get("distances"))
        interval = row.get("interval") or [None, None]
        rates[source.name] = {
            "rate": _float(row.get("rate")),
            "low": _float(interval[0]),
            "high": _float(interval[1]),
        }
    labels = [label for label in panel if label in rates]
    return {
        "job": job.id,
        "window_s": result.get("window_s"),
        "rates": rates,
        "statistics": statistics if any(behaviour.values()) else [],
        "behaviour": behaviour,
        "spearman": spearman(
            [float(panel[label]) for label in labels], [rates[label]["rate"] for label in labels]
        ),
    }


def _float(value: Any) -> float:
    return math.nan if value is None else float(value)


def _behaviour(statistics: list[str], summaries: Any, distances: Any) -> dict[str, dict[str, Any]]:
    """A source's statistics as table cells; empty for a judge result stored without them."""
    if not isinstance(summaries, Mapping):
        return {}
    distances = distances if isinstance(distances, Mapping) else {}
    return {
        name: behaviour_cells(name, summaries[name], distances.get(name))
        for name in statistics
        if isinstance(summaries.get(name), Mapping)
    }
