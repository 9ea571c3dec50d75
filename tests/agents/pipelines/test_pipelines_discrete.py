"""The discrete pipeline (agents.pipelines.discrete) end to end on a tiny Apple recipe, and the
report writer of docs/results.md over its result (agents.pipelines.reports)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from agents.distill import DistillConfig
from agents.dqn import apple_config
from agents.evaluate import evaluate_policy
from agents.pipelines.common import PipelineStopped
from agents.pipelines.discrete import (
    APPLE,
    DEMO_SEED,
    DEMONSTRATOR_SEED,
    EVAL_SEED,
    SELECTION_SEED,
    DiscreteRecipe,
    DiscreteResult,
    reproduce,
    run_seeds,
    score_demonstrator,
    teacher_selection_score,
    train_teacher,
)
from agents.pipelines.reports import discrete_section
from agents.training import Progress

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = dataclasses.replace(
    APPLE,
    dqn=apple_config(
        num_envs=8,
        total_steps=2_000,
        buffer_size=2_000,
        learning_starts=500,
        batch_size=32,
        log_interval=1_000,
        device="cpu",
    ),
    demo_steps=2_000,
    alphas=(0.0, 0.9),
    distill=DistillConfig(epochs=2, hidden_sizes=(32,), device="cpu"),
    episodes=10,
    eval_num_envs=10,
)


@pytest.fixture(scope="module")
def tiny_run(
    one_torch_thread: None, tmp_path_factory: pytest.TempPathFactory
) -> tuple[DiscreteResult, list[Progress]]:
    updates: list[Progress] = []
    out_dir = tmp_path_factory.mktemp("apple")
    return reproduce(TINY, out_dir, progress=updates.append), updates


def test_tiny_apple_reproduction(tiny_run: tuple[DiscreteResult, list[Progress]]) -> None:
    result, updates = tiny_run
    agents = [row.agent for row in result.agents]
    assert agents[:3] == ["demonstrator", "teacher", "bc"]
    assert agents[3:] in ([], ["hybrid"])  # a hybrid only where one beat the demonstrator
    for row in result.agents:
        assert row.summary.episodes == TINY.episodes
    demonstrator = result.agent("demonstrator")
    assert demonstrator is not None
    hybrid = result.hybrid
    if hybrid is not None:
        assert hybrid.alpha == 0.9 and hybrid.summary.average > demonstrator.summary.average

    assert [row.alpha for row in result.sweep.rows] == [0.0, 0.9]
    assert result.agent("bc") is not None and result.sweep.bc.alpha == 0.0
    assert result.sweep.csv_path.exists() and result.sweep.png_path.exists()
    assert result.teacher_file.exists() and result.temperature > 0
    assert result.num_demo_steps == TINY.demo_steps

    checks = {check.name: check for check in result.checks}
    assert list(checks) == [
        "teacher_above_hybrid",
        "hybrid_above_demonstrator",
        "bc_near_demonstrator",
    ]
    bc_welch = checks["bc_near_demonstrator"].welch
    assert bc_welch is not None
    bc = result.agent("bc")
    assert bc is not None
    assert bc_welch.difference == pytest.approx(bc.summary.average - demonstrator.summary.average)
    gap = abs(bc_welch.difference) / demonstrator.summary.average
    assert checks["bc_near_demonstrator"].holds == (gap <= 0.15)
    # Without a hybrid its two claims fail and have no test; with one they are computed.
    for name in ("teacher_above_hybrid", "hybrid_above_demonstrator"):
        assert (checks[name].welch is None) == (hybrid is None)
        if hybrid is None:
            assert not checks[name].holds

    phases = [update.phase for update in updates]
    assert phases[0] == "teacher" and "evaluation" in phases
    assert phases.index("α = 0") < phases.index("α = 0.9")
    assert sum(phase == "α = 0.9" for phase in phases) == TINY.distill.epochs


def test_report_has_a_row_per_agent(
    tiny_run: tuple[DiscreteResult, list[Progress]], tmp_path: Path
) -> None:
    result, _ = tiny_run
    section = discrete_section(result, tmp_path, command="the command")
    lines = section.splitlines()
    assert lines[0].startswith("Measured by `the command` (")
    for label, agent in (
        ("| Demonstrator (`humanlike` bot) |", "demonstrator"),
        ("| DQN (RL) |", "teacher"),
        ("| Behavior Cloning (IL, α = 0) |", "bc"),
    ):
        row = result.agent(agent)
        assert row is not None
        assert f"{label} {row.summary.max:.0f} | {row.summary.min:.0f} |" in section
    if result.hybrid is not None:
        assert any(line.startswith("| Hybrid (RL+IL), α = 0.9 |") for line in lines)
    for check in result.checks:
        assert f"- {check.claim}: {'yes' if check.holds else 'NO'}" in lines
    for alpha in ("0", "0.9"):
        assert any(line.startswith(f"| {alpha} | ") for line in lines)
    assert (tmp_path / "apple-alpha-sweep.csv").exists()
    assert (tmp_path / "apple-alpha-sweep.png").exists()


def test_a_stop_ends_the_pipeline_naming_its_phase(tmp_path: Path) -> None:
    recipe: DiscreteRecipe = TINY
    with pytest.raises(PipelineStopped) as stopped:
        reproduce(recipe, tmp_path, should_stop=lambda: True)
    assert stopped.value.phase == "teacher"


def test_a_run_at_another_seed_repeats_the_whole_experiment(
    tiny_run: tuple[DiscreteResult, list[Progress]], tmp_path: Path
) -> None:
    """Seed 0 keeps the recorded tables' episodes; seed 1 records other demos and scores its
    demonstrator on other episodes, so the seeds are independent repeats."""
    assert run_seeds(0) == (DEMO_SEED, DEMONSTRATOR_SEED)
    with pytest.raises(ValueError, match="at least 0"):
        run_seeds(-1)
    seed_0, _ = tiny_run
    recipe = dataclasses.replace(TINY, dqn=dataclasses.replace(TINY.dqn, seed=1), alphas=(0.0,))
    seed_1 = reproduce(recipe, tmp_path)
    demonstrator_0, demonstrator_1 = (
        run.agent("demonstrator").summary  # type: ignore[union-attr]
        for run in (seed_0, seed_1)
    )
    assert demonstrator_0 == score_demonstrator(TINY, DEMONSTRATOR_SEED)
    assert demonstrator_1 == score_demonstrator(TINY, run_seeds(1)[1])
    assert demonstrator_1 != demonstrator_0


def test_a_teacher_with_eval_every_is_its_best_checkpoint_on_episodes_of_its_own() -> None:
    """With `dqn.eval_every` the teacher is the checkpoint that scored best on the selection
    episodes (SELECTION_SEED), not the last iterate, and those episodes are not the rows'."""
    recipe = dataclasses.replace(
        TINY,
        dqn=dataclasses.replace(TINY.dqn, eval_every=500, log_interval=500),
        teacher_selection_episodes=6,
    )
    trained = train_teacher(recipe)
    evaluations = trained.metrics["evaluations"]
    assert [steps for steps, _ in evaluations] == [504, 1_000, 1_504, 2_000]
    best_steps, best_score = trained.metrics["best_evaluation"]
    assert best_score == max(score for _, score in evaluations)
    # The returned policy is the checkpoint that scored it: scoring it again gives its score.
    assert teacher_selection_score(recipe, trained.policy) == pytest.approx(best_score)
    on_selection = evaluate_policy(
        trained.policy, "apple", num_episodes=6, num_envs=6, seed=SELECTION_SEED
    )
    assert on_selection.average == pytest.approx(best_score)
    assert SELECTION_SEED not in run_seeds(0) and SELECTION_SEED != EVAL_SEED
