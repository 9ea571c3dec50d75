"""How the students play in time beside their demonstrators, Markov and timed, over seeds.

    OMP_NUM_THREADS=1 python -m bench.paper.in_time apple --seeds 0 1 2
    OMP_NUM_THREADS=1 python -m bench.paper.in_time gopher --seeds 0 1 2

Each seed repeats the `reproduce` job's experiment at the recipe's settings (its stages are the
pipeline's own functions, `agents.pipelines.discrete`): the seed's demos and demonstrator
episodes (`run_seeds`), and on Apple the seed's DQN teacher. From the same demos and teacher it
trains BC and the hybrid twice, once Markov (`timing="markov"`, the paper's student) and once
timed (`timing="hold"`, the default), scores every row on the recipe's evaluation episodes, and
rolls each agent out for the judge (`--timings` picks the designs, `--bc-only` leaves the teacher
and the hybrid out; `--play-rate` has Gopher's students learn from the bot's 60 decisions a
second, and so act at that rate, frame skip 1, everywhere the product plays them
(`agents.control_rate`), instead of the 4-frame agent steps). Gopher trains
BC only (its teacher takes hours on this CPU;
docs/results.md) and scores on `--gopher-episodes` episodes.

Per agent it writes the timing statistics (`agents.behaviour`: action changes per second,
median hold, median reaction) of its rollouts, and the machine judge's rate with the default
pool (`agents.judge.judge_sources`, synthetic machines on): the Markov agents judged together
(the pool before timed students), the timed ones together (after), each against held-out
demonstrator episodes. One JSON per game and seed under `--out`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch

from agents import distill
from agents.behaviour import behaviour
from agents.demonstrations import Demonstrations, record_bot, record_policy
from agents.evaluate import ScoreSummary, evaluate_policy
from agents.judge import at_agent_rate, judge_sources
from agents.pipelines import discrete
from agents.pipelines.common import seed_interval, software_versions
from agents.pipelines.measured import over_seeds
from agents.policy import Policy
from bench.paths import RESULTS_DIR
from games import GAMES, gopher

HYBRID_ALPHA = float(over_seeds()["apple"]["hybrid_alpha"])
"""The Apple table's hybrid (the smallest α of the grid beating the demonstrator), as
docs/results/over-seeds.json records it."""
JUDGE_EPISODES = 20
JUDGE_SEED = 50_000
HELD_OUT_SEED = 60_000
TIMINGS = ("markov", "hold")


def in_time(demos: Demonstrations) -> dict[str, float]:
    """The timing row of a source: action changes per second (mean over episodes), median hold
    and median reaction, in seconds."""
    stats = behaviour(demos)
    return {
        "action_changes_per_s": stats["action_changes_per_s"].mean,
        "hold_median_s": stats["hold_s"].quantiles[0.5],
        "reaction_median_s": stats["reaction_s"].quantiles[0.5],
    }


def rollout(recipe: discrete.DiscreteRecipe, policy: Policy) -> Demonstrations:
    """The judge's episodes of a policy, at its own rate (`agents.control_rate`: a student of
    the 60 Hz play-env frames on the agent env at frame skip 1, its 120 s session 7,200 steps)."""
    spec = GAMES[recipe.game]
    return record_policy(
        policy,
        spec.env_id,
        JUDGE_EPISODES,
        seed=JUDGE_SEED,
        env_kwargs=recipe.eval_env_kwargs or None,
    )


def bot_episodes(
    recipe: discrete.DiscreteRecipe, seed: int, episodes: int, at_play_rate: bool
) -> Demonstrations:
    spec = GAMES[recipe.game]
    make_env = spec.make_play_env if recipe.game == "gopher" else None
    recorded = record_bot(spec, recipe.bot, num_episodes=episodes, seed=seed, make_env=make_env)
    return recorded if at_play_rate else at_agent_rate(recorded)


def summary_dict(summary: ScoreSummary) -> dict[str, float]:
    return dataclasses.asdict(summary)


def run_seed(
    game: str,
    seed: int,
    gopher_episodes: int,
    smoke: bool,
    timings: tuple[str, ...] = TIMINGS,
    teacher_wanted: bool = True,
    at_play_rate: bool = False,
    hybrid_alphas: tuple[float, ...] = (HYBRID_ALPHA,),
    label: str = "",
) -> dict[str, Any]:
    started = time.perf_counter()
    recipe = discrete.RECIPES[game]
    if smoke:
        recipe = discrete.smoke_recipe(recipe)
    recipe = dataclasses.replace(
        recipe,
        dqn=dataclasses.replace(recipe.dqn, seed=seed, device="cpu"),
        distill=dataclasses.replace(recipe.distill, seed=seed, device="cpu"),
    )
    if game == "gopher" and not smoke:
        recipe = dataclasses.replace(
            recipe, episodes=gopher_episodes, eval_num_envs=min(10, gopher_episodes)
        )
    demo_seed, demonstrator_seed = discrete.run_seeds(seed)
    if at_play_rate:
        # The bot's episodes as it played them, 60 decisions a second, as many frames as the
        # recipe's agent steps span.
        demos = record_bot(
            GAMES[game],
            recipe.bot,
            num_steps=recipe.demo_steps * gopher.AGENT_FRAME_SKIP,
            seed=demo_seed,
            make_env=GAMES[game].make_play_env,
        )
    else:
        demos = discrete.record_demonstrations(recipe, seed=demo_seed)
    demonstrator = discrete.score_demonstrator(recipe, seed=demonstrator_seed)
    held_out = bot_episodes(recipe, HELD_OUT_SEED + seed, JUDGE_EPISODES, at_play_rate)
    rows: dict[str, dict[str, Any]] = {
        "demonstrator": {"score": summary_dict(demonstrator), "in_time": in_time(demos)}
    }
    rollouts: dict[str, Demonstrations] = {}
    teacher: Policy | None = None
    temperature = 1.0
    if game == "apple" and teacher_wanted:
        teacher = discrete.train_teacher(recipe).policy
        temperature = discrete.teacher_temperature(teacher, demos.transitions().observations)
        rollouts["DQN"] = rollout(recipe, teacher)
        rows["DQN"] = {
            "score": summary_dict(discrete.evaluate_teacher(recipe, teacher)),
            "in_time": in_time(rollouts["DQN"]),
        }
    alphas = (0.0, *hybrid_alphas) if teacher is not None else (0.0,)
    for timing in timings:
        for alpha in alphas:
            name = f"{'BC' if alpha == 0 else f'hybrid α = {alpha:g}'} ({label or timing})"
            config = dataclasses.replace(
                recipe.distill, alpha=alpha, temperature=temperature, timing=timing
            )
            trained = distill.train(config, demos, teacher=teacher if alpha > 0 else None)
            # Each student plays at the rate it learnt (the demos'), as the product plays it.
            score = evaluate_policy(trained.policy, game, recipe.episodes, **recipe.evaluation())
            rollouts[name] = rollout(recipe, trained.policy)
            rows[name] = {
                "score": summary_dict(score),
                "in_time": in_time(rollouts[name]),
                "train_s": trained.metrics["wall_s"],
            }
            print(f"  {name}: {score.average:.2f}, {rows[name]['in_time']}", flush=True)
    for timing in timings:
        pool = {
            name: episodes
            for name, episodes in rollouts.items()
            if name == "DQN" or name.endswith(f"({label or timing})")
        }
        report = judge_sources(held_out, pool, bootstrap=200, seed=seed)
        for name, judgement in report.judgements.items():
            # The synthetic machines get a row per pool; every other source has its own row.
            row = rows.setdefault(name if name in pool else f"{name} ({timing} pool)", {})
            row.setdefault("judge", {})[timing] = {
                "rate": judgement.rate,
                "interval": list(judgement.interval),
                "human_rate": judgement.human_rate,
                "pairwise": judgement.pairwise,
            }
    return {
        "game": game,
        "seed": seed,
        "demo_steps": demos.num_steps,
        "steps_per_second": gopher.FPS if at_play_rate else None,
        "temperature": temperature,
        "evaluation_episodes": recipe.episodes,
        "judge_episodes": JUDGE_EPISODES,
        "held_out_in_time": in_time(held_out),
        "rows": rows,
        "wall_s": time.perf_counter() - started,
        "software": software_versions(),
    }


def seed_cell(values: list[float], digits: int = 2) -> str:
    """The mean over seeds, with its 95 % t interval when there are two seeds or more."""
    finite = [value for value in values if value == value]
    if not finite:
        return "—"
    if len(finite) == 1:
        return f"{finite[0]:.{digits}f}"
    interval = seed_interval(finite)
    return f"{interval.mean:.{digits}f} [{interval.low:.{digits}f}, {interval.high:.{digits}f}]"


def write_result(path: Path, result: dict[str, Any]) -> None:
    """One run's result as the JSON `table` reads back (its folder made if need be)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float) + "\n")


