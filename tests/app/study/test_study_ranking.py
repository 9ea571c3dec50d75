"""The Bradley–Terry ranking of a paired study and a game's leaderboard, on made-up panels.

- The Newton fit is the maximum of its (lightly penalised) likelihood, found independently by
  scipy; over many simulated panels with a planted ordering the fit finds that ordering and
  the bootstrap intervals cover the planted worths most of the time.
- A paired study answered by a panel drawn from planted worths ranks its sources in that order
  (results, ranking.csv), and a game's leaderboard over it and a single study pools an agent's
  two ratios by DerSimonian–Laird as worked here by hand (leaderboard.csv, audit-logged).
"""

from __future__ import annotations

import csv
import io
import math
from typing import Any

import numpy as np
import pytest
from scipy.optimize import minimize
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import AuditLog
from app.settings import Settings
from app.study.ranking import Comparison, bradley_terry, rank_sources
from tests.ranking_support import panel_answers
from tests.study_support import add_clips, add_policy, study_body

PLANTED = {"Human": 0.0, "Alpha": 0.5, "Beta": -0.7, "Gamma": -2.0}
"""Log-worths relative to the humans: Alpha looks more human than the people, Gamma least."""


def penalised_log_likelihood(theta: np.ndarray, wins: np.ndarray) -> float:
    """The likelihood the fit maximises: the comparisons, and one virtual win and loss of
    each source against a fixed worth of 1 (θ = 0)."""
    diff = theta[:, None] - theta[None, :]
    real = float((wins * -np.logaddexp(0, -diff)).sum())
    virtual = float((-np.logaddexp(0, -theta) - np.logaddexp(0, theta)).sum())
    return real + virtual


def test_the_fit_is_the_maximum_scipy_finds() -> None:
    wins = np.array([[0, 7, 9, 3], [2, 0, 5, 1], [1, 4, 0, 0], [6, 8, 12, 0]], dtype=float)
    theta = bradley_terry(wins)
    found = minimize(lambda t: -penalised_log_likelihood(t, wins), np.zeros(4), method="BFGS",
                     options={"gtol": 1e-10})  # fmt: skip
    assert theta == pytest.approx(found.x, abs=1e-5)
    # A source that lost every comparison keeps a finite worth, the lowest.
    wins[2, :] = 0
    theta = bradley_terry(wins)
    assert np.isfinite(theta).all() and theta.argmin() == 2
    # Many stacked matrices are fitted each on its own.
    stacked = bradley_terry(np.stack([wins, wins.T]))
    assert stacked[0] == pytest.approx(theta) and stacked[1] == pytest.approx(bradley_terry(wins.T))
    with pytest.raises(ValueError, match="square"):
        bradley_terry(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="negative"):
        bradley_terry(-np.ones((2, 2)))


def simulated(rng: np.random.Generator, participants: int, items: int) -> list[Comparison]:
    """A paired panel: every participant judges `items` pairs of each machine with a human."""
    comparisons = []
    for person in range(participants):
        for machine in (1, 2, 3):
            theta = list(PLANTED.values())[machine]
            for _ in range(items):
                picked = rng.random() < 1 / (1 + math.exp(-theta))
                comparisons.append(Comparison(person, *((machine, 0) if picked else (0, machine))))
    return comparisons


def test_planted_orderings_are_recovered_and_the_intervals_cover_them() -> None:
    rng = np.random.default_rng(2027)
    truth = np.array(list(PLANTED.values()))
    orders, covered, runs = 0, np.zeros(4), 40
    for run in range(runs):
        ranking = rank_sources(simulated(rng, 30, 4), [0, 1, 2, 3], [0], seed=run, bootstrap=300)
        orders += [row.source for row in ranking] == [1, 0, 2, 3]
        for row in ranking:
            covered[row.source] += row.strength_low <= truth[row.source] <= row.strength_high
        human = next(row for row in ranking if row.source == 0)
        assert human.strength == 0 and human.p_vs_human == 0.5
    # Alpha is 0.5 above the people and 1.2 above Beta (about 2.7 and 6 standard errors).
    assert orders >= 0.85 * runs, orders
    # 95 % intervals: each machine's covers its planted worth in most runs (the prior's pull
    # towards 0 and the percentile bootstrap make them a little less than nominal).
    assert (covered[1:] >= 0.8 * runs).all(), covered


