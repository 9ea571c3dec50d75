"""Gopher's students from more demo frames than the recipe's 16,000, with a teacher already
trained (a `reproduce` run's `dqn.pt`), scored as the `reproduce` job scores them.

    OMP_NUM_THREADS=1 python -m bench.gopher_demo_frames --teacher job-1/dqn.pt --seed 1 \\
        --demo-steps 64000 --alphas 0.4

The demos are the run's own (the bot's episodes from `run_seeds(seed)`, as many as
`--demo-steps` agent steps need), T comes from the teacher on them as in the pipeline, and
every student is scored on the recipe's 100 evaluation episodes; the demonstrator's row of the
same seed is the `reproduce` run's (the same episodes). It prints one line per student.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

from agents import distill
from agents.evaluate import evaluate_policy
from agents.pipelines import discrete
from agents.policy import load_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teacher", type=Path, required=True)
    parser.add_argument("--seed", type=int, required=True, help="the teacher's run's seed")
    parser.add_argument("--demo-steps", type=int, default=64_000)
    parser.add_argument("--alphas", default="0.4")
    args = parser.parse_args()
    torch.set_num_threads(1)
    recipe = dataclasses.replace(discrete.GOPHER, demo_steps=args.demo_steps)
    teacher = load_policy(args.teacher, game="gopher")
    demos = discrete.record_demonstrations(recipe, seed=discrete.run_seeds(args.seed)[0])
    temperature = discrete.teacher_temperature(teacher, demos.transitions().observations)
    for alpha in (float(value) for value in args.alphas.split(",")):
        started = time.perf_counter()
        config = dataclasses.replace(
            recipe.distill, alpha=alpha, temperature=temperature, seed=args.seed, device="cpu"
        )
        student = distill.train(config, demos, teacher=teacher if alpha > 0 else None)
        summary = evaluate_policy(student.policy, "gopher", recipe.episodes, **recipe.evaluation())
        print(
            f"seed {args.seed}, {args.demo_steps:,} demo steps ({len(demos)} episodes), α = "
            f"{alpha:g}, T = {temperature:.4g}: {summary.average:.1f} ± {summary.std:.1f} over "
            f"{summary.episodes} episodes ({time.perf_counter() - started:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
