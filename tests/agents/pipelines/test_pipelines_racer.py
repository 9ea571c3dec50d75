"""The racer pipeline (agents.pipelines.racer) end to end on a tiny recipe, and the report
writer of docs/results.md over its result (agents.pipelines.reports)."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import pytest

from agents.pipelines.racer import (
    RacerRecipe,
    RacerResult,
    plot_sweep,
    record_human,
    reproduce,
    smoke_recipe,
    train_student,
    write_sweep_csv,
)
from agents.pipelines.reports import AGENT_LABELS, racer_section
from agents.training import Progress

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = smoke_recipe(RacerRecipe(device="cpu"))


@pytest.fixture(scope="module")
def tiny_run(
    one_torch_thread: None, tmp_path_factory: pytest.TempPathFactory
) -> tuple[RacerResult, list[Progress]]:
    updates: list[Progress] = []
    out_dir = tmp_path_factory.mktemp("racer")
    return reproduce(TINY, out_dir, progress=updates.append), updates


def test_tiny_racer_reproduction(tiny_run: tuple[RacerResult, list[Progress]]) -> None:
    result, updates = tiny_run
    assert [row.agent for row in result.agents] == [
        "demonstrator",
        "teacher",
        "teacher_demos",
        "gail",
        "hybrid",
    ]
    episodes = {row.agent: row.summary.episodes for row in result.agents}
    assert episodes == {
        "demonstrator": 2,
        "teacher": 2,
        "teacher_demos": 1,
        "gail": 2,
        "hybrid": 2,
    }
    assert [student.alpha for student in result.students] == [0.0, 0.5]
    for student in result.students:
        assert student.policy_file.exists() and student.kept is None  # no evaluations asked
    assert result.teacher.policy_file is not None and result.teacher.policy_file.exists()
    assert result.human_transitions > 0 and set(result.styles) == {"demonstrator", "teacher"}

    checks = {check.name: check for check in result.checks}
    demonstrator = result.agent("demonstrator").summary
    hybrid = result.agent("hybrid").summary
    plain = result.agent("gail").summary
    teacher = result.agent("teacher").summary
    assert checks["teacher_above_hybrid"].holds == (teacher.average > hybrid.average)
    assert checks["hybrid_above_demonstrator"].holds == (hybrid.average > demonstrator.average)
    assert checks["gail_not_above_demonstrator"].holds == (plain.average <= demonstrator.average)
    welch = checks["hybrid_above_demonstrator"].welch
    assert welch is not None
    assert welch.difference == pytest.approx(hybrid.average - demonstrator.average)

    phases = [update.phase for update in updates]
    assert phases[0] == "teacher" and "evaluation" in phases
    assert phases.index("α = 0") < phases.index("α = 0.5")
    assert phases.count("α = 0.5") == 1  # one TRPO iteration of 256 steps


def test_report_has_a_row_per_agent(
    tiny_run: tuple[RacerResult, list[Progress]], tmp_path: Path
) -> None:
    result, _ = tiny_run
    results = tmp_path / "results.md"
    sweep_csv, sweep_png = tmp_path / "results" / "sweep.csv", tmp_path / "results" / "sweep.png"
    write_sweep_csv(result, sweep_csv)
    plot_sweep(result, sweep_png)
    section = racer_section(
        result, script="reproduce", results=results, sweep_csv=sweep_csv, sweep_png=sweep_png
    )
    lines = section.splitlines()
    assert lines[0].startswith(f"`reproduce --demo-episodes {TINY.demo_episodes} ")
    for row in result.agents:
        summary = row.summary
        assert (
            f"| {AGENT_LABELS[row.agent]} | {summary.max:.1f} | {summary.min:.1f} | "
            f"{summary.average:.1f} | {summary.std:.1f} | — |"
        ) in lines
    for check in result.checks:
        assert f"- {check.claim}: {'yes' if check.holds else '**no**'}" in lines
    for student in result.students:
        assert any(line.startswith(f"| {student.alpha:g} | ") for line in lines)
    assert "--alphas 0,0.5 " in section and "[CSV](results/sweep.csv)" in section
    with sweep_csv.open() as file:
        assert [float(row["alpha"]) for row in csv.DictReader(file)] == [0.0, 0.5]
    assert sweep_png.read_bytes()[:4] == b"\x89PNG"


def test_a_saved_teacher_is_loaded_not_trained(
    tiny_run: tuple[RacerResult, list[Progress]], tmp_path: Path
) -> None:
    trained, _ = tiny_run
    assert trained.teacher.policy_file is not None
    recipe = dataclasses.replace(TINY, teacher=trained.teacher.policy_file, alphas=(0.0, 0.5))
    updates: list[Progress] = []
    result = reproduce(recipe, tmp_path, progress=updates.append)
    assert "teacher" not in {update.phase for update in updates}
    assert result.teacher.loaded_from == trained.teacher.policy_file
    assert result.agent("teacher").summary == trained.agent("teacher").summary
    section = racer_section(
        result,
        script="reproduce",
        results=tmp_path / "r.md",
        sweep_csv=tmp_path / "s.csv",
        sweep_png=tmp_path / "s.png",
    )
    assert f"loaded from `{trained.teacher.policy_file}`" in section


def test_plain_gail_alone_is_the_runs_gail(
    tiny_run: tuple[RacerResult, list[Progress]], tmp_path: Path
) -> None:
    """`reproduce_racer --gail-only` trains GAIL without a teacher: the same student as the
    whole run's, since α = 0 never reads τ_RL; a hybrid without τ_RL is refused."""
    trained, _ = tiny_run
    human = record_human(TINY)
    alone = train_student(TINY, 0.0, human, None, tmp_path)
    assert alone.summary == trained.student(0.0).summary
    assert alone.evaluations == trained.student(0.0).evaluations
    with pytest.raises(ValueError, match="α = 0.5 learns from τ_RL"):
        train_student(TINY, 0.5, human, None, tmp_path)


def test_the_recipe_needs_the_papers_alphas() -> None:
    with pytest.raises(ValueError, match="0.5"):
        RacerRecipe(alphas=(0.0, 1.0))
    assert RacerRecipe(alphas=(1, 0.5, 0)).alphas == (0.0, 0.5, 1.0)
    assert RacerRecipe().hybrid_total_steps == 2_250_000
