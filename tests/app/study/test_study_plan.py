"""The sample-size planner against statsmodels' power functions and a value worked by hand; the
plan kept with a study from its creation, through its opening, into its plan.csv export."""

from __future__ import annotations

import csv
import io
import math
from typing import Any

import pytest
from sqlalchemy import Engine, select
from statsmodels.stats.power import NormalIndPower
from statsmodels.stats.proportion import proportion_effectsize

from app.db import make_session_factory
from app.models import AuditLog, Study
from app.settings import Settings
from app.study.planning import PlanError, PlanQuery, plan_study
from tests.study_support import add_clips, add_policy, study_body

Z = 1.959963984540054 + 0.8416212335729143  # z(0.975) + z(0.8)


def test_the_hand_worked_plan_of_a_single_study() -> None:
    # 0.5 against 0.3: h = 2·asin(√0.5) − 2·asin(√0.3) = 0.41152; a two-sample test needs
    # n = 2·(2.80164 / 0.41152)² = 92.70 answers per source: 93; at 2 a participant, 47.
    plan = plan_study(PlanQuery(reference_rate=0.5, difference=0.2, clips_per_source=2,
                                judged_sources=4, target_participants=50))  # fmt: skip
    assert plan["effect_size_h"] == pytest.approx(0.411517, abs=1e-6)
    assert 2 * (Z / plan["effect_size_h"]) ** 2 == pytest.approx(92.696, abs=1e-3)
    assert plan["answers_per_source"] == 93 and plan["participants"] == 47
    assert plan["answers_per_participant"] == 8 and plan["answers"] == 47 * 8
    assert plan["test"] == "two-sample" and plan["rates"] == pytest.approx([0.5, 0.3])
    # 50 participants give 100 answers a source: h = 2.80164 / √50 = 0.39621 detected, that is
    # 0.5 − sin²(π/4 − h/2) = 0.1930 below the reference (and the same above, around 0.5).
    detectable = plan["detectable_difference"]
    assert detectable["below"] == pytest.approx(0.5 - math.sin(math.pi / 4 - Z / math.sqrt(50) / 2)
                                                ** 2, abs=1e-4)  # fmt: skip
    assert detectable["below"] == pytest.approx(0.1930, abs=1e-4)
    assert detectable["above"] == pytest.approx(detectable["below"], abs=1e-9)


@pytest.mark.parametrize(
    ("design", "reference", "difference", "items", "target"),
    [
        ("single", 0.5, 0.2, 2, 50),
        ("single", 0.7, 0.15, 3, 120),
        ("single", 0.6, 0.5, 1, 10),
        ("paired", 0.5, 0.2, 2, 80),
        ("paired", 0.5, 0.05, 4, 400),
    ],
)
def test_planned_sizes_equal_statsmodels_power_functions(
    design: str, reference: float, difference: float, items: int, target: int
) -> None:
    query = PlanQuery(design=design, reference_rate=reference, difference=difference,  # type: ignore[arg-type]
                      clips_per_source=4, items_per_source=items, target_participants=target,
                      judged_sources=3, human_sources=1, check_sources=1)  # fmt: skip
    plan = plan_study(query)
    if design == "paired":
        rates, ratio = ((1 - difference) / 2, 0.5), 0.0
    else:
        rates, ratio = (reference, reference - difference), 1.0
    h = abs(proportion_effectsize(*rates))
    needed = NormalIndPower().solve_power(effect_size=h, alpha=0.05, power=0.8, ratio=ratio)
    assert plan["answers_per_source"] == math.ceil(needed)
    assert plan["participants"] == math.ceil(needed / items)
    # Every judged source (only the machines in a paired study), and the check's items.
    count = items // math.gcd(items, 4)
    machines = 2 if design == "paired" else 3
    assert plan["answers_per_participant"] == machines * items + count
    # At the minimum detectable difference the target's answers have exactly 80 % power.
    below = plan["detectable_difference"]["below"]
    shifted = (0.5 - below / 2, 0.5) if design == "paired" else (reference, reference - below)
    power = NormalIndPower().power(abs(proportion_effectsize(*shifted)), nobs1=target * items,
                                   alpha=0.05, ratio=ratio)  # fmt: skip
    assert power == pytest.approx(0.8, abs=1e-4)  # solve_power's root-finding tolerance


def test_a_plan_that_plans_nothing_is_refused_naming_the_field() -> None:
    with pytest.raises(PlanError, match="reference_rate − difference") as refused:
        plan_study(PlanQuery(reference_rate=0.3, difference=0.3))
    assert refused.value.field == "difference"
    with pytest.raises(ValueError, match="human_sources"):
        PlanQuery(judged_sources=1, human_sources=2)


