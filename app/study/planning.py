"""A study's sample size planned before it opens, and the preregistration-style summary kept.

- `PlanInputs`: what the experimenter plans to detect (the study file's `plan`, the new-study
  form's planner): a difference in judged-human rate between two sources, at a power and α.
- `plan_study(...)`: the plan of a study of that design and size: the answers each of the two
  sources needs, the participants who give them, every answer those participants give (checks
  included), and the minimum detectable difference for `target_participants`.
  - single design: two sources' judged-human rates, the reference (the humans' clips, say) and
    the reference minus the difference, told apart by a two-sided two-sample test of
    proportions on Cohen's h (statsmodels' `NormalIndPower`, `ratio=1`), each source's answers
    a sample;
  - paired design: a pair's two sources share one answer, so their rates are p and 1 − p and a
    difference d is a machine picked as the human at p = (1 − d) / 2; the matching test is the
    one the results give, the machine's pick rate against 0.5 (one sample, `ratio=0`).
  Both treat a participant's answers as independent of each other (the results' tests do too).
- `check_pool(per_source, clips_per_source)`: how the attention checks are drawn (the number
  of items each check source gives a participant and the pool of clips they rotate over); the
  order (`app.study.order.check_draw`) and the plan's answer count both use it.
- `preregistration(study)`: the summary an opened study keeps and exports (plan.csv): sources,
  design, exclusions, planned size and the tests, with the plan stored when it was created.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.models import Study
from app.study import statistics as st


class PlanInputs(BaseModel):
    """The difference a study is planned to detect (`plan` in the study file)."""

    model_config = ConfigDict(extra="forbid")

    reference_rate: float = Field(default=0.5, gt=0, lt=1)
    """Single design: the judged-human rate expected of the reference source (the humans'
    clips); the other source's is this minus `difference`. Not used by a paired study."""
    difference: float = Field(default=0.2, gt=0, lt=1)
    """The difference in judged-human rate between the two sources to detect."""
    power: float = Field(default=0.8, gt=0, lt=1)
    alpha: float = Field(default=0.05, gt=0, lt=1)


class PlanQuery(PlanInputs):
    """The planner's question (`GET /api/studies/plan`): the inputs and the study's shape."""

    design: Literal["single", "paired"] = "single"
    clips_per_source: int = Field(default=2, ge=1, le=100)
    items_per_source: int | None = Field(default=None, ge=1, le=100)
    target_participants: int | None = Field(default=None, ge=1, le=100_000)
    judged_sources: int = Field(default=2, ge=1, le=20)
    """Sources whose clips are judged (attention checks not counted), humans included."""
    human_sources: int = Field(default=1, ge=0, le=20)
    check_sources: int = Field(default=0, ge=0, le=20)

    @model_validator(mode="after")
    def _shape(self) -> PlanQuery:
        if self.human_sources > self.judged_sources:
            raise ValueError("human_sources may be at most judged_sources.")
        if self.items_per_source is not None and self.items_per_source > self.clips_per_source:
            raise ValueError("items_per_source may be at most clips_per_source.")
        return self


