"""Reproduce the paper's discrete-action results (Tables 1-2, Fig. 4 and 6) and write them to
`docs/results.md` (`## Apple`, `## Gopher`), with the α-sweep CSV and plot in `docs/results/`.

    nice -n 10 python -m bench.paper.results_discrete apple
    nice -n 10 python -m bench.paper.results_discrete gopher

The pipeline (DQN teacher, bot demonstrations, the α sweep of distilled students, evaluation,
the paper's ordering) is `agents.pipelines.discrete`, its recipes `APPLE` and `GOPHER`; this
script runs it and writes its result as the game's section
(`agents.pipelines.reports.discrete_section`).
"""

from __future__ import annotations

import argparse

import torch

from agents.pipelines.discrete import (
    RECIPES,
    reproduce,
    smoke_recipe,
)
from agents.pipelines.reports import discrete_section
from agents.training import Progress
from bench.doc_sections import publish
from bench.paths import BENCH_OUT, RESULTS_DIR, RESULTS_MD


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
    command = f"nice -n 10 python -m {__spec__.name} {recipe.game}"
    if arguments.smoke:
        result = reproduce(smoke_recipe(recipe), BENCH_OUT / recipe.game, progress=print_progress)
        print(discrete_section(result, BENCH_OUT / "smoke", command=command))
        return
    result = reproduce(recipe, BENCH_OUT / recipe.game, progress=print_progress)
    body = discrete_section(result, RESULTS_DIR, command=command)
    publish(RESULTS_MD, recipe.heading, body)


if __name__ == "__main__":
    main()
