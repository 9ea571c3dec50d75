"""The Markdown of docs/results.md's sections, written from a pipeline's result: a discrete
game's (`discrete_section`: Tables 1-2, the α sweep of Fig. 4 and 6) and the racer's
(`racer_section`: Table 3, Fig. 8).

Torch-free: it reads the results' fields only (the pipelines' types are imported for the
annotations), so a report can be checked without training. The scripts that run the pipelines
and write the sections are under `bench/paper/`; the command they were run by is theirs to pass
(`command`, `script`), so each section says how to measure it again.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.configs import DistillConfig
from agents.evaluate import ScoreSummary
from agents.pipelines.common import AgentScore
from agents.pipelines.measured import GOPHER_RATES, results_json
from agents.pipelines.racer_recipe import STYLE_SEED, RacerRecipe
from games import GAMES, gopher

if TYPE_CHECKING:
    from agents.pipelines.discrete import DiscreteRecipe, DiscreteResult
    from agents.pipelines.racer import RacerResult, RacerStudent, RacerTeacher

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


def discrete_section(result: DiscreteResult, figures: Path, *, command: str) -> str:
    """The Markdown body of the game's results section, measured by `command` (the command
    line that ran the pipeline); the sweep's CSV and PNG are copied into `figures` (the links
    are relative to docs/)."""
    recipe = result.recipe
    figures.mkdir(parents=True, exist_ok=True)
    csv_copy = Path(shutil.copy(result.sweep.csv_path, figures / result.sweep.csv_path.name))
    png_copy = Path(shutil.copy(result.sweep.png_path, figures / result.sweep.png_path.name))
    curve = result.teacher.curve[-1]
    rows = [_table_row(_agent_label(recipe, row), row.summary) for row in result.agents]
    distill_config = result.sweep.distill_config
    lines = [
        f"Measured by `{command}` "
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


AGENT_LABELS = {
    "demonstrator": "Demonstrator (humanlike bot)",
    "teacher": "DDPG (RL)",
    "teacher_demos": "DDPG's τ_RL (recorded episodes)",
    "gail": "GAIL (IL, α = 0)",
    "hybrid": "Hybrid (RL+IL), α = 0.5",
}
"""The racer table's row labels, by `AgentScore.agent`."""


def teacher_origin(recipe: RacerRecipe, teacher: RacerTeacher) -> str:
    """Where the teacher came from and how it was trained, in words."""
    if teacher.loaded_from is not None:
        trained = teacher.policy.metadata["hyperparameters"]
        steps = (
            f"{trained['total_steps']:,} steps"
            if recipe.teacher_steps is None
            else f"{recipe.teacher_steps:,} steps of a run of {trained['total_steps']:,}"
        )
        checkpoint = teacher.policy.metadata.get("checkpoint")
        kept = (
            f"; the actor kept is the one of {checkpoint['env_steps']:,} steps, the best of its "
            f"evaluations every {trained['eval_every']:,} steps on {recipe.selection_episodes} "
            f"selection episodes (other seeds than the scored ones): "
            f"{checkpoint['selection_score']:.1f}"
            if checkpoint
            else ""
        )
        return (
            f"loaded from `{teacher.loaded_from}` (trained for {steps}, "
            f"{trained['num_envs']} cars batched, {trained['gradient_steps']} updates per "
            f"batched step, exploration σ {trained['exploration_noise']} with mean "
            f"{trained['exploration_bias']}, critic lr {trained['critic_lr']}, actor lr "
            f"{trained['actor_lr']}, action smoothness λ_T "
            f"{trained.get('action_smoothness', 0.0)}, cars staggered "
            f"{'yes' if trained.get('stagger_episodes') else 'no'}, warm-up noise "
            f"{'yes' if trained.get('warm_up_noise') else 'no'}, by `--train-teacher-only` of this "
            f"script{kept})"
        )
    return (
        f"trained for {recipe.ddpg_steps:,} steps ({recipe.ddpg_num_envs} cars batched, "
        f"{recipe.ddpg_gradient_steps} updates per batched step, {teacher.wall_s:.0f} s)"
        + describe_selection(recipe, teacher.best_evaluation)
    )


