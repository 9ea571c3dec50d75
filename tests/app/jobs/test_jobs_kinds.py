"""Every job kind end to end through `humanlike jobs run` at tiny budgets (the real command
line, in this process and once as a subprocess: the last stdout line is the JSON result, exit
0 / 1 / 2), a stopped training resumed from its checkpoint to the same policy, and policies
imported and exported."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
import torch
from sqlalchemy import Engine

from app.cli import main
from app.db import make_session_factory
from app.jobs.submit import run_job_in_process, submit_job
from app.models import Job, JobStatus, Policy
from app.settings import Settings, get_settings
from app.tasks import KINDS
from tests.artifact_support import is_stored, stored_path
from tests.conftest import PROJECT_ROOT
from tests.jobs_support import jobs_run

pytestmark = [
    pytest.mark.parametrize("db_url", ["sqlite"], indirect=True),
    pytest.mark.usefixtures("one_torch_thread"),
]


def cli_json(capsys: pytest.CaptureFixture[str], *argv: str) -> Any:
    assert main(list(argv)) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def state_dicts_equal(first: Path, second: Path) -> bool:
    a = torch.load(first, weights_only=True)["state_dict"]
    b = torch.load(second, weights_only=True)["state_dict"]
    return a.keys() == b.keys() and all(torch.equal(a[name], b[name]) for name in a)


def test_discrete_kinds_record_train_evaluate_export_and_policies_round_trip(
    configured: Engine, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    status, recorded = jobs_run(capsys, "record_demos", game="apple", bot="humanlike", episodes=2)
    assert status == 0 and recorded["episodes"] == 2 and len(recorded["episode_ids"]) == 2

    status, student = jobs_run(
        capsys, "train_student", game="apple", demos__source="bot", epochs=2, name="bc",
        timing_episodes=1,
    )  # fmt: skip
    assert status == 0, student
    assert student["name"] == "bc" and student["alpha"] == 0.0 and student["epochs"] == 2
    # The default student is timed; `timing=markov` keeps the paper's.
    assert student["timing"] == "hold"
    bc = student["policy"]
    # The student's timing beside its demonstrators': one rollout against the two bot episodes.
    timing = student["timing_histograms"]
    assert timing["episodes"] == 1 and timing["seed"] == 20_000
    assert set(timing["statistics"]) == {"hold_s", "reaction_s", "action_changes_per_s"}
    for entry in timing["statistics"].values():
        for side, episodes in (("policy", 1), ("demonstrators", 2)):
            assert entry[side]["episodes"] == episodes and entry[side]["values"] > 0, entry
            assert sum(entry[side]["counts"]) == entry[side]["values"], entry
            assert len(entry[side]["counts"]) == len(entry["edges"]) - 1 == 20
            assert entry["edges"][0] <= entry[side]["median"], entry

    status, teacher = jobs_run(
        capsys,
        "train_dqn",
        game="apple",
        total_steps=512,
        num_envs=4,
        learning_starts=128,
        batch_size=32,
        buffer_size=1_000,
        log_interval=128,
    )
    assert status == 0 and isinstance(teacher["policy"], int) and teacher["env_steps"] >= 512
    assert "timing_histograms" not in teacher  # a teacher has no demonstrators to compare with

    status, hybrid = jobs_run(
        capsys,
        "train_student",
        game="apple",
        alpha=0.5,
        teacher=teacher["policy"],
        demos__source="bot",
        demos__bot="humanlike",
        epochs=1,
        timing_episodes=0,
        timing="markov",
    )
    assert status == 0 and hybrid["alpha"] == 0.5 and hybrid["temperature"] > 0
    assert hybrid["timing"] == "markov"

    for subject in ({"policy": bc}, {"bot": "humanlike"}, {"demos__source": "bot"}):
        status, scored = jobs_run(capsys, "evaluate", game="apple", episodes=3, **subject)
        assert status == 0, scored
        assert {"episodes", "max", "min", "average", "std"} <= set(scored)
        assert scored["min"] <= scored["average"] <= scored["max"]

    status, exported = jobs_run(capsys, "export_demos", game="apple", demos__source="bot")
    assert status == 0 and exported["episodes"] == 2 and Path(exported["file"]).is_file()

    shown = cli_json(capsys, "policies", "show", str(hybrid["policy"]), "--json")
    assert shown["teacher"] == teacher["policy"] and shown["alpha"] == 0.5
    assert shown["temperature"] == hybrid["temperature"] and shown["algorithm"] == "distill"
    assert sorted(shown["demo_episode_ids"]) == sorted(recorded["episode_ids"])
    assert Path(shown["file"]).is_file()
    bc_shown = cli_json(capsys, "policies", "show", str(bc), "--json")
    assert bc_shown["evaluation"]["episodes"] == 3
    assert bc_shown["metrics"]["timing_histograms"] == timing
    assert "timing_histograms" not in shown["metrics"]  # the hybrid was asked for none
    listed = cli_json(capsys, "policies", "list", "--json")
    assert {row["id"] for row in listed} == {bc, teacher["policy"], hybrid["policy"]}

    out = tmp_path / "exported.pt"
    assert cli_json(capsys, "policies", "export", str(bc), "--out", str(out))["out"] == str(out)
    imported = cli_json(capsys, "policies", "import", str(out), "--name", "again")
    assert imported["game"] == "apple" and imported["id"] not in {bc, teacher["policy"]}
    again = cli_json(capsys, "policies", "show", str(imported["id"]), "--json")
    assert again["name"] == "again" and again["demo_episode_ids"] == shown["demo_episode_ids"]
    assert state_dicts_equal(Path(again["file"]), out)
    assert main(["policies", "import", str(tmp_path / "missing.pt"), "--name", "x"]) == 1


def test_racer_kinds_train_ddpg_then_a_hybrid_gail_on_its_noisy_rollouts(
    configured: Engine, capsys: pytest.CaptureFixture[str]
) -> None:
    status, recorded = jobs_run(capsys, "record_demos", game="racer", bot="humanlike", episodes=1)
    assert status == 0, recorded
    status, teacher = jobs_run(
        capsys,
        "train_ddpg",
        total_steps=400,
        num_envs=2,
        learning_starts=100,
        gradient_steps=1,
        eval_every=0,
    )
    assert status == 0, teacher
    status, student = jobs_run(
        capsys,
        "train_gail",
        alpha=0.5,
        teacher=teacher["policy"],
        demos__source="bot",
        teacher_episodes=1,
        total_steps=256,
        num_envs=2,
        steps_per_iteration=128,
        bc_steps=4,
        eval_every=0,
        timing_episodes=1,
    )
    assert status == 0, student
    assert student["alpha"] == 0.5 and student["env_steps"] >= 256
    steering = student["timing_histograms"]["statistics"]["steering_rate"]
    assert set(student["timing_histograms"]["statistics"]) == {"steering_rate", "reaction_s"}
    assert steering["unit"] == "1/s" and steering["demonstrators"]["episodes"] == 1
    assert sum(steering["policy"]["counts"]) == steering["policy"]["values"] > 0
    status, scored = jobs_run(
        capsys, "evaluate", game="racer", policy=student["policy"], episodes=1
    )
    assert status == 0 and scored["episodes"] == 1 and "5 s window" in scored["metric"]


def test_the_real_command_line_prints_json_last_and_exits_0_1_2(
    configured: Engine, db_url: str, tmp_path: Path
) -> None:
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("HUMANLIKE_")},
        "HUMANLIKE_DATABASE_URL": db_url,
        "HUMANLIKE_DATA_DIR": str(tmp_path / "data"),
    }

    def humanlike(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "app.cli", *argv],
            cwd=PROJECT_ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )

    done = humanlike("jobs", "run", "noop", "--param", "echo=[1,2]", "--param", "x.y=z")
    assert done.returncode == 2 and "x" in done.stderr  # noop has no parameter x
    done = humanlike("jobs", "run", "noop", "--param", "echo=[0,0.5,1]")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == {"echo": [0, 0.5, 1]}

    bad = humanlike("jobs", "run", "evaluate", "--param", "bot=humanlike", "--param", "episodes=0")
    assert bad.returncode == 2 and "episodes" in bad.stderr
    empty = humanlike("jobs", "run", "train_student", "--param", "demos.source=policy")
    assert empty.returncode == 2 and "demos" in empty.stderr

    with make_session_factory(configured)() as session:
        row = Policy(name="gone", game="apple", algorithm="dqn", path="policies/gone.pt")
        session.add(row)
        session.commit()
        gone = row.id
    failed = humanlike("jobs", "run", "evaluate", "--param", f"policy={gone}", "--param",
                       "episodes=1")  # fmt: skip
    assert failed.returncode == 1
    last = json.loads(failed.stdout.strip().splitlines()[-1])
    assert last["status"] == "failed" and "gone.pt" in last["error"]
    shown = json.loads(humanlike("jobs", "show", str(last["id"]), "--json").stdout)
    assert "Traceback" in shown["log"] and "gone.pt" in shown["log"]

    submitted = humanlike("jobs", "submit", "noop", "--param", "echo=7")
    job_id = json.loads(submitted.stdout)["id"]
    assert humanlike("worker", "--once").returncode == 0
    waited = humanlike("jobs", "wait", str(job_id), "--timeout", "30")
    assert waited.returncode == 0 and json.loads(waited.stdout.splitlines()[-1]) == {"echo": 7}
    queued = json.loads(humanlike("jobs", "submit", "sleep", "--param", "seconds=60").stdout)
    cancelled = json.loads(humanlike("jobs", "cancel", str(queued["id"])).stdout)
    assert cancelled["status"] == "cancelled"
    listed = json.loads(humanlike("jobs", "list", "--json").stdout)
    assert [job["id"] for job in listed][:2] == [queued["id"], job_id]


def student_job(settings: Settings, sessions: Any) -> int:
    with sessions() as session:
        params = {
            "game": "apple",
            "demos.source": "bot",
            "epochs": 4,
            "learning_rate": 1e-3,
            "timing_episodes": 0,
        }
        job_id = submit_job(session, KINDS, "train_student", params).id
        session.commit()
    return job_id


def test_a_stopped_training_job_resumes_from_its_checkpoint_to_the_same_policy(
    configured: Engine,
) -> None:
    settings = get_settings()
    sessions = make_session_factory(configured)
    with sessions() as session:
        recording = submit_job(
            session, KINDS, "record_demos", {"bot": "humanlike", "episodes": 2}
        ).id
        session.commit()
    assert run_job_in_process(settings, KINDS, recording, session_factory=sessions).status == (
        JobStatus.SUCCEEDED
    )

    interrupted = student_job(settings, sessions)
    stop = threading.Event()

    def stop_after_two_epochs(report: dict[str, Any]) -> None:
        if report["done"] >= 2:
            stop.set()

    job = run_job_in_process(
        settings, KINDS, interrupted, stop_after_two_epochs, session_factory=sessions, stop=stop
    )
    assert job.status == JobStatus.QUEUED and job.attempts == 0
    checkpoint = f"checkpoints/job-{interrupted}.ckpt"
    assert is_stored(settings, checkpoint)
    seen: list[dict[str, Any]] = []
    job = run_job_in_process(settings, KINDS, interrupted, seen.append, session_factory=sessions)
    assert job.status == JobStatus.SUCCEEDED and seen[0]["done"] == 3  # resumed at epoch 3
    assert not is_stored(settings, checkpoint)

    uninterrupted = student_job(settings, sessions)
    whole = run_job_in_process(settings, KINDS, uninterrupted, session_factory=sessions)
    assert whole.status == JobStatus.SUCCEEDED
    with sessions() as session:
        resumed_row = session.get_one(Policy, job.result["policy"])
        whole_row = session.get_one(Policy, whole.result["policy"])
        assert session.get_one(Job, interrupted).log.count("train_student job, attempt 1") == 2
    assert state_dicts_equal(
        stored_path(settings, resumed_row.path), stored_path(settings, whole_row.path)
    )
