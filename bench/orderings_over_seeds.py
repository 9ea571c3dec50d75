"""The paper's orderings on the mean over seeds: each agent's per-seed averages, their mean with
a 95 % interval across seeds, and a Welch test of every ordering claim on those means.

    python -m bench.orderings_over_seeds --apple-jobs /tmp/apple-seed-1.json ...

Apple and Gopher: seed 0 is the game's table in docs/results.md (`bench.results_discrete`);
every further seed is a `reproduce` job's result (`humanlike jobs show ID --json`,
`--apple-jobs`, `--gopher-jobs`), run with an α grid holding the table's hybrid α (Apple's
`alphas=[0.2]`). A seed whose job has not finished adds the rows it has none of. The racer's
per-seed figures are the runs docs/results.md and docs/benchmarks.md already record (`RACER`);
nothing here trains. It prints the Markdown docs/results.md quotes.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from agents.evaluate import ScoreSummary, summarize_scores
from agents.pipelines.common import seed_interval, welch_test
from agents.pipelines.discrete import BC_TOLERANCE


@dataclass(frozen=True)
class Agent:
    label: str
    averages: dict[int, float]
    """Per seed, the agent's average over its scored episodes."""
    source: str


APPLE_SEED_0 = {
    "demonstrator": 19.18,
    "teacher": 42.09,
    "bc": 16.94,
    "hybrid": 21.10,
}
"""docs/results.md's Apple table (2026-12-14, hybrid α = 0.2), the run at seed 0."""

RACER_DEMONSTRATOR = ScoreSummary(episodes=20, max=99.6, min=78.9, average=90.1, std=6.2)
"""The racer's demonstrator: the same 20 scored bot episodes in every run (no seed spread)."""

RACER_DDPG_NEAR = (113.1, 115.9, 122.2, 118.3, 125.5)
"""The Racer table's teacher recipe (`bench.reproduce_racer --train-teacher-only --ddpg-steps
400000 --nearest-obstacles 2 --seed N`), scored on the 20 scored episodes: seed 0 is the table's
teacher, the others trained on 2026-12-23."""

RACER: tuple[Agent, ...] = (
    Agent(
        "DDPG, 150,000 steps, final actor",
        dict(enumerate((80.0, 98.8, 97.1, 96.2, 102.9, 76.6, 98.4))),
        "docs/benchmarks.md, Training (continuous): staggered cars, noisy warm-up",
    ),
    Agent(
        "hybrid α = 0.5",
        dict(enumerate((95.9, 96.1, 74.5, 75.3, 80.6))),
        "docs/results.md, Racer: other runs, More seeds",
    ),
    Agent(
        "GAIL (α = 0)",
        dict(enumerate((89.2, 82.3, 78.0, 83.5, 85.5))),
        "docs/results.md, Racer: other runs, More seeds",
    ),
    Agent(
        "hybrid α = 0.5, nearest_obstacles 2",
        dict(enumerate((87.6, 94.4, 101.7, 77.1, 88.9))),
        "docs/results.md, Racer: other runs, The nearest obstacles in the observation",
    ),
    Agent(
        "GAIL (α = 0), nearest_obstacles 2",
        dict(enumerate((86.2, 86.2, 80.7, 86.3, 87.0))),
        "bench.reproduce_racer --gail-only --nearest-obstacles 2 --seed N (2026-12-23)",
    ),
    Agent(
        "DDPG, 400,000 steps, best checkpoint, nearest_obstacles 2",
        dict(enumerate(RACER_DDPG_NEAR)),
        "docs/results.md, Racer (seed 0) and Racer over seeds (seeds 1–4)",
    ),
    Agent(
        "hybrid α = 0.5, TRPO batches of 8,192",
        dict(enumerate((83.9, 84.2, 76.7, 77.3, 96.5))),
        "docs/results.md, Racer: other runs, Larger TRPO batches",
    ),
)


GOPHER_SEED_0 = {
    "demonstrator": 960.40,
    "teacher": 2124.40,
    "bc": 151.80,
    "hybrid": 848.20,
}
"""docs/results.md's Gopher table (2026-12-23), the run at seed 0; its hybrid is α = 0.4."""

GOPHER_HYBRID_ALPHA = 0.4
"""Gopher's hybrid over seeds: no α of the seed-0 grid beat the demonstrator, so the paper's
rule (the smallest α that does) picks none; α = 0.4 scored highest of the grid."""