def test_the_planner_endpoint(client: Any, experimenter_user: Any, login: Any) -> None:
    assert client.get("/api/studies/plan").status_code == 401
    login(client, experimenter_user)
    answered = client.get("/api/studies/plan", params={"difference": 0.2, "clips_per_source": 2,
                                                       "target_participants": 50})  # fmt: skip
    assert answered.status_code == 200, answered.text
    assert answered.json()["participants"] == 47
    paired = client.get("/api/studies/plan", params={"design": "paired", "difference": 0.2})
    assert paired.json()["test"] == "one-sample" and paired.json()["reference_rate"] is None
    refused = client.get("/api/studies/plan", params={"reference_rate": 0.2, "difference": 0.3})
    assert refused.status_code == 422
    assert refused.json()["error"]["details"][0]["loc"] == ["query", "difference"]
    bad = client.get("/api/studies/plan", params={"power": 1.5})
    assert bad.status_code == 422 and bad.json()["error"]["details"][0]["loc"][-1] == "power"


def test_the_plan_is_kept_from_creation_through_opening_into_the_export(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    login(client, experimenter_user)
    body = study_body(add_policy(migrated_engine), target_participants=60)
    body["plan"] = {"reference_rate": 0.6, "difference": 0.25, "power": 0.9}
    body["sources"].append(
        {"label": "=Check", "kind": "bot", "bot": "humanlike", "attention": "machine"}
    )
    refused = client.post("/api/studies", json={**body, "plan": {"reference_rate": 0.2,
                                                                  "difference": 0.3}})  # fmt: skip
    assert refused.status_code == 422
    assert refused.json()["error"]["details"][0]["loc"] == ["body", "plan", "difference"]
    assert client.post("/api/studies", json=body).status_code == 201
    planned = client.get("/api/studies/apple-pilot").json()["plan"]
    expected = plan_study(PlanQuery(reference_rate=0.6, difference=0.25, power=0.9,
                                    clips_per_source=2, target_participants=60, judged_sources=3,
                                    human_sources=1, check_sources=1))  # fmt: skip
    assert planned == expected
    assert planned["answers_per_participant"] == 3 * 2 + 1

    add_clips(migrated_engine, "apple-pilot", settings)
    assert client.post("/api/studies/apple-pilot/open").status_code == 200
    assert client.get("/api/studies/apple-pilot").json()["plan"] == expected
    assert client.get("/api/studies/apple-pilot/export/plan.csv").json()["error"]["code"] == (
        "study_open"
    )
    assert client.post("/api/studies/apple-pilot/close").status_code == 200
    with make_session_factory(migrated_engine)() as session:
        stored = session.scalars(select(Study.plan).where(Study.name == "apple-pilot")).one()
    assert stored == expected

    exported = client.get("/api/studies/apple-pilot/export/plan.csv")
    assert exported.status_code == 200
    rows = list(csv.reader(io.StringIO(exported.text)))
    assert rows[0] == ["section", "name", "value"]
    facts = {(section, name): value for section, name, value in rows[1:]}
    assert facts["design", "design"] == "single"
    assert facts["source", "Human"] == "human"
    assert facts["source", "DQN"].startswith("policy; policy ")
    assert facts["source", "'=Check"] == "bot; bot humanlike; attention check, answer machine"
    assert "fails any attention check" in facts["exclusions", "rule"]
    assert facts["size", "target_participants"] == "60"
    assert facts["plan", "participants"] == str(expected["participants"])
    assert facts["plan", "answers"] == str(expected["answers"])
    assert (
        facts["plan", "detectable_difference_below"]
        == f"{expected['detectable_difference']['below']:.6g}"
    )
    assert facts["test", "1"].startswith("the planned comparison")
    assert facts["record", "opened_at"] != ""
    with make_session_factory(migrated_engine)() as session:
        files = [entry.detail.get("file") for entry in session.scalars(
            select(AuditLog).where(AuditLog.action == "export"))]  # fmt: skip
    assert files == ["plan.csv"]


def test_sizes_below_statsmodels_solver_floor_are_the_normal_approximation() -> None:
    from app.study import statistics as st

    # 0 against 1: h = π, ((z₀.₉₇₅ + z₀.₈) / π)² = 0.795 answers (twice that for two samples),
    # below the 2 answers from which statsmodels' solver looks (it answers NaN there).
    assert st.answers_for_power(0.0, 1.0, one_sample=True) == pytest.approx((Z / math.pi) ** 2)
    assert st.answers_for_power(0.0, 1.0) == pytest.approx(2 * (Z / math.pi) ** 2)
    assert st.participants_for_power(0.0, 1.0, 2) == 1
    assert st.answers_for_power(0.5, 0.5) is None and st.answers_for_power(math.nan, 0.5) is None
