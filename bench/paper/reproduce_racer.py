"""Reproduce the shape of the paper's TORCS results (its Table 3 and Fig. 8) on the racer.

The paper's §4.3 at a CPU budget: the racer's `humanlike` bot stands in for the human
(`--demo-episodes` episodes of 60 s), a DDPG teacher (`--ddpg-steps`, or a saved `--teacher`)
records τ_RL (`--teacher-episodes`, action noise `--teacher-noise`), GAIL (α = 0, `--gail-steps`)
and the hybrids of Eq. (1) for each other α of `--alphas` (`--hybrid-steps`) learn from them, and
every agent is scored on `--eval-episodes` racer episodes (mean metres per 5 s window).

The pipeline is `agents.pipelines.racer` (`RacerRecipe`, its stages and `reproduce`); this
script turns its command line into a recipe, runs it, and writes the result: the `## Racer`
section of docs/results.md (`agents.pipelines.reports.racer_section`: Table 3's format and a
check of the paper's shape, DDPG > hybrid α = 0.5 > demonstrator ≥ GAIL on average), the α sweep as
docs/results/racer-alpha-sweep.csv and .png (Fig. 8), and the trained policies under
`--artifacts`. Every figure is measured by this run.

    nice -n 10 python -m bench.paper.reproduce_racer --train-teacher-only  # DDPG: ~25 min, one core
    nice -n 10 python -m bench.paper.reproduce_racer --teacher bench/out/racer/ddpg.pt --jobs 2
    nice -n 10 python -m bench.paper.reproduce_racer --gail-only --seed 3  # GAIL alone: no teacher
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from agents.pipelines.racer import (
    RacerRecipe,
    plot_sweep,
    record_human,
    reproduce,
    train_student,
    train_teacher,
    write_sweep_csv,
)
from agents.pipelines.reports import racer_section, teacher_origin
from agents.training import Progress
from bench.cli import add_fields, from_args
from bench.doc_sections import publish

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
        script=f"python -m {__spec__.name}",
        results=args.results,
        sweep_csv=args.sweep_csv,
        sweep_png=args.sweep_png,
    )
    publish(args.results, "Racer", body)


if __name__ == "__main__":
    main()