def gopher_from_demo_steps(student: str, demo_steps: int, averages: tuple[float, ...]) -> Agent:
    """A Gopher `student` ("hybrid" at `GOPHER_HYBRID_ALPHA`, or "bc") from `demo_steps` demo
    steps instead of the recipe's 16,000, per seed with that seed's own teacher, demos and
    evaluation episodes (`bench.gopher_demo_frames`); its demonstrator is the seed's `reproduce`
    row."""
    labels = {"hybrid": f"hybrid α = {GOPHER_HYBRID_ALPHA:g}", "bc": "BC (α = 0)"}
    return Agent(
        f"{labels[student]} from {demo_steps:,} demo steps",
        dict(enumerate(averages)),
        f"bench.gopher_demo_frames --demo-steps {demo_steps} --alphas {GOPHER_HYBRID_ALPHA:g} "
        "with each seed's teacher",
    )


GOPHER_MORE_DEMOS_HYBRID = (
    gopher_from_demo_steps("hybrid", 64_000, (1021.0, 863.6, 860.0, 878.4, 989.2)),
    gopher_from_demo_steps("hybrid", 128_000, (1214.4, 923.4, 1060.8, 892.6, 1020.8)),
    gopher_from_demo_steps("hybrid", 256_000, (1222.0, 1038.2, 1018.6, 863.0, 1008.2)),
)
"""Gopher's hybrid from 4, 8 and 16 times the recipe's demo frames (2026-12-23, the same install
as the `reproduce` jobs: their students at 16,000 steps came out as before at every seed)."""

GOPHER_MORE_DEMOS_BC = (
    gopher_from_demo_steps("bc", 128_000, (386.8, 492.6, 410.0, 402.6, 440.0)),
    gopher_from_demo_steps("bc", 256_000, (609.0, 587.8, 641.8, 526.0, 523.6)),
)
"""Gopher's behaviour cloning from the same 128,000 and 256,000 demo steps as the hybrids."""


def discrete_agents(
    seed_0: dict[str, float], job_files: list[Path], bot: str, hybrid_alpha: float
) -> dict[str, Agent]:
    """Per-seed averages of a discrete game: seed 0 from its table, the others from reproduce
    results, the hybrid being each run's student at the table's `hybrid_alpha`."""
    averages: dict[str, dict[int, float]] = {name: {0: value} for name, value in seed_0.items()}
    for path in job_files:
        job = json.loads(path.read_text())
        if job.get("status") != "succeeded":
            raise SystemExit(f"{path}: job {job.get('id')} is {job.get('status')}, not succeeded")
        seed = int(job["params"]["seed"])
        for row in job["result"]["agents"]:
            if row["agent"] != "hybrid":
                averages.setdefault(row["agent"], {})[seed] = float(row["average"])
        for student in job["result"]["students"]:
            if student["alpha"] == hybrid_alpha:
                averages.setdefault("hybrid", {})[seed] = float(student["average"])
    labels = {
        "demonstrator": f"demonstrator (`{bot}` bot)",
        "teacher": "DQN",
        "bc": "BC (α = 0)",
        "hybrid": f"hybrid α = {hybrid_alpha:g}",
    }
    return {
        name: Agent(labels[name], averages[name], "reproduce jobs")
        for name in labels
        if name in averages
    }


def row(agent: Agent) -> str:
    seeds = sorted(agent.averages)
    values = ", ".join(f"{agent.averages[seed]:.1f}" for seed in seeds)
    if len(seeds) < 2:
        return f"| {agent.label} | {len(seeds)} | {values} | — | — |"
    interval = seed_interval([agent.averages[seed] for seed in seeds])
    return (
        f"| {agent.label} | {interval.seeds} | {values} | {interval.mean:.2f} ± {interval.sd:.2f} "
        f"| [{interval.low:.1f}, {interval.high:.1f}] |"
    )


def over_seeds(agent: Agent) -> ScoreSummary:
    return summarize_scores(list(agent.averages.values()))


def check(claim: str, first: ScoreSummary, second: ScoreSummary, holds: bool) -> str:
    test = welch_test(first, second)
    p_text = "p < 0.001" if test.p_value < 0.001 else f"p = {test.p_value:.3f}"
    return (
        f"- {claim}: {'yes' if holds else 'NO'} (difference {test.difference:+.2f}, Welch t = "
        f"{test.t:.2f}, {p_text}{', significant' if test.significant else ''})"
    )