def describe_selection(recipe: RacerRecipe, best: tuple[int, float] | None) -> str:
    if best is None:
        return ", the last actor"
    return (
        f", the actor of the best of its evaluations every so many steps on "
        f"{recipe.selection_episodes} selection episodes (other seeds than the scored ones): "
        f"{best[1]:.1f} at {best[0]:,} steps"
    )


def _sweep_row(student: RacerStudent) -> str:
    s, kept = student.summary, student.kept
    return (
        f"| {student.alpha:g} | {s.average:.1f} | {s.std:.1f} | {s.min:.1f} | {s.max:.1f} | "
        + ("last" if kept is None else f"{kept[0]:,}, {kept[1]:.1f}")
        + f" | {student.style.full_lock:.0%} "
        f"| {student.style.side_changes_per_s:.1f} |"
    )


def racer_section(
    result: RacerResult,
    *,
    script: str,
    results: Path,
    sweep_csv: Path,
    sweep_png: Path,
    alphas_text: str | None = None,
) -> str:
    """The Markdown body of docs/results.md's `## Racer` (links relative to `results`), led
    by the command line that measures it again: `script` (how the reproduction is started) and
    the recipe's settings as its flags. `alphas_text` is `--alphas` as it was typed (default:
    the recipe's α joined by commas)."""
    recipe = result.recipe
    if alphas_text is None:
        alphas_text = ",".join(f"{alpha:g}" for alpha in recipe.alphas)
    config = recipe.gail_config(0.5)
    hybrid_test = next(
        check.welch for check in result.checks if check.name == "hybrid_above_demonstrator"
    )
    assert hybrid_test is not None
    teacher_origin_text = teacher_origin(recipe, result.teacher)
    lines = [
        f"`{script} "
        + " ".join(
            f"--{name.replace('_', '-')} {value}".rstrip()
            for name, value in (
                ("demo_episodes", recipe.demo_episodes),
                ("teacher_episodes", recipe.teacher_episodes),
                ("teacher_noise", recipe.teacher_noise),
                ("gradient_penalty", recipe.gradient_penalty),
                ("policy_averaging", recipe.policy_averaging or None),
                ("eval_episodes", recipe.eval_episodes),
                ("ddpg_steps", None if recipe.teacher else recipe.ddpg_steps),
                ("gail_steps", recipe.gail_steps),
                ("hybrid_steps", recipe.hybrid_total_steps),
                ("bc_steps", recipe.bc_steps),
                ("steps_per_iteration", recipe.steps_per_iteration),
                ("nearest_obstacles", recipe.nearest_obstacles or None),
                ("alphas", alphas_text),
                ("gail_eval_every", recipe.gail_eval_every),
                ("seed", recipe.seed),
                ("no_stagger", None if recipe.stagger else ""),
                ("teacher", recipe.teacher),
                ("teacher_steps", recipe.teacher_steps),
            )
            if value is not None
        )
        + f"` ({result.wall_s / 60:.0f} min on a shared 2-core CPU, no GPU).",
        "",
        f"Stand-in for the human: the racer's `humanlike` bot through the racer's key map, "
        f"{recipe.demo_episodes} episodes of 60 s ({result.human_transitions:,} transitions; the "
        "paper: 220 episodes, 792,000 transitions). "
        + (
            f"Every driver, the bot included, races the racer with `nearest_obstacles` "
            f"{recipe.nearest_obstacles}: its 65 TORCS-like features plus the arc distance and "
            f"lateral offset of the {recipe.nearest_obstacles} nearest stationary cars ahead. "
            if recipe.nearest_obstacles
            else ""
        )
        + "DDPG teacher "
        f"{teacher_origin_text} (paper: 1e7 steps); τ_RL: {recipe.teacher_episodes} episodes of "
        "its "
        + (
            f"policy with Gaussian noise σ {recipe.teacher_noise} on its actions in the unit box "
            "(the executed, noisy actions are the demonstrations; the row 'DDPG's τ_RL' scores "
            "them). "
            if recipe.teacher_noise
            else "deterministic policy. "
        )
        + f"GAIL and the hybrids: TRPO generator, {recipe.gail_steps:,} steps for GAIL and "
        f"{recipe.hybrid_total_steps:,} for each hybrid (paper: 5e6 and 7.5e6) after a warm start "
        "of "
        f"{recipe.bc_steps:,} steps of behaviour cloning on the same α-weighted demonstrators "
        "(the Gaussian's mean by regression, its σ from the residuals; a CPU-budget shortcut "
        "the paper does not use), "
        f"KL bound {config.trpo.max_kl}, discriminator Adam lr "
        f"{config.discriminator_lr}"
        + (
            f", discriminator gradient penalty λ {config.gradient_penalty} (DAC's, at points "
            "between policy and demonstrated pairs; the paper's discriminator is "
            "unregularised). "
            if config.gradient_penalty
            else ". "
        )
        + (
            f"Each student scored is the moving average of its iterates' weights (decay "
            f"{config.policy_averaging} per TRPO iteration of {config.trpo.steps_per_iteration:,} "
            "steps, `GAILConfig.policy_averaging`), not one iterate. "
            if config.policy_averaging
            else ""
        )
        + (
            f"The students' {config.trpo.num_envs} cars start staggered over the episode's "
            "60 s (`TRPOConfig.stagger_episodes`), so that each TRPO batch of "
            f"{config.trpo.steps_per_iteration:,} steps spans the lap rather than the same "
            f"{config.trpo.steps_per_iteration / config.trpo.num_envs / GAMES['racer'].fps:.1f} "
            "s of it in every car. "
            if config.trpo.stagger_episodes
            else f"The students' {config.trpo.num_envs} cars drive in lockstep (`--no-stagger`). "
        )
        + (
            f"Each student is evaluated every {recipe.gail_eval_every:,} steps on the "
            f"{recipe.selection_episodes} selection episodes, the behaviour-cloned start too (as "
            "the iterate of 0 steps), and the best is kept (the column 'kept at' below), as "
            "for the teacher; the adversarial game does not settle on a point, and the paper "
            "does not say which iterate it scored. "
            if recipe.gail_eval_every
            else ""
        )
        + f"Scores: {recipe.eval_episodes} fresh episodes per agent "
        "(the demonstrator's on fresh bot episodes too), the paper's metric: mean metres raced "
        "per 5 s window, 0 for a window with a crash or off-track.",
        "",
        "| Agent | Max | Min | Average | Std. | Identified as human |",
        "|---|---|---|---|---|---|",
        *(
            f"| {AGENT_LABELS[row.agent]} | {row.summary.max:.1f} | {row.summary.min:.1f} | "
            f"{row.summary.average:.1f} | {row.summary.std:.1f} | — |"
            for row in result.agents
        ),
        "",
        "The last column comes from a double-blind study of clips of these policies (run one "
        "from the service); it is not measured here.",
        "",
        "The paper's shape:",
        "",
        *(f"- {check.claim}: {'yes' if check.holds else '**no**'}" for check in result.checks),
        "",
        f"Hybrid α = 0.5 against the demonstrator, Welch's t-test over the scored episodes: "
        f"difference {hybrid_test.difference:+.1f} m per window, t = {hybrid_test.t:.2f}, "
        f"two-sided p = {hybrid_test.p_value:.2f}"
        + (" (not significant at 0.05)" if not hybrid_test.significant else "")
        + ".",
        "",
        "Paper (Table 3, metres per 5 s in TORCS): human 637.2 ± 31.1, DDPG 819.6 ± 0.5, GAIL "
        "527.3 ± 72.4, hybrid (α = 0.5) 661.2 ± 179.2.",
        "",
        f"α sweep (Fig. 8; [CSV]({os.path.relpath(sweep_csv, results.parent)})):",
        "",
        "| α | Average | Std. | Min | Max | kept at (env steps, selection score) "
        "| full lock | side changes/s |",
        "|---|---|---|---|---|---|---|---|",
        *(_sweep_row(student) for student in result.students),
        "",
        f"Steering (the last two columns; {recipe.style_episodes} episodes of each policy, seed "
        f"{STYLE_SEED:,}; the demonstrator on its scored episodes): the share of steps at full "
        "lock (|steering| > 0.95) and how often per second the steering changes side. "
        + "; ".join(f"{AGENT_LABELS[name]}: {style}" for name, style in result.styles.items())
        + ".",
        "",
        f"![Racer: score against α]({os.path.relpath(sweep_png, results.parent)})",
        "",
        "Hyperparameters of the α = 0.5 run: `"
        + json.dumps(dataclasses.asdict(config), default=str)
        + "`.",
    ]
    return "\n".join(lines)
