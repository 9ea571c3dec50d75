"""The racer's GAIL student in time: the paper's Markov student beside the one that sees its
previous action (`GAILConfig.timing`), on the same demos and seed.

    OMP_NUM_THREADS=1 python -m bench.paper.racer_in_time --gail-timing markov --seed 0
    OMP_NUM_THREADS=1 python -m bench.paper.racer_in_time --gail-timing previous_action --seed 0
    python -m bench.paper.racer_in_time --table docs/results/in-time/racer-*.json

Each run is the racer pipeline's own plain GAIL (`agents.pipelines.racer.train_student`, α = 0:
the seed's `humanlike` bot demos, the behaviour-cloned warm start, TRPO with checkpoint
selection) at the recipe's settings (`RacerRecipe`'s fields as flags, `bench.cli`: `--gail-steps`
1,500,000 by default) with the Racer table's `nearest_obstacles` 2, scored on the recipe's 20
scored episodes, and rolled out for
`--episodes` episodes (seeds from `STYLE_SEED`) whose timing statistics (`agents.behaviour`:
steering rate and jerk, side changes, the reaction to a car coming into range, the speed into
turns) sit beside those of as many fresh demonstrator episodes on the same seeds. One JSON per
design and seed under `--out`; `--table` prints the results page's rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch

from agents.behaviour import behaviour
from agents.demonstrations import Demonstrations, record_bot, record_policy
from agents.pipelines import racer
from agents.pipelines.common import software_versions
from agents.pipelines.racer_recipe import ENV_ID, STYLE_SEED, RacerRecipe
from agents.policy import load_policy
from bench.cli import add_fields, from_args
from bench.paper.in_time import seed_cell, write_result
from bench.paths import RESULTS_DIR
from games import GAMES

STATISTICS = (
    "steering_rate",
    "steering_jerk",
    "steering_side_changes_per_s",
    "reaction_s",
    "speed_into_turns_mps",
    "speed_in_turns_mps",
)
"""The timing statistics of the table: each one's median and mean over the rollouts."""
AVERAGED = {"steering_jerk": "mean"}
"""Statistics the table gives as means: the demonstrator ramps its steering linearly, so its
median jerk is 0 and a ratio of medians says nothing."""


def timing_row(demos: Demonstrations) -> dict[str, dict[str, float]]:
    stats = behaviour(demos)
    return {
        name: {"median": stats[name].quantiles[0.5], "mean": stats[name].mean}
        for name in STATISTICS
    }


def run(recipe: RacerRecipe, episodes: int, out: Path) -> dict[str, Any]:
    """Plain GAIL of `recipe` (its `gail_timing`), scored and rolled out for `episodes`
    episodes beside as many of the demonstrator's."""
    started = time.perf_counter()
    timing, seed = recipe.gail_timing, recipe.seed
    human = racer.record_human(recipe)
    student = racer.train_student(recipe, 0.0, human, None, out / f"racer-{timing}-seed-{seed}")
    policy = load_policy(student.policy_file, game="racer")
    rollouts = record_policy(
        policy, ENV_ID, episodes, seed=STYLE_SEED, env_kwargs=recipe.env_kwargs()
    )
    demonstrator = record_bot(
        GAMES["racer"],
        "humanlike",
        num_episodes=episodes,
        seed=STYLE_SEED,
        env_kwargs=recipe.env_kwargs(),
    )
    return {
        "timing": timing,
        "seed": seed,
        "gail_steps": recipe.gail_steps,
        "demo_episodes": len(human),
        "score": dataclasses.asdict(student.summary),
        "kept": student.kept,
        "train_s": student.wall_s,
        "episodes": episodes,
        "student": timing_row(rollouts),
        "demonstrator": timing_row(demonstrator),
        "wall_s": time.perf_counter() - started,
        "software": software_versions(),
    }


def table(paths: list[Path]) -> str:
    """Per design: seeds, score, and each statistic's median (`AVERAGED`: mean), with its ratio
    to the demonstrator's on the same seeds, per seed then averaged."""
    results = [json.loads(path.read_text()) for path in sorted(paths)]
    header = "| agent | seeds | score | " + " | ".join(
        f"{name} {AVERAGED.get(name, 'median')} (× demonstrator)" for name in STATISTICS
    )
    lines = [header + " |", "|" + "---|" * (3 + len(STATISTICS))]
    rows: dict[str, list[dict[str, Any]]] = {}
    for result in results:
        rows.setdefault("demonstrator", []).append(
            {"stats": result["demonstrator"], "base": result["demonstrator"]}
        )
        rows.setdefault(f"GAIL ({result['timing']})", []).append(
            {"stats": result["student"], "base": result["demonstrator"], "score": result["score"]}
        )
    for name, entries in rows.items():
        if name == "demonstrator":
            # One demonstrator row per seed, however many designs ran on it.
            seen = {json.dumps(entry["stats"], sort_keys=True): entry for entry in entries}
            entries = list(seen.values())
        scores = [entry["score"]["average"] for entry in entries if "score" in entry]
        cells = [name, str(len(entries)), seed_cell(scores) if scores else "—"]
        for statistic in STATISTICS:
            key = AVERAGED.get(statistic, "median")
            values = [entry["stats"][statistic][key] for entry in entries]
            ratios = [
                entry["stats"][statistic][key] / entry["base"][statistic][key]
                for entry in entries
                if entry["base"][statistic][key] not in (0, None)
            ]
            ratio = f" ({seed_cell(ratios)}×)" if ratios and name != "demonstrator" else ""
            cells.append(seed_cell(values) + ratio)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_fields(parser, RacerRecipe, defaults={"nearest_obstacles": 2, "device": "cpu"})
    parser.add_argument("--episodes", type=int, default=10, help="rollouts of each")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "in-time")
    parser.add_argument("--table", nargs="+", type=Path, help="print the table of these JSONs")
    args = parser.parse_args()
    if args.table:
        print(table(args.table))
        return
    torch.set_num_threads(1)
    recipe = from_args(RacerRecipe, args, parser)
    result = run(recipe, args.episodes, Path("/tmp"))
    path = args.out / f"racer-{recipe.gail_timing}-seed-{recipe.seed}.json"
    write_result(path, result)
    print(json.dumps({k: result[k] for k in ("timing", "score", "student", "demonstrator")}))
    print(f"wrote {path} ({result['wall_s']:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