def bc_check(label: str, bc: ScoreSummary, demonstrator: ScoreSummary) -> str:
    """The paper's "BC ≈ demonstrator": within `BC_TOLERANCE` of it on the means."""
    gap = (bc.average - demonstrator.average) / demonstrator.average
    return check(
        f"{label} mean within {BC_TOLERANCE:.0%} of the demonstrator's ({gap:+.1%})",
        bc,
        demonstrator,
        abs(gap) <= BC_TOLERANCE,
    )


def table(agents: list[Agent]) -> list[str]:
    lines = [
        "| agent | seeds | per-seed averages | mean ± sd over seeds | 95 % interval of the mean |",
        "|---|---|---|---|---|",
    ]
    return lines + [row(agent) for agent in agents]


def discrete_section(
    agents: dict[str, Agent], more: tuple[Agent, ...] = (), more_bc: tuple[Agent, ...] = ()
) -> list[str]:
    """The table and the paper's three claims on the means; each of `more` (a further hybrid)
    is a row of the table checked to beat the demonstrator, each of `more_bc` (a further BC) a
    row checked to come within `BC_TOLERANCE` of it."""
    lines = table([*agents.values(), *more_bc, *more])
    if min(len(agent.averages) for agent in agents.values()) < 2:
        return [*lines, "", "Fewer than two seeds of some agent: no check on the means."]
    demonstrator, teacher, bc = (
        over_seeds(agents[name]) for name in ("demonstrator", "teacher", "bc")
    )
    hybrid = over_seeds(agents["hybrid"])
    return [
        *lines,
        "",
        check("DQN mean > hybrid mean", teacher, hybrid, teacher.average > hybrid.average),
        check(
            "hybrid mean > demonstrator mean",
            hybrid,
            demonstrator,
            hybrid.average > demonstrator.average,
        ),
        bc_check("BC", bc, demonstrator),
        *(bc_check(student.label, over_seeds(student), demonstrator) for student in more_bc),
        *(
            check(
                f"{student.label} mean > demonstrator mean",
                over_seeds(student),
                demonstrator,
                over_seeds(student).average > demonstrator.average,
            )
            for student in more
        ),
    ]


def racer_section() -> list[str]:
    ddpg, hybrid, gail, hybrid_near, gail_near, ddpg_near, _ = RACER
    lines = table(list(RACER))
    lines += [
        f"| demonstrator (`humanlike` bot) | every run, the same 20 episodes | "
        f"{RACER_DEMONSTRATOR.average:.1f} | {RACER_DEMONSTRATOR.average:.2f} ± "
        f"{RACER_DEMONSTRATOR.std:.2f} (episodes) | — |",
        "",
    ]
    demonstrator = RACER_DEMONSTRATOR
    for name, teacher, student, imitator in (
        ("plain observation", ddpg, hybrid, gail),
        ("nearest_obstacles 2", ddpg_near, hybrid_near, gail_near),
    ):
        t, h, g = over_seeds(teacher), over_seeds(student), over_seeds(imitator)
        lines += [
            f"On the means, {name}:",
            "",
            check("DDPG mean > hybrid α = 0.5 mean", t, h, t.average > h.average),
            check(
                "hybrid α = 0.5 mean > demonstrator",
                h,
                demonstrator,
                h.average > demonstrator.average,
            ),
            check("demonstrator ≥ GAIL mean", demonstrator, g, demonstrator.average >= g.average),
            check("hybrid α = 0.5 mean > GAIL mean", h, g, h.average > g.average),
            "",
        ]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--apple-jobs", type=Path, nargs="*", default=[])
    parser.add_argument("--gopher-jobs", type=Path, nargs="*", default=[])
    args = parser.parse_args()
    apple = discrete_agents(APPLE_SEED_0, args.apple_jobs, "humanlike", 0.2)
    print("\n".join(["### Apple over seeds", "", *discrete_section(apple)]))
    print()
    print("\n".join(["### Racer over seeds", "", *racer_section()]))
    if GOPHER_SEED_0 or args.gopher_jobs:
        gopher = discrete_agents(GOPHER_SEED_0, args.gopher_jobs, "heuristic", GOPHER_HYBRID_ALPHA)
        print()
        lines = discrete_section(
            gopher,
            more=GOPHER_MORE_DEMOS_HYBRID,
            more_bc=GOPHER_MORE_DEMOS_BC,
        )
        print("\n".join(["### Gopher over seeds", "", *lines]))


if __name__ == "__main__":
    main()
