"""The pipeline job kinds at tiny budgets: `sweep_alpha` (children submitted once with
`parent_id`, run by the parent when no worker takes them, a stopped parent resumed without
submitting them again, a cancelled parent cancelling them, the CSV and plot), `reproduce` (a
smoke table, its policies registered), and the racer kinds' configs built from the one racer
recipe."""

from __future__ import annotations

import csv
import platform
import threading
from typing import Any

import numpy
import pytest
import torch
from sqlalchemy import Engine, select, update
from sqlalchemy.orm import Session, sessionmaker

from agents.judge import SYNTHETIC
from agents.pipelines.sweep import SWEEP_COLUMNS
from app.db import make_session_factory
from app.jobs.kinds import JobParamsError
from app.jobs.submit import run_job_in_process, submit_job
from app.models import Job, JobStatus, Policy
from app.settings import Settings
from app.tasks import KINDS
from tests.artifact_support import stored_path

pytestmark = pytest.mark.usefixtures("one_torch_thread")
sqlite_only = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)


@pytest.fixture
def fast(settings: Settings) -> Settings:
    return settings.model_copy(
        update={"worker_heartbeat_s": 0.05, "worker_poll_s": 0.05, "device": "cpu"}
    )


@pytest.fixture
def sessions(migrated_engine: Engine) -> sessionmaker[Session]:
    return make_session_factory(migrated_engine)


def submit(sessions: sessionmaker[Session], kind: str, **params: Any) -> int:
    with sessions() as session:
        job_id = submit_job(session, KINDS, kind, params).id
        session.commit()
    return job_id


def run(settings: Settings, sessions: sessionmaker[Session], job_id: int, **options: Any) -> Job:
    return run_job_in_process(settings, KINDS, job_id, session_factory=sessions, **options)


def children(sessions: sessionmaker[Session], parent: int) -> list[Job]:
    with sessions() as session:
        return list(session.scalars(select(Job).where(Job.parent_id == parent).order_by(Job.id)))


@pytest.fixture
def apple_teacher(fast: Settings, sessions: sessionmaker[Session]) -> int:
    recording = submit(sessions, "record_demos", game="apple", bot="humanlike", episodes=2)
    assert run(fast, sessions, recording).status == JobStatus.SUCCEEDED
    teacher = submit(
        sessions,
        "train_dqn",
        game="apple",
        total_steps=256,
        num_envs=4,
        learning_starts=64,
        batch_size=32,
        buffer_size=512,
        log_interval=128,
        hidden_sizes=[16],
    )
    done = run(fast, sessions, teacher)
    assert done.status == JobStatus.SUCCEEDED, done.error
    return int(done.result["policy"])


def sweep(sessions: sessionmaker[Session], teacher: int, epochs: int = 1) -> int:
    return submit(
        sessions,
        "sweep_alpha",
        game="apple",
        alphas=[0.5],
        teacher=teacher,
        demos={"source": "bot"},
        child={"epochs": epochs, "hidden_sizes": [16], "timing_episodes": 0},
        episodes=2,
    )


@sqlite_only
def test_a_sweep_fans_out_once_resumes_and_gathers_its_csv_and_plot(
    fast: Settings, sessions: sessionmaker[Session], apple_teacher: int
) -> None:
    parent = sweep(sessions, apple_teacher)
    stop = threading.Event()
    # Stop the parent as soon as it reports on its children: it goes back to the queue.
    stopped = run(
        fast, sessions, parent, stop=stop, on_progress=lambda r: "children" in r and stop.set()
    )
    assert stopped.status == JobStatus.QUEUED
    first = children(sessions, parent)
    assert [job.kind for job in first] == ["train_student", "train_student"]
    assert sorted(job.params["alpha"] for job in first) == [0.0, 0.5]

    seen: list[dict[str, Any]] = []
    done = run(fast, sessions, parent, on_progress=seen.append)
    assert done.status == JobStatus.SUCCEEDED, done.error
    again = children(sessions, parent)
    assert [job.id for job in again] == [job.id for job in first]  # none submitted twice
    assert all(job.status == JobStatus.SUCCEEDED for job in again)
    assert "found the 2 children of an earlier attempt" in done.log

    result = done.result
    assert result["alphas"] == [0.0, 0.5]
    assert result["children"] == [job.id for job in again]
    assert result["policies"] == [job.result["policy"] for job in again]
    assert result["smallest_alpha_beating_demonstrator"] in (None, 0.0, 0.5)
    assert "judge" not in result and "judge_rate" not in result["students"][0]
    rows = list(csv.DictReader(stored_path(fast, result["csv"]).open()))
    assert list(rows[0]) == list(SWEEP_COLUMNS)
    assert [float(row["alpha"]) for row in rows] == [0.0, 0.5]
    assert all(int(row["episodes"]) == 2 for row in rows)
    assert stored_path(fast, result["plot"]).stat().st_size > 0
    phases = {report["phase"] for report in seen}
    assert {"α = 0", "evaluation"} <= phases
    assert seen[-1]["fraction"] == 1.0
    with sessions() as session:
        for policy in result["policies"]:
            assert session.get_one(Policy, policy).metrics["evaluation"]["episodes"] == 2


