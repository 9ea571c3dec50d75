"""The paper's orderings on the mean over seeds: each agent's per-seed averages, their mean with
a 95 % interval across seeds, and a Welch test of every ordering claim on those means.

    python -m bench.paper.orderings_over_seeds --apple-jobs /tmp/apple-seed-1.json ...

Apple and Gopher: seed 0 is the game's table in docs/results.md (`bench.paper.results_discrete`);
every further seed is a `reproduce` job's result (`humanlike jobs show ID --json`,
`--apple-jobs`, `--gopher-jobs`), run with an α grid holding the table's hybrid α (Apple's
`alphas=[0.2]`). A seed whose job has not finished adds the rows it has none of. The seed-0
tables, Gopher's students from more demo steps and the racer's per-seed figures (the runs
docs/results.md and docs/benchmarks.md record) are read from docs/results/over-seeds.json;
nothing here trains. It prints the Markdown docs/results.md quotes.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from agents.evaluate import ScoreSummary, summarize_scores
from agents.pipelines.common import seed_interval, welch_test
from agents.pipelines.data_sizes import BC_TOLERANCE
from agents.pipelines.measured import discrete_seed_averages, over_seeds


@dataclass(frozen=True)
class Agent:
    label: str
    averages: dict[int, float]
    """Per seed, the agent's average over its scored episodes."""
    source: str


MEASURED = over_seeds()
"""docs/results/over-seeds.json: each discrete game's run at seed 0 (its table in
docs/results.md), Gopher's students from more demo steps, the racer's runs."""


def racer_demonstrator() -> ScoreSummary:
    """The racer's demonstrator: the same scored bot episodes in every run (no seed spread)."""
    return ScoreSummary(**MEASURED["racer"]["demonstrator"])


def racer_agents() -> tuple[Agent, ...]:
    """The racer's per-seed figures, from the runs docs/results.md and docs/benchmarks.md
    record."""
    return tuple(
        Agent(agent["label"], dict(enumerate(agent["averages"])), agent["source"])
        for agent in MEASURED["racer"]["agents"]
    )


def gopher_more_demos(student: str) -> tuple[Agent, ...]:
    """Gopher's `student` ("hybrid" at the table's α, or "bc") from more demo steps than the
    recipe's, per seed with that seed's own teacher, demos and evaluation episodes
    (`bench.paper.gopher_demo_frames`); its demonstrator is the seed's `reproduce` row."""
    gopher = MEASURED["gopher"]
    alpha = float(gopher["hybrid_alpha"])
    labels = {"hybrid": f"hybrid α = {alpha:g}", "bc": "BC (α = 0)"}
    return tuple(
        Agent(
            f"{labels[student]} from {row['demo_steps']:,} demo steps",
            dict(enumerate(row["averages"])),
            f"bench.paper.gopher_demo_frames --demo-steps {row['demo_steps']} --alphas {alpha:g} "
            "with each seed's teacher",
        )
        for row in gopher["more_demos"]
        if row["student"] == student
    )


def discrete_agents(game: str, job_files: list[Path], bot: str) -> dict[str, Agent]:
    """Per-seed averages of a discrete game: seed 0 from its table, the others from reproduce
    results, the hybrid being each run's student at the table's hybrid α."""
    measured = MEASURED[game]
    hybrid_alpha = float(measured["hybrid_alpha"])
    try:
        averages = discrete_seed_averages(measured["seed_0"], job_files, hybrid_alpha)
    except ValueError as error:
        raise SystemExit(str(error)) from None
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
    racer = racer_agents()
    ddpg, hybrid, gail, hybrid_near, gail_near, ddpg_near, _ = racer
    demonstrator = racer_demonstrator()
    lines = table(list(racer))
    lines += [
        f"| demonstrator (`humanlike` bot) | every run, the same 20 episodes | "
        f"{demonstrator.average:.1f} | {demonstrator.average:.2f} ± "
        f"{demonstrator.std:.2f} (episodes) | — |",
        "",
    ]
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
    apple = discrete_agents("apple", args.apple_jobs, "humanlike")
    print("\n".join(["### Apple over seeds", "", *discrete_section(apple)]))
    print()
    print("\n".join(["### Racer over seeds", "", *racer_section()]))
    if MEASURED["gopher"]["seed_0"] or args.gopher_jobs:
        gopher = discrete_agents("gopher", args.gopher_jobs, "heuristic")
        print()
        lines = discrete_section(
            gopher, more=gopher_more_demos("hybrid"), more_bc=gopher_more_demos("bc")
        )
        print("\n".join(["### Gopher over seeds", "", *lines]))


if __name__ == "__main__":
    main()
