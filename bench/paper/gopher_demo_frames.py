"""Gopher's students from more demo frames than the recipe's 16,000, with a teacher already
trained (a `reproduce` run's `dqn.pt`), scored as the `reproduce` job scores them.

    OMP_NUM_THREADS=1 python -m bench.paper.gopher_demo_frames --teacher job-1/dqn.pt --seed 1 \\
        --demo-steps 64000 --alphas 0.4

The demos are the run's own (the bot's episodes from `run_seeds(seed)`, as many as
`--demo-steps` agent steps need), and the students are the pipeline's own sweep
(`discrete.train_students`: T from the teacher on the demos, BC always among them), each scored
on the recipe's 100 evaluation episodes; the demonstrator's row of the same seed is the
`reproduce` run's (the same episodes). It prints the install (`software_versions`, as a
`reproduce` result names it) and one line per student.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from agents.pipelines import discrete
from agents.pipelines.common import software_versions
from agents.policy import load_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teacher", type=Path, required=True)
    parser.add_argument("--seed", type=int, required=True, help="the teacher's run's seed")
    parser.add_argument("--demo-steps", type=int, default=64_000)
    parser.add_argument("--alphas", default="0.4", help="BC (α = 0) is always trained too")
    parser.add_argument(
        "--out", type=Path, default=Path("bench/out/gopher-demo-frames"), help="students, CSV, PNG"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(software_versions(), flush=True)
    distill = dataclasses.replace(discrete.GOPHER.distill, seed=args.seed, device="cpu")
    recipe = dataclasses.replace(discrete.GOPHER, demo_steps=args.demo_steps, distill=distill)
    teacher = load_policy(args.teacher, game="gopher")
    demos = discrete.record_demonstrations(recipe, seed=discrete.run_seeds(args.seed)[0])
    sweep = discrete.train_students(
        recipe,
        demos,
        teacher,
        out_dir=args.out / f"seed-{args.seed}-{args.demo_steps}",
        references={},
        alphas=tuple(float(value) for value in args.alphas.split(",")),
    )
    for row in sweep.rows:
        print(
            f"seed {args.seed}, {args.demo_steps:,} demo steps ({len(demos)} episodes), α = "
            f"{row.alpha:g}, T = {sweep.distill_config.temperature:.4g}: "
            f"{row.summary.average:.1f} ± {row.summary.std:.1f} over {row.summary.episodes} "
            f"episodes ({row.train_seconds:.0f} s of training)",
            flush=True,
        )


if __name__ == "__main__":
    main()