@sqlite_only
def test_a_sweep_with_the_judge_adds_its_rates_distances_and_recommended_alpha(
    fast: Settings, sessions: sessionmaker[Session], apple_teacher: int
) -> None:
    parent = submit(
        sessions,
        "sweep_alpha",
        game="apple",
        alphas=[0.5],
        teacher=apple_teacher,
        demos={"source": "bot"},
        child={"epochs": 1, "hidden_sizes": [16], "timing_episodes": 0},
        episodes=2,
        judge=True,
        judge_episodes=2,
        judge_window_s=10,
        judge_bootstrap=10,
    )
    done = run(fast, sessions, parent)
    assert done.status == JobStatus.SUCCEEDED, done.error
    result = done.result
    judged = result["judge"]
    assert [row["alpha"] for row in judged["rows"]] == [0.0, 0.5]
    assert judged["window_s"] == 10 and judged["episodes"] == 2
    # Every judged source's held-out human rate, the synthetic machines' too (docs/judge.md).
    assert set(judged["human_rate"]) == {"α = 0", "α = 0.5", "teacher", *SYNTHETIC}
    for row, student in zip(judged["rows"], result["students"], strict=True):
        assert 0 <= row["judge_low"] <= row["judge_rate"] <= row["judge_high"] <= 1
        assert 0 <= row["pairwise"] <= 1
        assert row["average"] == pytest.approx(student["average"])
        assert student["judge_rate"] == row["judge_rate"]
        assert row["w_diagonal_share"] is not None and row["w_diagonal_share"] >= 0
    assert 0 <= judged["teacher"]["judge_rate"] <= 1
    # The recommendation: the most human-judged student among those beating the demonstrator.
    beating = [r for r in judged["rows"] if r["average"] > result["demonstrator"]["average"]]
    if beating:
        best = max(r["judge_rate"] for r in beating)
        chosen = next(r for r in beating if r["alpha"] == judged["recommended_alpha"])
        assert chosen["judge_rate"] == best
    else:
        assert judged["recommended_alpha"] is None
    rows = list(csv.DictReader(stored_path(fast, result["csv"]).open()))
    assert list(rows[0])[: len(SWEEP_COLUMNS)] == list(SWEEP_COLUMNS)
    assert {"judge_rate", "judge_low", "judge_high", "pairwise", "w_reaction_s"} <= set(rows[0])
    assert float(rows[1]["judge_rate"]) == pytest.approx(judged["rows"][1]["judge_rate"])


@sqlite_only
def test_cancelling_a_sweep_cancels_its_children(
    fast: Settings, sessions: sessionmaker[Session], apple_teacher: int
) -> None:
    parent = sweep(sessions, apple_teacher, epochs=10_000)

    def cancel_once_running(report: dict[str, Any]) -> None:
        if any(child["status"] == "running" for child in report.get("children", [])):
            with sessions() as session:
                session.execute(update(Job).where(Job.id == parent).values(cancel_requested=True))
                session.commit()

    finished: list[Job] = []
    runner = threading.Thread(
        target=lambda: finished.append(run(fast, sessions, parent, on_progress=cancel_once_running))
    )
    runner.start()
    runner.join(60)
    assert not runner.is_alive()
    assert finished[0].status == JobStatus.CANCELLED
    assert {job.status for job in children(sessions, parent)} == {JobStatus.CANCELLED}