def table(paths: list[Path]) -> str:
    """The "In time" table of the results page from the JSONs `main` writes: per agent, the mean
    over seeds of its score, action changes per second, median hold and median reaction (each
    with its ratio to the demonstrator's, per seed, then averaged), and the judge's rate."""
    results = [json.loads(path.read_text()) for path in sorted(paths)]
    names = list(dict.fromkeys(name for result in results for name in result["rows"]))
    lines = [
        "| agent | seeds | score | changes/s (× demonstrator) | median hold s (×) "
        "| median reaction s (×) | P(judged human), its pool | held-out demonstrator |",
        "|---|---|---|---|---|---|---|---|",
    ]
    keys = ("action_changes_per_s", "hold_median_s", "reaction_median_s")
    for name in names:
        rows = [result["rows"][name] for result in results if name in result["rows"]]
        demonstrators = [
            result["rows"]["demonstrator"]["in_time"]
            for result in results
            if name in result["rows"]
        ]
        cells = [name, str(len(rows))]
        scores = [row["score"]["average"] for row in rows if "score" in row]
        cells.append(seed_cell(scores, 2) if scores else "—")
        for key in keys:
            values = [row["in_time"][key] for row in rows if "in_time" in row]
            if not values:
                cells.append("—")
                continue
            ratios = [
                row["in_time"][key] / demonstrator[key]
                for row, demonstrator in zip(rows, demonstrators, strict=True)
                if demonstrator[key] > 0
            ]
            ratio = f" ({seed_cell(ratios, 2)}×)" if ratios and name != "demonstrator" else ""
            cells.append(seed_cell(values, 2) + ratio)
        judged = [(pool, row["judge"][pool]) for row in rows for pool in row.get("judge", {})]
        pools = sorted({pool for pool, _ in judged})
        cells.append(
            "; ".join(
                f"{seed_cell([j['rate'] for p, j in judged if p == pool], 2)} ({pool})"
                for pool in pools
            )
            or "—"
        )
        cells.append(
            "; ".join(
                f"{seed_cell([j['human_rate'] for p, j in judged if p == pool], 2)}"
                for pool in pools
            )
            or "—"
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("game", choices=sorted(discrete.RECIPES))
    parser.add_argument(
        "--table", nargs="+", type=Path, help="print the results page's table of these JSONs"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--gopher-episodes", type=int, default=30)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "in-time")
    parser.add_argument("--smoke", action="store_true", help="the smoke recipe: a check in seconds")
    parser.add_argument("--timings", nargs="+", default=list(TIMINGS), help="student designs")
    parser.add_argument("--bc-only", action="store_true", help="no teacher, no hybrid")
    parser.add_argument("--tag", default="", help="added to the JSON files' names")
    parser.add_argument("--alphas", type=float, nargs="+", default=[HYBRID_ALPHA], help="hybrids")
    parser.add_argument("--label", default="", help="the students' label (default: the design)")
    parser.add_argument(
        "--play-rate",
        action="store_true",
        help="Gopher: students learn from and act at the play env's 60 steps/s, not agent steps",
    )
    args = parser.parse_args()
    if args.table:
        print(table(args.table))
        return
    torch.set_num_threads(1)
    for seed in args.seeds:
        print(f"{args.game} seed {seed}", flush=True)
        result = run_seed(
            args.game,
            seed,
            args.gopher_episodes,
            args.smoke,
            tuple(args.timings),
            teacher_wanted=not args.bc_only,
            at_play_rate=args.play_rate,
            hybrid_alphas=tuple(args.alphas),
            label=args.label,
        )
        path = args.out / f"{args.game}{args.tag}-seed-{seed}.json"
        write_result(path, result)
        print(f"  wrote {path} ({result['wall_s']:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
