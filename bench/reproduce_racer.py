"""Reproduce the shape of the paper's TORCS results (its Table 3 and Fig. 8) on the racer.

The paper's §4.3 at a CPU budget: the racer's `humanlike` bot stands in for the human
(`--demo-episodes` episodes of 60 s), a DDPG teacher (`--ddpg-steps`, or a saved `--teacher`)
records τ_RL (`--teacher-episodes`, action noise `--teacher-noise`), GAIL (α = 0, `--gail-steps`)
and the hybrids of Eq. (1) for each other α of `--alphas` (`--hybrid-steps`) learn from them, and
every agent is scored on `--eval-episodes` racer episodes (mean metres per 5 s window).

The pipeline is `agents.pipelines.racer` (`RacerRecipe`, its stages and `reproduce`); this
script turns its command line into a recipe, runs it, and writes `racer_section` of the result:
the `## Racer` section of docs/results.md (Table 3's format and a check of the paper's
shape: DDPG > hybrid α = 0.5 > demonstrator ≥ GAIL on average), the α sweep as
docs/results/racer-alpha-sweep.csv and .png (Fig. 8), and the trained policies under
`--artifacts`. Every figure is measured by this run.

    nice -n 10 python -m bench.reproduce_racer --train-teacher-only   # DDPG: ~25 min on a CPU core
    nice -n 10 python -m bench.reproduce_racer --teacher bench/out/racer/ddpg.pt --jobs 2
    nice -n 10 python -m bench.reproduce_racer --gail-only --seed 3   # GAIL alone: no teacher
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import torch

from agents.pipelines.racer import (
    STYLE_SEED,
    RacerRecipe,
    RacerResult,
    RacerStudent,
    RacerTeacher,
    plot_sweep,
    record_human,
    reproduce,
    train_student,
    train_teacher,
    write_sweep_csv,
)
from agents.training import Progress
from bench.cli import add_fields, from_args
from bench.doc_sections import replace_section
from games import GAMES

AGENT_LABELS = {
    "demonstrator": "Demonstrator (humanlike bot)",
    "teacher": "DDPG (RL)",
    "teacher_demos": "DDPG's τ_RL (recorded episodes)",
    "gail": "GAIL (IL, α = 0)",
    "hybrid": "Hybrid (RL+IL), α = 0.5",
}


NEAREST_OBSTACLES_HELP = (
    "the racer's nearest_obstacles: append the K nearest stationary cars ahead (arc distance, "
    "lateral offset) to every agent's observation (0: TORCS' sensors only, the recorded "
    "table's). 2 by default here: over five seeds it raised the hybrids' mean to the "
    "demonstrator's and made the teacher crash less (docs/results.md, The orderings over "
    "seeds). The jobs keep 0, the observation people's recorded racer demos hold"
)


def parser() -> argparse.ArgumentParser:
    """The command line: every `RacerRecipe` field as a flag (`bench.cli`), and this script's
    own."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_fields(
        parser,
        RacerRecipe,
        defaults={"nearest_obstacles": 2},
        helps={"nearest_obstacles": NEAREST_OBSTACLES_HELP},
    )
    parser.add_argument(
        "--jobs", type=int, default=1, help="students trained at once, one process and CPU each"
    )
    parser.add_argument(
        "--train-teacher-only",
        action="store_true",
        help="train and save the DDPG teacher (under --artifacts), then stop",
    )
    parser.add_argument(
        "--gail-only",
        action="store_true",
        help="train and score plain GAIL (α = 0) alone from the human stand-in's demos, print "
        "its row and stop (it needs no teacher); --results and the sweep files are left alone",
    )
    parser.add_argument("--artifacts", type=Path, default=Path("bench/out/racer"))
    parser.add_argument("--results", type=Path, default=Path("docs/results.md"))
    parser.add_argument(
        "--sweep-csv", type=Path, default=Path("docs/results/racer-alpha-sweep.csv")
    )
    parser.add_argument(
        "--sweep-png", type=Path, default=Path("docs/results/racer-alpha-sweep.png")
    )
    return parser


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
    results: Path,
    sweep_csv: Path,
    sweep_png: Path,
    alphas_text: str | None = None,
) -> str:
    """The Markdown body of docs/results.md's `## Racer` (links relative to `results`).
    `alphas_text` is `--alphas` as it was typed (default: the recipe's α joined by commas)."""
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
        "`python -m bench.reproduce_racer "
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


def print_progress(update: Progress) -> None:
    """The teacher's mean return once per `num_envs` episodes, each student's iterations."""
    point = update.point or {}
    if update.phase == "teacher":
        episodes = int(point.get("episodes", 0))
        if episodes and episodes != getattr(print_progress, "episodes", 0):
            print_progress.episodes = episodes  # type: ignore[attr-defined]
            print(
                f"ddpg {int(update.done):,} steps: mean return {point['mean_return']:.0f} m",
                flush=True,
            )
    elif update.phase.startswith("α") or update.phase == "students":
        print(f"{update.phase}: {update.done:,.0f} / {update.total:,.0f} {update.unit}", flush=True)


def main() -> None:
    command_line = parser()
    args = command_line.parse_args()
    recipe = from_args(RacerRecipe, args, command_line)
    torch.set_num_threads(1)
    args.artifacts.mkdir(parents=True, exist_ok=True)
    if args.train_teacher_only:
        teacher = train_teacher(recipe, args.artifacts, progress=print_progress)
        print(teacher_origin(recipe, teacher))
        return
    if args.gail_only:
        student = train_student(recipe, 0.0, record_human(recipe), None, args.artifacts)
        print(
            f"GAIL (α = 0) at seed {args.seed}: {student.summary}, {student.wall_s:.0f} s, "
            f"kept {student.kept}, {student.style}",
            "selection curve",
            student.evaluations,
            flush=True,
        )
        return
    result = reproduce(recipe, args.artifacts, jobs=args.jobs, progress=print_progress)
    for student in result.students:
        print(
            f"alpha {student.alpha:g}",
            student.summary,
            f"{student.wall_s:.0f} s, kept {student.kept}, {student.style}",
            "selection curve",
            student.evaluations,
            flush=True,
        )
    write_sweep_csv(result, args.sweep_csv)
    plot_sweep(result, args.sweep_png)
    body = racer_section(
        result,
        results=args.results,
        sweep_csv=args.sweep_csv,
        sweep_png=args.sweep_png,
    )
    replace_section(args.results, "Racer", body, title="Results")
    print(body)


if __name__ == "__main__":
    main()