@sqlite_only
def test_sweep_parameters_are_checked_at_submission(
    sessions: sessionmaker[Session], apple_teacher: int
) -> None:
    with pytest.raises(JobParamsError) as error:
        submit(
            sessions, "sweep_alpha", teacher=apple_teacher, alphas=[1.5], demos={"source": "bot"}
        )
    assert error.value.problems[0][0] == "alphas"
    with pytest.raises(JobParamsError) as error:
        submit(
            sessions,
            "sweep_alpha",
            teacher=apple_teacher,
            demos={"source": "bot"},
            child={"epochs": 0},
        )
    assert error.value.problems[0][0] == "child.epochs"
    with pytest.raises(JobParamsError) as error:
        submit(sessions, "sweep_alpha", teacher=apple_teacher, child={"alpha": 1})
    assert error.value.problems[0][0] == "child"


@sqlite_only
def test_a_smoke_reproduction_gives_the_table_and_registers_its_policies(
    fast: Settings, sessions: sessionmaker[Session]
) -> None:
    job_id = submit(
        sessions,
        "reproduce",
        game="apple",
        smoke=True,
        teacher_steps=1_000,
        demo_steps=300,
        episodes=2,
        alphas=[0.9],
        teacher_eval_every=500,
    )
    seen: list[dict[str, Any]] = []
    done = run(fast, sessions, job_id, on_progress=seen.append)
    assert done.status == JobStatus.SUCCEEDED, done.error
    result = done.result
    assert [row["agent"] for row in result["agents"]][:3] == ["demonstrator", "teacher", "bc"]
    assert all(row["episodes"] == 2 for row in result["agents"])
    assert [check["name"] for check in result["checks"]] == [
        "teacher_above_hybrid",
        "hybrid_above_demonstrator",
        "bc_near_demonstrator",
    ]
    assert [student["alpha"] for student in result["students"]] == [0.0, 0.9]
    # The smoke teacher logs once, at its end: its one checkpoint was scored there.
    [(steps, score)] = result["teacher_evaluations"]
    assert steps >= 1_000 and isinstance(score, float)
    with sessions() as session:
        teacher = session.get_one(Policy, result["teacher"])
        assert (teacher.algorithm, teacher.job_id) == ("dqn", job_id)
        for student in result["students"]:
            row = session.get_one(Policy, student["policy"])
            assert row.teacher_id == teacher.id and row.alpha == student["alpha"]
    assert stored_path(fast, result["csv"]).is_file()
    assert stored_path(fast, result["plot"]).is_file()
    # The result names the install it was computed with.
    assert result["software"]["torch"] == torch.__version__
    assert result["software"]["numpy"] == numpy.__version__
    assert result["software"]["python"] == platform.python_version()
    phases = [report["phase"] for report in seen]
    assert phases[0] == "teacher" and "evaluation" in phases and "α = 0.9" in phases
    fractions = [report["fraction"] for report in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0


@sqlite_only
def test_reproduce_parameters_fit_the_game(sessions: sessionmaker[Session]) -> None:
    with pytest.raises(JobParamsError) as error:
        submit(sessions, "reproduce", game="apple", gail_steps=10)
    assert error.value.problems[0][0] == "gail_steps"
    with pytest.raises(JobParamsError) as error:
        submit(sessions, "reproduce", game="racer", alphas=[0, 1])
    assert error.value.problems[0][0] == "alphas"


def test_the_racer_kinds_and_the_reproduction_share_one_recipe() -> None:
    from agents.pipelines.racer_recipe import RacerRecipe, smoke_recipe
    from app.tasks.reproduce import ReproduceParams, racer_recipe
    from app.tasks.training import TrainDDPGParams, TrainGAILParams, ddpg_recipe, gail_recipe

    recipe = RacerRecipe(ddpg_compile=False, device="cpu")
    assert ddpg_recipe(TrainDDPGParams(), "cpu").ddpg_config() == recipe.ddpg_config()
    for alpha in (0.0, 0.5):
        params = TrainGAILParams(alpha=alpha, teacher=1 if alpha else None)
        assert gail_recipe(params, "cpu").gail_config(alpha) == recipe.gail_config(alpha)
    assert racer_recipe(ReproduceParams(game="racer"), "cpu") == recipe
    smoke = racer_recipe(ReproduceParams(game="racer", smoke=True, episodes=3), "cpu")
    assert smoke.eval_episodes == 3 and smoke.ddpg_steps == smoke_recipe().ddpg_steps
    kept_last = racer_recipe(ReproduceParams(game="racer", teacher_eval_every=0), "cpu")
    assert recipe.ddpg_eval_every > 0 and kept_last.ddpg_eval_every == 0
    timed = racer_recipe(ReproduceParams(game="racer", timing="previous_action"), "cpu")
    assert recipe.gail_timing == "markov" and timed.gail_timing == "previous_action"
    assert timed.gail_config(0.5).timing == "previous_action"
    # Each game takes only its own students' designs.
    with pytest.raises(ValueError, match="racer students' timing is one of markov"):
        ReproduceParams(game="racer", timing="hold")
    with pytest.raises(ValueError, match="apple students' timing is one of"):
        ReproduceParams(game="apple", timing="previous_action")


def test_the_discrete_teacher_can_be_chosen_among_its_checkpoints() -> None:
    from agents.pipelines.discrete import APPLE
    from app.tasks.reproduce import ReproduceParams, discrete_recipe

    assert discrete_recipe(ReproduceParams(game="apple"), "cpu").dqn.eval_every == 0
    chosen = discrete_recipe(ReproduceParams(game="gopher", teacher_eval_every=100_000), "cpu")
    assert chosen.dqn.eval_every == 100_000 and APPLE.dqn.eval_every == 0

    def extensions(game: str, **params: Any) -> tuple[bool, int, float]:
        dqn = discrete_recipe(ReproduceParams(game=game, **params), "cpu").dqn
        return dqn.double_q, dqn.n_step, dqn.reward_scale

    on = {"teacher_double_q": True, "teacher_n_step": 3, "teacher_reward_scale": 0.01}
    off = {"teacher_double_q": False, "teacher_n_step": 1, "teacher_reward_scale": 1}
    # Apple's recipe is plain DQN, Gopher's has the extensions on; a job can turn either way.
    assert extensions("apple") == extensions("gopher", **off) == (False, 1, 1.0)
    assert extensions("gopher") == extensions("apple", **on) == (True, 3, 0.01)
    with pytest.raises(ValueError, match="teacher_double_q is not a setting of the racer"):
        ReproduceParams(game="racer", teacher_double_q=True)
    for name, value in (("teacher_n_step", 3), ("teacher_reward_scale", 0.5)):
        with pytest.raises(ValueError, match=f"{name} is not a setting of the racer"):
            ReproduceParams(game="racer", **{name: value})
    for name, value in (("teacher_n_step", 0), ("teacher_reward_scale", 0.0)):
        with pytest.raises(ValueError, match=name):
            ReproduceParams(game="gopher", **{name: value})


def test_train_dqn_starts_from_the_recipe_teacher_and_takes_the_extensions() -> None:
    import dataclasses

    from agents.pipelines.discrete import GOPHER
    from app.tasks.training import TrainDQNParams, dqn_config

    plain = dqn_config(TrainDQNParams(game="gopher"), "cpu")
    assert plain == dataclasses.replace(GOPHER.dqn, device="cpu")
    assert plain.env_kwargs == {"max_episode_steps": GOPHER.eval_env_kwargs["max_episode_steps"]}
    extended = dqn_config(
        TrainDQNParams(game="gopher", double_q=True, n_step=3, reward_scale=0.01, seed=2), "cpu"
    )
    assert (extended.double_q, extended.n_step, extended.reward_scale) == (True, 3, 0.01)
    assert extended.seed == 2 and extended.total_steps == GOPHER.dqn.total_steps
    for name in ("n_step", "reward_scale"):
        with pytest.raises(ValueError, match=name):
            TrainDQNParams(game="gopher", **{name: 0})
