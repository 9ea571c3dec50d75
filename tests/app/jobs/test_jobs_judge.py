"""The `judge` job kind end to end through `humanlike jobs run` on tiny Apple data: recorded
`humanlike` bot episodes stand in for people; a tiny policy, both bots and a recorded
selection are the sources; the result's rates, intervals, pairwise rates and distances, the
CSV, the frozen selections and the parameter checks."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from sqlalchemy import Engine

from agents.behaviour import behaviour, statistics_of
from agents.demonstrations import record_bot
from agents.judge import SYNTHETIC
from app.db import make_session_factory
from app.models import Job
from app.tasks.common import jsonable
from app.tasks.evaluation import env_kwargs
from games import GAMES
from tests.jobs_support import jobs_run

pytestmark = [
    pytest.mark.parametrize("db_url", ["sqlite"], indirect=True),
    pytest.mark.usefixtures("one_torch_thread"),
]


def test_the_judge_kind_scores_policies_bots_and_selections_against_human_demos(
    configured: Engine, capsys: pytest.CaptureFixture[str]
) -> None:
    status, humans = jobs_run(
        capsys, "record_demos", game="apple", bot="humanlike", episodes=4, seed=0
    )
    assert status == 0, humans
    status, optimal = jobs_run(
        capsys, "record_demos", game="apple", bot="optimal", episodes=2, seed=50
    )
    assert status == 0, optimal
    status, trained = jobs_run(
        capsys, "train_student", game="apple", demos__bot="humanlike", epochs=1,
        hidden_sizes=[8], name="bc", timing_episodes=0,
    )  # fmt: skip
    assert status == 0, trained
    policy = trained["policy"]

    status, result = jobs_run(
        capsys,
        "judge",
        game="apple",
        demos__source="bot",
        demos__bot="humanlike",
        policies=[policy],
        bots=["optimal", "humanlike"],
        selections={"recorded optimal": {"source": "bot", "bot": "optimal"}},
        episodes=2,
        window_s=10,
        bootstrap=20,
        seed=200,
    )
    assert status == 0, result
    labels = [f"policy {policy}", "bot optimal", "bot humanlike", "recorded optimal"]
    assert [row["source"] for row in result["sources"]] == labels
    assert [row["kind"] for row in result["sources"]] == ["policy", "bot", "bot", "demos"]
    assert result["window_s"] == 10 and result["human"]["episodes"] == 4
    statistics = result["statistics"]
    assert "reaction_s" in statistics and "diagonal_share" in statistics
    for row in result["sources"]:
        # 30 s episodes: three 10 s windows each.
        assert row["episodes"] == 2 and row["windows"] == 6
        assert 0 <= row["interval"][0] <= row["rate"] <= row["interval"][1] <= 1
        assert 0 <= row["pairwise"] <= 1 and 0 <= row["human_rate"] <= 1
        assert set(row["trained_against"]) == set(labels) - {row["source"]} | set(SYNTHETIC)
        assert set(row["distances"]) == set(statistics)
        share = row["distances"]["diagonal_share"]
        assert share["wasserstein"] >= 0 and 0 <= share["jensen_shannon"] <= 1
    assert result["sources"][0]["policy"] == policy and result["sources"][1]["bot"] == "optimal"
    assert [row["source"] for row in result["synthetic"]] == list(SYNTHETIC)
    # A `humanlike` bot episode is judged against humanlike stand-ins, the optimal player
    # against them too: its diagonals are its own (it moves 8-way and straight at the apple).
    rows = {row["source"]: row for row in result["sources"]}
    assert (
        rows["bot optimal"]["distances"]["diagonal_share"]["wasserstein"]
        > rows["bot humanlike"]["distances"]["diagonal_share"]["wasserstein"]
    )

    for row in result["sources"]:
        # The held-out balanced accuracy: machine windows judged machine, human ones human.
        assert row["accuracy"] == pytest.approx((1 - row["rate"] + row["human_rate"]) / 2)
        low, high = row["accuracy_interval"]
        assert 0 <= low <= high <= 1
    # Each source's behaviour distributions are those of its own episodes: the optimal bot's
    # rollout, repeated here on the job's seed, gives the same summaries.
    optimal_rollout = record_bot(GAMES["apple"], "optimal", num_episodes=2, seed=200,
                                 env_kwargs=env_kwargs("apple"))  # fmt: skip
    expected = {name: d.summary() for name, d in behaviour(optimal_rollout).items()}
    assert rows["bot optimal"]["behaviour"] == jsonable(expected)
    assert set(result["human"]["behaviour"]) == set(statistics)
    human_reaction = result["human"]["behaviour"]["reaction_s"]
    assert human_reaction["episodes"] == 4 and human_reaction["values"] > 0
    assert sum(human_reaction["histogram"]["counts"]) == human_reaction["values"]
    assert rows["bot optimal"]["behaviour"]["reaction_s"]["q50"] < human_reaction["q50"]

    behaviour_table = list(csv.DictReader(Path(result["behaviour_csv_file"]).open()))
    assert result["behaviour_csv"] == f"judge/job-{job_id(configured, 'judge')}/apple-behaviour.csv"
    assert [(row["source"], row["statistic"]) for row in behaviour_table] == [
        (source, name) for source in ["human", *labels] for name in statistics
    ]
    cells = {(row["source"], row["statistic"]): row for row in behaviour_table}
    assert cells["human", "reaction_s"]["wasserstein"] == ""
    optimal_reaction = cells["bot optimal", "reaction_s"]
    assert float(optimal_reaction["q50"]) == pytest.approx(expected["reaction_s"]["q50"])
    assert float(optimal_reaction["wasserstein"]) == pytest.approx(
        rows["bot optimal"]["distances"]["reaction_s"]["wasserstein"]
    )

    table = list(csv.DictReader(Path(result["csv_file"]).open()))
    assert result["csv"] == f"judge/job-{job_id(configured, 'judge')}/apple-judge.csv"
    assert [row["source"] for row in table] == labels
    assert float(table[0]["rate"]) == pytest.approx(result["sources"][0]["rate"])
    assert {f"w_{name}" for name in statistics} <= set(table[0])

    with make_session_factory(configured)() as session:
        job = session.get_one(Job, job_id(configured, "judge"))
        frozen = job.params["selections"]["recorded optimal"]["episodes"]
        assert sorted(frozen) == sorted(optimal["episode_ids"])
        assert sorted(job.demo_episode_ids) == sorted(humans["episode_ids"])


def job_id(engine: Engine, kind: str) -> int:
    from sqlalchemy import select

    with make_session_factory(engine)() as session:
        return int(session.scalars(select(Job.id).where(Job.kind == kind)).one())


def test_judge_parameters_are_checked_at_submission(
    configured: Engine, capsys: pytest.CaptureFixture[str]
) -> None:
    status, _ = jobs_run(capsys, "record_demos", game="apple", bot="humanlike", episodes=2)
    assert status == 0
    for params, field in (
        ({"bots": ["optimal"], "synthetic": False}, "policies"),  # one source, no synthetic
        ({}, "policies"),  # no source at all
        ({"bots": ["optimal", "nobody"]}, "bots"),
        ({"bots": ["optimal"], "policies": [99]}, "policies"),
        ({"bots": ["optimal"], "selections": {"x": {"source": "policy"}}}, "selections.x"),
        ({"bots": ["optimal"], "selections": {"human": {"source": "bot"}}}, "selections"),
        ({"study": "no-such-study"}, "study"),
    ):
        status, error = jobs_run(capsys, "judge", demos__source="bot", **params)
        assert status == 2, (params, error)
        assert f"{field}:" in error, (params, error)


def test_the_judge_kind_judges_racer_drivers_by_their_driving(
    configured: Engine, capsys: pytest.CaptureFixture[str]
) -> None:
    """The racer through the judge: the `humanlike` driver's recorded episodes stand in for
    people; both drivers are rolled out and judged in 10 s windows of 60 s episodes."""
    status, humans = jobs_run(
        capsys, "record_demos", game="racer", bot="humanlike", episodes=2, seed=0
    )
    assert status == 0, humans
    status, result = jobs_run(
        capsys, "judge", game="racer", demos__source="bot", demos__bot="humanlike",
        bots=["humanlike", "fast"], episodes=2, window_s=10, bootstrap=20, seed=300,
    )  # fmt: skip
    assert status == 0, result
    assert result["statistics"] == [statistic.name for statistic in statistics_of("racer")]
    rows = {row["source"]: row for row in result["sources"]}
    assert set(rows) == {"bot humanlike", "bot fast"}
    for row in rows.values():
        assert row["episodes"] == 2 and row["windows"] == 12  # six 10 s windows per episode
        assert 0 <= row["interval"][0] <= row["rate"] <= row["interval"][1] <= 1
        assert set(row["behaviour"]) == set(result["statistics"])
        for name in ("steering_jerk", "steering_side_changes_per_s", "speed_on_straights_mps"):
            assert row["distances"][name]["wasserstein"] >= 0, (row["source"], name)
    # The fast driver drives at its full speed, the humanlike one at 75–90 % of it, and
    # reacts without delay: its straights are faster and it stands further from people.
    human = result["human"]["behaviour"]
    fast, like = rows["bot fast"]["behaviour"], rows["bot humanlike"]["behaviour"]
    assert fast["speed_on_straights_mps"]["q50"] > like["speed_on_straights_mps"]["q50"]
    assert fast["speed_on_straights_mps"]["q50"] > human["speed_on_straights_mps"]["q50"]
    fast_w = rows["bot fast"]["distances"]["speed_on_straights_mps"]["wasserstein"]
    like_w = rows["bot humanlike"]["distances"]["speed_on_straights_mps"]["wasserstein"]
    assert fast_w > like_w


def test_the_judge_kind_judges_gopher_at_the_agent_rate(
    configured: Engine, capsys: pytest.CaptureFixture[str]
) -> None:
    """Gopher through the judge: the heuristic bot recorded on the play env (60 steps/s) stands
    in for people and is also a recorded source; the same bot rolled out on the agent env (frame
    skip 4) is the other. Everything is judged in agent steps, 15 per second, so the same player
    measures the same in seconds whichever env it played."""
    status, humans = jobs_run(
        capsys, "record_demos", game="gopher", bot="heuristic", episodes=2, seed=0
    )
    assert status == 0, humans
    status, recorded = jobs_run(
        capsys, "record_demos", game="gopher", bot="heuristic", episodes=2, seed=40
    )
    assert status == 0, recorded
    status, result = jobs_run(
        capsys, "judge", game="gopher", demos__episodes=humans["episode_ids"],
        demos__source="bot", bots=["heuristic"],
        selections={"recorded": {"source": "bot", "episodes": recorded["episode_ids"]}},
        episodes=2, window_s=5, bootstrap=20, seed=500,
    )  # fmt: skip
    assert status == 0, result
    assert result["statistics"] == [statistic.name for statistic in statistics_of("gopher")]
    rows = {row["source"]: row for row in result["sources"]}
    assert set(rows) == {"bot heuristic", "recorded"}
    for row in rows.values():
        assert row["episodes"] == 2 and row["windows"] >= 2
        assert 0 <= row["interval"][0] <= row["rate"] <= row["interval"][1] <= 1
        assert row["behaviour"]["fire_per_s"]["values"] == 2
    # Read at one rate, the bot's fire presses and walking runs per second agree between the
    # agent-env rollout and the play-env recording (read at 60/s, the rollout's would be 4 ×).
    rollout, played = rows["bot heuristic"]["behaviour"], rows["recorded"]["behaviour"]
    for name in ("fire_per_s", "run_length_s"):
        assert 0.5 < rollout[name]["q50"] / played[name]["q50"] < 2, (name, rollout, played)
    human = result["human"]["behaviour"]
    assert 0.5 < human["fire_per_s"]["q50"] / played["fire_per_s"]["q50"] < 2