class PlanError(ValueError):
    """Inputs that plan nothing (a compared rate outside 0…1), with the field to blame."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def check_pool(per_source: int, clips_per_source: int) -> tuple[int, int]:
    """Each attention-check source gives every participant `count` items, rotated over its
    first `pool` clips: count / pool is the share of a judged source's clips a participant sees
    (items_per_source / clips_per_source in lowest terms; `app.study.order.check_draw`
    says why)."""
    shown = max(1, min(per_source, clips_per_source))
    common = math.gcd(shown, clips_per_source)
    return shown // common, clips_per_source // common


def _compared(design: str, inputs: PlanInputs) -> tuple[float, float, bool]:
    """The two rates the planned test tells apart, and whether it is a one-sample test."""
    if design == "paired":
        return (1 - inputs.difference) / 2, 0.5, True
    compared = inputs.reference_rate - inputs.difference
    if compared <= 0:
        raise PlanError(
            "difference",
            f"reference_rate − difference is {compared:.3g}: the compared source's rate must be "
            "above 0 (a smaller difference, or a higher reference rate)",
        )
    return inputs.reference_rate, compared, False


def _detectable(design: str, inputs: PlanInputs, answers: int) -> dict[str, float | None]:
    """The smallest differences `answers` per source detect, below and above the reference
    (paired: the same either way)."""
    h = st.detectable_h(answers, inputs.power, inputs.alpha, one_sample=design == "paired")
    if design == "paired":
        picked = math.sin(math.pi / 4 - h / 2) ** 2 if h < math.pi / 2 else 0.0
        difference = 1 - 2 * picked
        return {"below": difference, "above": difference}
    angle = math.asin(math.sqrt(inputs.reference_rate))
    below = angle - h / 2
    above = angle + h / 2
    return {
        "below": inputs.reference_rate - math.sin(below) ** 2 if below > 0 else None,
        "above": math.sin(above) ** 2 - inputs.reference_rate if above < math.pi / 2 else None,
    }


TESTS = {
    "single": [
        "the planned comparison: two sources' judged-human rates, two-sided two-sample test of "
        "proportions on Cohen's h (normal approximation)",
        "each source's judged-human rate with its Wilson 95 % interval",
        "each machine source against 0.5 and against the human clips' rate: exact two-sided "
        "binomial tests",
        "per participant: d′ and c (yes/no, log-linear corrected)",
        "agreement: Fleiss' κ over clips",
    ],
    "paired": [
        "the planned comparison: each machine source's rate of being picked as the human "
        "against 0.5, two-sided (one-sample test on Cohen's h; reported as an exact binomial "
        "test)",
        "each source's rate with its Wilson 95 % interval",
        "the sources ranked by Bradley–Terry worth, with 95 % intervals by a bootstrap over "
        "participants",
        "per participant: 2AFC d′ and c (log-linear corrected)",
        "agreement: Fleiss' κ over machine clips",
    ],
}
EXCLUSIONS = (
    "a participant who fails any attention check is excluded from every figure (listed with "
    "the reason); attention-check items are never counted"
)


def plan_study(query: PlanQuery) -> dict[str, Any]:
    """The plan (JSON) of a study shaped as `query`: `PlanError` when the inputs plan
    nothing."""
    per_source = query.items_per_source or query.clips_per_source
    p1, p2, one_sample = _compared(query.design, query)
    answers = st.answers_for_power(p1, p2, query.power, query.alpha, one_sample)
    if answers is None:
        raise PlanError("difference", "the two rates are equal: there is no difference to detect")
    per_source_needed = math.ceil(answers)
    participants = st.participants_for_power(p1, p2, per_source, query.power, query.alpha,
                                             one_sample)  # fmt: skip
    assert participants is not None
    asked = query.judged_sources - (query.human_sources if query.design == "paired" else 0)
    count, _ = check_pool(per_source, query.clips_per_source)
    per_participant = asked * per_source + query.check_sources * count
    target = query.target_participants
    return {
        "design": query.design,
        "reference_rate": query.reference_rate if query.design == "single" else None,
        "difference": query.difference,
        "rates": [p1, p2],
        "effect_size_h": abs(2 * math.asin(math.sqrt(p1)) - 2 * math.asin(math.sqrt(p2))),
        "power": query.power,
        "alpha": query.alpha,
        "test": "one-sample" if one_sample else "two-sample",
        "items_per_source": per_source,
        "answers_per_source": per_source_needed,
        "participants": participants,
        "answers_per_participant": per_participant,
        "answers": participants * per_participant,
        "target_participants": target,
        "detectable_difference": None
        if target is None
        else _detectable(query.design, query, target * per_source),
    }


def study_query(study: Study, inputs: PlanInputs | None) -> PlanQuery:
    """The planner's question for a study (its design, sizes and sources)."""
    judged = [source for source in study.sources if source.attention_answer is None]
    return PlanQuery(
        **(inputs or PlanInputs()).model_dump(),
        design="paired" if study.design == "paired" else "single",
        clips_per_source=study.clips_per_source,
        items_per_source=(study.config or {}).get("items_per_source"),
        target_participants=study.target_participants,
        judged_sources=len(judged),
        human_sources=sum(1 for source in judged if source.source.value == "human"),
        check_sources=len(study.sources) - len(judged),
    )


def preregistration(study: Study) -> dict[str, Any]:
    """What the study planned, as a preregistration states it: its sources, design, exclusions,
    planned size and tests, with the plan it was created with (None for a study made before
    plans were kept)."""
    return {
        "study": study.name,
        "title": study.title,
        "game": study.game,
        "design": study.design,
        "question": (study.config or {}).get("question"),
        "clip_seconds": study.clip_seconds,
        "clips_per_source": study.clips_per_source,
        "items_per_source": (study.config or {}).get("items_per_source") or study.clips_per_source,
        "target_participants": study.target_participants,
        "sources": [
            {
                "label": source.name,
                "kind": source.source.value,
                "policy": source.policy_id,
                "bot": source.bot_name,
                "attention": source.attention_answer,
            }
            for source in study.sources
        ],
        "exclusions": EXCLUSIONS,
        "tests": TESTS["paired" if study.design == "paired" else "single"],
        "plan": study.plan,
        "created_at": study.created_at.isoformat() if study.created_at else None,
        "opened_at": study.opened_at.isoformat() if study.opened_at else None,
    }