def closed_paired_study(client: Any, engine: Engine, settings: Settings) -> None:
    alpha, beta = add_policy(engine, name="alpha"), add_policy(engine, name="beta")
    body = study_body(alpha, slug="apple-pairs", design="paired", clips_per_source=4,
                      target_participants=None)  # fmt: skip
    body["sources"] = [
        {"label": "Human", "kind": "human", "demos": {"source": "human"}},
        {"label": "Alpha", "kind": "policy", "policy": alpha},
        {"label": "Beta", "kind": "policy", "policy": beta},
        {"label": "Gamma", "kind": "bot", "bot": "optimal"},
    ]
    assert client.post("/api/studies", json=body).status_code == 201
    add_clips(engine, "apple-pairs", settings)
    assert client.post("/api/studies/apple-pairs/open").status_code == 200
    panel_answers(engine, "apple-pairs", PLANTED, participants=30, seed=5)
    assert client.post("/api/studies/apple-pairs/close").status_code == 200


def closed_single_study(client: Any, engine: Engine, settings: Settings) -> None:
    """Alpha (the same policy) and Gamma (the same bot) again, in a single-design study."""
    with make_session_factory(engine)() as session:
        from app.models import Policy

        alpha = session.scalars(select(Policy.id).where(Policy.name == "alpha")).one()
    body = study_body(alpha, slug="apple-single", clips_per_source=4, target_participants=None)
    body["sources"] = [
        {"label": "People", "kind": "human", "demos": {"source": "human"}},
        {"label": "Student", "kind": "policy", "policy": alpha},
        {"label": "Scripted", "kind": "bot", "bot": "optimal"},
    ]
    assert client.post("/api/studies", json=body).status_code == 201
    add_clips(engine, "apple-single", settings)
    assert client.post("/api/studies/apple-single/open").status_code == 200
    rates = {"People": 0.7, "Student": 0.6, "Scripted": 0.2}
    panel_answers(engine, "apple-single", rates, participants=20, seed=6)
    assert client.post("/api/studies/apple-single/close").status_code == 200


def rows_of(client: Any, address: str) -> list[dict[str, str]]:
    response = client.get(address)
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


def dersimonian_laird(effects: list[float], variances: list[float]) -> tuple[float, float]:
    """The pooled effect and τ², by the textbook formulas."""
    y, v = np.array(effects), np.array(variances)
    w = 1 / v
    fixed = (w * y).sum() / w.sum()
    q = (w * (y - fixed) ** 2).sum()
    tau2 = max(0.0, (q - (len(y) - 1)) / (w.sum() - (w * w).sum() / w.sum()))
    star = 1 / (v + tau2)
    return float((star * y).sum() / star.sum()), tau2


