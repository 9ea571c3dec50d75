"""Reproduce the paper's discrete-action results (Tables 1-2, Fig. 4 and 6) and write them to
`docs/results.md` (`## Apple`, `## Gopher`), with the α-sweep CSV and plot in `docs/results/`.

    nice -n 10 python -m bench.results_discrete apple
    nice -n 10 python -m bench.results_discrete gopher

The pipeline (DQN teacher, bot demonstrations, the α sweep of distilled students, evaluation,
the paper's ordering) is `agents.pipelines.discrete`, its recipes `APPLE` and `GOPHER`; this
script runs it and writes its result as the game's section (`discrete_section`).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from agents.distill import DistillConfig
from agents.evaluate import ScoreSummary
from agents.pipelines.common import AgentScore
from agents.pipelines.discrete import (
    RECIPES,
    DiscreteRecipe,
    DiscreteResult,
    reproduce,
    smoke_recipe,
)
from agents.pipelines.measured import GOPHER_RATES, results_json
from agents.training import Progress
from bench.doc_sections import replace_section
from games import gopher

ROOT = Path(__file__).resolve().parent.parent
RESULTS_MD = ROOT / "docs" / "results.md"
FIGURES = ROOT / "docs" / "results"
ARTIFACTS = ROOT / "bench" / "out"

PAPER_GOPHER_FRAMES = 10_010_000
ASSUMED_GPU_UPDATE_S = 0.002
"""Not measured (no GPU here): a Nature-CNN DQN update at batch 32 on one current GPU."""


def _table_row(label: str, summary: ScoreSummary) -> str:
    return (
        f"| {label} | {summary.max:.0f} | {summary.min:.0f} | {summary.average:.2f} | "
        f"{summary.std:.2f} |"
    )


def _agent_label(recipe: DiscreteRecipe, row: AgentScore) -> str:
    if row.agent == "demonstrator":
        return f"Demonstrator (`{recipe.bot}` bot)"
    if row.agent == "teacher":
        return "DQN (RL)"
    if row.agent == "bc":
        return "Behavior Cloning (IL, α = 0)"
    return f"Hybrid (RL+IL), α = {row.alpha:g}"


def discrete_section(result: DiscreteResult, figures: Path) -> str:
    """The Markdown body of the game's results section; the sweep's CSV and PNG are copied into
    `figures` (the links are relative to docs/)."""
    recipe = result.recipe
    figures.mkdir(parents=True, exist_ok=True)
    csv_copy = Path(shutil.copy(result.sweep.csv_path, figures / result.sweep.csv_path.name))
    png_copy = Path(shutil.copy(result.sweep.png_path, figures / result.sweep.png_path.name))
    curve = result.teacher.curve[-1]
    rows = [_table_row(_agent_label(recipe, row), row.summary) for row in result.agents]
    distill_config = result.sweep.distill_config
    lines = [
        f"Measured by `nice -n 10 python -m bench.results_discrete {recipe.game}` "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, 2-core CPU shared with other "
        f"work, no GPU; whole run {result.wall_s / 60:.1f} min). "
        f"The `{recipe.bot}` bot stands in for the human. Scores are the game's `score` "
        f"over {recipe.episodes} episodes per row (Std: population).",
        "",
        "| Agent | Max | Min | Average | Std |",
        "|---|---|---|---|---|",
        *rows,
        "",
        "The paper's ordering (hybrid = smallest α of the grid beating the demonstrator):",
        "",
        *(f"- {check.claim}: {'yes' if check.holds else 'NO'}" for check in result.checks),
        "",
        recipe.paper_note,
        "",
        f"α sweep ([CSV](results/{csv_copy.name}), plot below); students: "
        f"{', '.join(f'{key}={value}' for key, value in _student_settings(distill_config))}; "
        f"{result.num_demo_steps:,} demo steps in {result.num_demo_episodes} episodes.",
        "",
        "| α | Max | Min | Average | Std | best test accuracy | train s |",
        "|---|---|---|---|---|---|---|",
        *(
            f"| {row.alpha:g} | {row.summary.max:.0f} | {row.summary.min:.0f} | "
            f"{row.summary.average:.2f} | {row.summary.std:.2f} | {row.test_accuracy:.3f} | "
            f"{row.train_seconds:.0f} |"
            for row in result.sweep.rows
        ),
        "",
        f"![{recipe.heading}: score against α](results/{png_copy.name})",
        "",
        f"DQN teacher: {recipe.dqn.total_steps:,} env steps "
        f"({_frames(recipe)}) in {curve['seconds']:.0f} s of training "
        f"({curve['steps_per_second']:,.0f} env steps/s), {_dqn_settings(recipe)}.",
    ]
    if recipe.game == "gopher":
        lines += ["", paper_budget_note(curve["steps_per_second"])]
    return "\n".join(lines)


def paper_budget_note(steps_per_second: float) -> str:
    """What the paper's Gopher budget costs: measured rate here, estimated rate on a GPU (the
    measured rates of ALE and SB3 from docs/results/gopher-rates.json)."""
    paper_steps = PAPER_GOPHER_FRAMES // gopher.AGENT_FRAME_SKIP
    updates = paper_steps // 4
    rates = results_json(GOPHER_RATES)
    ale = rates["ale_steps_per_s_per_core"]
    slowest, fastest = (rates["sb3_cnn_dqn_steps_per_s"][end] for end in ("lowest", "highest"))
    gpu_minutes = (updates * ASSUMED_GPU_UPDATE_S + paper_steps / (8 * ale)) / 60
    return (
        f"The paper's {PAPER_GOPHER_FRAMES:.4g} frames are {paper_steps:,} agent steps: at this "
        f"run's {steps_per_second:,.0f} env steps/s (RAM, MLP, this CPU) that is "
        f"{paper_steps / steps_per_second / 3600:.1f} h here. On frames the CNN dominates: SB3's "
        f"CNN DQN runs at {slowest}–{fastest} steps/s on this CPU (measured once, before this "
        f"project's own DQN existed), {paper_steps / fastest / 3600:.0f}–"
        f"{paper_steps / slowest / 3600:.0f} h. Estimate for one GPU "
        f"(not measured, no GPU here): {updates:,} updates (one per 4 steps) at an assumed "
        f"{ASSUMED_GPU_UPDATE_S * 1e3:.0f} ms plus ALE at {ale:,} steps/s per "
        f"core on 8 cores: about {gpu_minutes:.0f} min."
    )


def _frames(recipe: DiscreteRecipe) -> str:
    if recipe.game == "gopher":
        frames = recipe.dqn.total_steps * gopher.AGENT_FRAME_SKIP
        return f"{frames:,} frames at frame skip 4; the paper used 1.001e7"
    return "one frame per step; the paper used 8e6"


def _dqn_settings(recipe: DiscreteRecipe) -> str:
    config = recipe.dqn
    return (
        f"{config.num_envs} games at once, replay {config.buffer_size:,}, ε "
        f"{config.start_epsilon} → {config.end_epsilon} over {config.exploration_fraction:.0%} of "
        f"the steps, MLP {list(config.hidden_sizes)}, lr {config.learning_rate:g}, batch "
        f"{config.batch_size}, γ {config.gamma}, target copied every "
        f"{config.target_update_interval:,} steps"
        + (", Double DQN targets" if config.double_q else "")
        + (f", {config.n_step}-step returns" if config.n_step > 1 else "")
        + (f", rewards scaled by {config.reward_scale:g}" if config.reward_scale != 1 else "")
        + (
            f", the best of its checkpoints every {config.eval_every:,} steps on "
            f"{recipe.teacher_selection_episodes} selection episodes"
            if config.eval_every
            else ""
        )
    )


def _student_settings(config: DistillConfig) -> list[tuple[str, Any]]:
    return [
        ("MLP", list(config.hidden_sizes)),
        ("dropout", config.dropout),
        ("Adam lr", config.learning_rate),
        ("batch", config.batch_size),
        ("epochs", config.epochs),
        ("T", f"{config.temperature:.4g}"),
        ("test fraction", f"{config.test_fraction:.4f}"),
    ]


def print_progress(update: Progress) -> None:
    """The teacher's learning curve as it comes, and each student's last epoch."""
    last = update.done >= update.total
    if update.phase == "teacher" or (update.unit == "epochs" and last):
        print(f"{update.phase}: {dict(update.point or {})}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("game", choices=sorted(RECIPES))
    parser.add_argument(
        "--smoke", action="store_true", help="tiny budgets; print the section, write nothing"
    )
    arguments = parser.parse_args()
    torch.set_num_threads(1)
    recipe = RECIPES[arguments.game]
    if arguments.smoke:
        result = reproduce(smoke_recipe(recipe), ARTIFACTS / recipe.game, progress=print_progress)
        print(discrete_section(result, figures=ARTIFACTS / "smoke"))
        return
    result = reproduce(recipe, ARTIFACTS / recipe.game, progress=print_progress)
    body = discrete_section(result, figures=FIGURES)
    replace_section(RESULTS_MD, recipe.heading, body, title="Results")
    print(body)


if __name__ == "__main__":
    main()