def test_a_paired_study_ranks_its_planted_sources_and_the_leaderboard_pools_studies(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    login(client, experimenter_user)
    closed_paired_study(client, migrated_engine, settings)
    ranking = rows_of(client, "/api/studies/apple-pairs/export/ranking.csv")
    assert [row["source_label"] for row in ranking] == ["Alpha", "Human", "Beta", "Gamma"]
    assert [row["rank"] for row in ranking] == ["1", "2", "3", "4"]
    for row in ranking:
        assert float(row["strength_low"]) <= PLANTED[row["source_label"]]
        assert PLANTED[row["source_label"]] <= float(row["strength_high"])
    human = ranking[1]
    assert human["strength"] == "0" and human["p_vs_human"] == "0.5"
    assert int(human["comparisons"]) == 30 * 3 * 4
    # The same answers give the same intervals (the bootstrap is seeded by the study's seed).
    assert rows_of(client, "/api/studies/apple-pairs/export/ranking.csv") == ranking

    closed_single_study(client, migrated_engine, settings)
    assert rows_of(client, "/api/studies/apple-single/export/ranking.csv") == []  # single
    board = rows_of(client, "/api/leaderboard/apple.csv")
    pooled = [row for row in board if row["estimate"] in ("pooled", "single study")]
    assert [row["agent"] for row in pooled] == [
        "alpha (policy 1)",
        "beta (policy 2)",
        "bot optimal",
    ]
    assert [row["rank"] for row in pooled] == ["1", "2", "3"]
    alpha = [row for row in board if row["agent"] == "alpha (policy 1)"]
    assert [row["estimate"] for row in alpha] == ["pooled", "apple-pairs", "apple-single"]
    by_study = {row["estimate"]: row for row in alpha}
    # paired: the odds of being picked, ½ added to each count
    k, n = int(by_study["apple-pairs"]["judged_human"]), int(by_study["apple-pairs"]["n"])
    assert float(by_study["apple-pairs"]["humanness_ratio"]) == pytest.approx(
        (k + 0.5) / (n - k + 0.5), rel=1e-5
    )
    summary = {row["source_label"]: row for row in rows_of(
        client, "/api/studies/apple-single/export/summary.csv")}  # fmt: skip
    k, n = int(summary["Student"]["judged_human"]), int(summary["Student"]["n"])
    kh, nh = int(summary["People"]["judged_human"]), int(summary["People"]["n"])
    single = ((k + 0.5) / (n + 1)) / ((kh + 0.5) / (nh + 1))
    assert float(by_study["apple-single"]["humanness_ratio"]) == pytest.approx(single, rel=1e-5)
    variances = [
        1 / (int(by_study["apple-pairs"]["judged_human"]) + 0.5)
        + 1 / (int(by_study["apple-pairs"]["n"]) - int(by_study["apple-pairs"]["judged_human"])
               + 0.5),
        1 / (k + 0.5) - 1 / (n + 1) + 1 / (kh + 0.5) - 1 / (nh + 1),
    ]  # fmt: skip
    effects = [math.log(float(by_study[name]["humanness_ratio"]))
               for name in ("apple-pairs", "apple-single")]  # fmt: skip
    mean, tau2 = dersimonian_laird(effects, variances)
    assert float(alpha[0]["humanness_ratio"]) == pytest.approx(math.exp(mean), rel=1e-4)
    assert float(alpha[0]["tau2"] or 0) == pytest.approx(tau2, rel=1e-4, abs=1e-6)
    assert alpha[0]["studies"] == "2" and alpha[0]["n"] == str(
        n + int(by_study["apple-pairs"]["n"])
    )

    with make_session_factory(migrated_engine)() as session:
        exported = session.scalars(
            select(AuditLog.target).where(
                AuditLog.action == "export",
                AuditLog.detail["file"].as_string() == "leaderboard-apple.csv",
            )
        ).all()
    assert sorted(exported) == ["apple-pairs", "apple-single"]
    assert client.get("/api/leaderboard/chess.csv").json()["error"]["code"] == "unknown_game"


def test_the_leaderboard_holds_only_the_studies_its_viewer_may_see(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    from fastapi.testclient import TestClient

    from app.models import Role
    from tests.conftest import add_account

    login(client, experimenter_user)
    closed_paired_study(client, migrated_engine, settings)
    assert len(rows_of(client, "/api/leaderboard/apple.csv")) == 3 * 2  # an agent and its study
    other = TestClient(client.app)
    login(other, add_account(migrated_engine, "other@example.org", Role.EXPERIMENTER))
    assert rows_of(other, "/api/leaderboard/apple.csv") == []
    page = other.get("/experimenter/leaderboard/apple")
    assert page.status_code == 200 and "No closed study of apple has judged an agent" in page.text
    assert "apple-pairs" not in page.text and "Alpha" not in page.text
    admin = TestClient(client.app)
    login(admin, add_account(migrated_engine, "admin@example.org", Role.ADMIN))
    assert len(rows_of(admin, "/api/leaderboard/apple.csv")) == 3 * 2
    assert "apple-pairs" in admin.get("/experimenter/leaderboard/apple").text
    with make_session_factory(migrated_engine)() as session:
        views = session.scalars(
            select(AuditLog).where(AuditLog.action == "unblind", AuditLog.target == "apple-pairs")
        ).all()
    assert [entry.detail for entry in views] == [{"view": "leaderboard"}] * 1
    assert other.get("/api/leaderboard/chess.csv").status_code == 404


def test_the_command_line_exports_the_ranking_the_plan_and_the_leaderboard(
    client: Any,
    experimenter_user: Any,
    login: Any,
    migrated_engine: Engine,
    settings: Settings,
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Any,
) -> None:
    from app.cli import main
    from app.study.exports import LEADERBOARD_COLUMNS, PLAN_COLUMNS, RANKING_COLUMNS

    login(client, experimenter_user)
    closed_paired_study(client, migrated_engine, settings)
    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", settings.database_url)
    monkeypatch.setenv("HUMANLIKE_DATA_DIR", str(settings.data_dir))
    for name, columns in (("ranking", RANKING_COLUMNS), ("plan", PLAN_COLUMNS)):
        out = tmp_path / f"{name}.csv"
        assert main(["export", name, "--study", "apple-pairs", "--out", str(out)]) == 0
        text = out.read_bytes().decode()
        assert text == client.get(f"/api/studies/apple-pairs/export/{name}.csv").text
        assert text.splitlines()[0].split(",") == columns
    out = tmp_path / "leaderboard.csv"
    assert main(["export", "leaderboard", "--game", "apple", "--out", str(out)]) == 0
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert list(rows[0]) == LEADERBOARD_COLUMNS
    assert [row["agent"] for row in rows if row["estimate"] == "single study"] == [
        "alpha (policy 1)", "beta (policy 2)", "bot optimal"
    ]  # fmt: skip
