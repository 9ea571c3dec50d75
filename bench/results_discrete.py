"""Reproduce the paper's discrete-action results (Tables 1-2, Fig. 4 and 6) and write them to
`docs/results.md` (`## Apple`, `## Gopher`), with the α-sweep CSV and plot in `docs/results/`.

    nice -n 10 python -m bench.results_discrete apple
    nice -n 10 python -m bench.results_discrete gopher

One run does everything the paper did, at a CPU-sized budget:

1. train the DQN teacher (`agents.dqn`);
2. let the game's scripted bot stand in for the human: demos of `demo_steps` agent steps
   (Apple: 16,000 frames, as the paper), and the demonstrator's score row from
   `episodes` further bot episodes;
3. score the teacher over `episodes` episodes (paper: 400 on Apple);
4. sweep α (`agents.sweep`): one student per α, BC at α = 0, each scored the same way;
5. pick the hybrid as the paper did (the smallest α of the grid beating the demonstrator) and
   check the paper's ordering: DQN > hybrid > demonstrator ≈ BC (within 15 %).

Temperature: the paper does not state T. Softmax(Q/T) depends on the scale of Q, which differs
by orders of magnitude between games, so T is set from the teacher itself: a fifth of the median
gap, over the demo frames, between the best and the median Q-value of a state (best action then
e^5 ≈ 150 times as likely as a middling one; near-equal actions stay near-equal).

Gopher: the bot plays the 60 frames/s play env (sessions capped at 120 s) and its demos are
blocked into agent steps at frame skip 4 by `games.gopher.demo_to_agent_steps`; agents are scored
on the agent env capped at the same 120 s (1,800 agent steps), so every row plays the same game
length.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.demonstrations import Demonstrations, record_bot
from agents.distill import DistillConfig
from agents.dqn import DQNConfig, apple_config, gopher_config, train
from agents.evaluate import ScoreSummary, evaluate_policy, summarize_demonstrations
from agents.policy import Policy, save_policy
from agents.sweep import run_sweep, smallest_alpha_beating
from bench.doc_sections import replace_section
from games import GAMES, gopher

ROOT = Path(__file__).resolve().parent.parent
RESULTS_MD = ROOT / "docs" / "results.md"
FIGURES = ROOT / "docs" / "results"
ARTIFACTS = ROOT / "bench" / "out"
BC_TOLERANCE = 0.15
GOPHER_SESSION_STEPS = int(gopher.PLAY_DURATION_S * gopher.FPS) // gopher.AGENT_FRAME_SKIP


@dataclass
class Reproduction:
    game: str
    heading: str
    dqn: DQNConfig
    bot: str
    demo_steps: int
    alphas: tuple[float, ...]
    distill: DistillConfig
    episodes: int
    eval_num_envs: int
    eval_env_kwargs: dict[str, Any] = field(default_factory=dict)
    paper_note: str = ""


APPLE = Reproduction(
    game="apple",
    heading="Apple",
    dqn=apple_config(
        num_envs=64, total_steps=1_500_000, exploration_fraction=0.2, log_interval=100_000
    ),
    bot="humanlike",
    demo_steps=16_000,
    alphas=(0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 0.93, 0.96, 1.0),
    distill=DistillConfig(epochs=100),
    episodes=400,
    eval_num_envs=100,
    paper_note=(
        "Paper (Table 1, 400 episodes): human 18.71 ± 2.86, DQN 36.27 ± 5.44, BC 17.57 ± 4.37, "
        "hybrid (α = 0.93) 22.02 ± 3.70."
    ),
)

GOPHER = Reproduction(
    game="gopher",
    heading="Gopher",
    dqn=gopher_config(
        num_envs=16,
        total_steps=300_000,
        buffer_size=300_000,
        learning_starts=10_000,
        exploration_fraction=0.25,
        target_update_interval=8_000,
        batch_size=128,
        learning_rate=2.5e-4,
        hidden_sizes=(128, 128),
        log_interval=50_000,
        env_kwargs={"max_episode_steps": GOPHER_SESSION_STEPS},
    ),
    bot="heuristic",
    demo_steps=16_000,
    alphas=(0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0),
    distill=DistillConfig(epochs=40),
    episodes=30,
    eval_num_envs=10,
    eval_env_kwargs={"max_episode_steps": GOPHER_SESSION_STEPS},
    paper_note=(
        "Paper (Table 2, game points on an unstated scale, see docs/games.md): human "
        "23.87 ± 19.81, DQN 40.30 ± 36.81, BC 23.91 ± 23.79, hybrid (α = 0.8) 26.05 ± 24.31; "
        "DQN trained on 1e7 frames."
    ),
)

REPRODUCTIONS = {"apple": APPLE, "gopher": GOPHER}


def teacher_temperature(teacher: Policy, observations: np.ndarray) -> float:
    """A fifth of the median gap between a state's best and median Q-value (module docstring)."""
    q_values = teacher.outputs(observations)
    gaps = q_values.max(dim=1).values - q_values.median(dim=1).values
    return float(gaps.median()) / 5.0


def demos_on_agent_steps(reproduction: Reproduction, num_steps: int, seed: int) -> Demonstrations:
    """The bot's demos as the agent env sees them (Gopher: played at 60 frames/s, blocked)."""
    spec = GAMES[reproduction.game]
    if reproduction.game != "gopher":
        return record_bot(spec, reproduction.bot, num_steps=num_steps, seed=seed)
    frames = record_bot(
        spec,
        reproduction.bot,
        num_steps=num_steps * gopher.AGENT_FRAME_SKIP,
        seed=seed,
        make_env=spec.make_play_env,
    )
    episodes = []
    for episode in frames:
        steps = gopher.demo_to_agent_steps(
            episode.observations,
            episode.actions.astype(np.int64),
            episode.rewards,
            episode.terminations,
            episode.truncations,
        )
        # The per-frame infos do not survive the blocking; the episode's score does.
        episodes.append(
            dataclasses.replace(
                episode,
                observations=steps.observations,
                actions=steps.actions,
                rewards=steps.rewards,
                terminations=steps.terminations,
                truncations=steps.truncations,
                infos=(),
                metadata={**episode.metadata, "frame_skip": gopher.AGENT_FRAME_SKIP},
            )
        )
    return Demonstrations(tuple(episodes))


def demonstrator_summary(reproduction: Reproduction, seed: int) -> ScoreSummary:
    spec = GAMES[reproduction.game]
    make_env: Callable[[], gym.Env] | None = (
        spec.make_play_env if reproduction.game == "gopher" else None
    )
    episodes = record_bot(
        spec, reproduction.bot, num_episodes=reproduction.episodes, seed=seed, make_env=make_env
    )
    return summarize_demonstrations(episodes)


def _table_row(label: str, summary: ScoreSummary | dict[str, Any]) -> str:
    row = summary.as_row() if isinstance(summary, ScoreSummary) else summary
    return (
        f"| {label} | {row['max']:.0f} | {row['min']:.0f} | {row['average']:.2f} | "
        f"{row['std']:.2f} |"
    )


def reproduce(reproduction: Reproduction, figures: Path) -> str:
    """Run the whole reproduction; return the Markdown body of the game's results section."""
    started = time.perf_counter()
    out_dir = ARTIFACTS / reproduction.game

    trained = train(reproduction.dqn)
    teacher, dqn_history = trained.policy, trained.curve
    dqn_seconds = dqn_history[-1]["seconds"]
    save_policy(teacher, out_dir / "dqn.pt")
    print(f"DQN: {dqn_history[-1]}", flush=True)

    demos = demos_on_agent_steps(reproduction, reproduction.demo_steps, seed=0)
    demonstrator = demonstrator_summary(reproduction, seed=10_000)
    evaluation = {"num_envs": reproduction.eval_num_envs, "seed": 20_000}
    if reproduction.eval_env_kwargs:
        evaluation["env_kwargs"] = reproduction.eval_env_kwargs
    dqn = evaluate_policy(teacher, reproduction.game, reproduction.episodes, **evaluation)
    print(f"demonstrator {demonstrator}\nDQN {dqn}", flush=True)

    temperature = teacher_temperature(teacher, demos.transitions().observations)
    distill_config = dataclasses.replace(reproduction.distill, temperature=temperature)
    sweep = run_sweep(
        demos,
        teacher,
        reproduction.alphas,
        out_dir=out_dir,
        references={"demonstrator": demonstrator.average, "DQN": dqn.average},
        distill_config=distill_config,
        num_episodes=reproduction.episodes,
        name=f"{reproduction.game}-alpha-sweep",
        evaluation=evaluation,
    )
    figures.mkdir(parents=True, exist_ok=True)
    csv_copy = shutil.copy(sweep.csv_path, figures / sweep.csv_path.name)
    png_copy = shutil.copy(sweep.png_path, figures / sweep.png_path.name)

    bc = sweep.rows[0]
    hybrid = smallest_alpha_beating(sweep.rows, demonstrator.average)
    bc_gap = (bc["average"] - demonstrator.average) / demonstrator.average
    lines = [
        f"Measured by `nice -n 10 python -m bench.results_discrete {reproduction.game}` "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, 2-core CPU shared with other "
        f"work, no GPU; whole run {(time.perf_counter() - started) / 60:.1f} min). "
        f"The `{reproduction.bot}` bot stands in for the human. Scores are the game's `score` "
        f"over {reproduction.episodes} episodes per row (Std: population).",
        "",
        "| Agent | Max | Min | Average | Std |",
        "|---|---|---|---|---|",
        _table_row(f"Demonstrator (`{reproduction.bot}` bot)", demonstrator),
        _table_row("DQN (RL)", dqn),
        _table_row("Behavior Cloning (IL, α = 0)", bc),
    ]
    if hybrid is not None:
        lines.append(_table_row(f"Hybrid (RL+IL), α = {hybrid['alpha']:g}", hybrid))
    ordering = [
        ("DQN average > hybrid average", hybrid is not None and dqn.average > hybrid["average"]),
        (
            "hybrid average > demonstrator average",
            hybrid is not None and hybrid["average"] > demonstrator.average,
        ),
        (
            f"BC within {BC_TOLERANCE:.0%} of the demonstrator ({bc_gap:+.1%})",
            abs(bc_gap) <= BC_TOLERANCE,
        ),
    ]
    lines += [
        "",
        "The paper's ordering (hybrid = smallest α of the grid beating the demonstrator):",
        "",
        *(f"- {claim}: {'yes' if holds else 'NO'}" for claim, holds in ordering),
        "",
        reproduction.paper_note,
        "",
        f"α sweep ([CSV](results/{Path(csv_copy).name}), plot below); students: "
        f"{', '.join(f'{key}={value}' for key, value in _student_settings(distill_config))}; "
        f"{demos.num_steps:,} demo steps in {len(demos)} episodes.",
        "",
        "| α | Max | Min | Average | Std | best test accuracy | train s |",
        "|---|---|---|---|---|---|---|",
        *(
            f"| {row['alpha']:g} | {row['max']:.0f} | {row['min']:.0f} | {row['average']:.2f} | "
            f"{row['std']:.2f} | {row['test_accuracy']:.3f} | {row['train_seconds']:.0f} |"
            for row in sweep.rows
        ),
        "",
        f"![{reproduction.heading}: score against α](results/{Path(png_copy).name})",
        "",
        f"DQN teacher: {reproduction.dqn.total_steps:,} env steps "
        f"({_frames(reproduction)}) in {dqn_seconds:.0f} s of training "
        f"({dqn_history[-1]['steps_per_second']:,.0f} env steps/s), {_dqn_settings(reproduction)}.",
    ]
    if reproduction.game == "gopher":
        lines += ["", paper_budget_note(dqn_history[-1]["steps_per_second"])]
    return "\n".join(lines)


PAPER_GOPHER_FRAMES = 10_010_000
ASSUMED_GPU_UPDATE_S = 0.002
"""Not measured (no GPU here): a Nature-CNN DQN update at batch 32 on one current GPU."""
ALE_STEPS_PER_CORE = 1_900
"""ALE/Gopher-v5 steps per second on one core of this machine, measured once with ALE alone."""


def paper_budget_note(steps_per_second: float) -> str:
    """What the paper's Gopher budget costs: measured rate here, estimated rate on a GPU."""
    paper_steps = PAPER_GOPHER_FRAMES // gopher.AGENT_FRAME_SKIP
    updates = paper_steps // 4
    gpu_minutes = (updates * ASSUMED_GPU_UPDATE_S + paper_steps / (8 * ALE_STEPS_PER_CORE)) / 60
    return (
        f"The paper's {PAPER_GOPHER_FRAMES:.4g} frames are {paper_steps:,} agent steps: at this "
        f"run's {steps_per_second:,.0f} env steps/s (RAM, MLP, this CPU) that is "
        f"{paper_steps / steps_per_second / 3600:.1f} h here. On frames the CNN dominates: SB3's "
        "CNN DQN runs at 24–78 steps/s on this CPU (measured once, before this project's own DQN "
        "existed), "
        f"{paper_steps / 78 / 3600:.0f}–{paper_steps / 24 / 3600:.0f} h. Estimate for one GPU "
        f"(not measured, no GPU here): {updates:,} updates (one per 4 steps) at an assumed "
        f"{ASSUMED_GPU_UPDATE_S * 1e3:.0f} ms plus ALE at {ALE_STEPS_PER_CORE:,} steps/s per "
        f"core on 8 cores: about {gpu_minutes:.0f} min."
    )


def _frames(reproduction: Reproduction) -> str:
    if reproduction.game == "gopher":
        frames = reproduction.dqn.total_steps * gopher.AGENT_FRAME_SKIP
        return f"{frames:,} frames at frame skip 4; the paper used 1.001e7"
    return "one frame per step; the paper used 8e6"


def _dqn_settings(reproduction: Reproduction) -> str:
    config = reproduction.dqn
    return (
        f"{config.num_envs} games at once, replay {config.buffer_size:,}, ε "
        f"{config.start_epsilon} → {config.end_epsilon} over {config.exploration_fraction:.0%} of "
        f"the steps, MLP {list(config.hidden_sizes)}, lr {config.learning_rate:g}, batch "
        f"{config.batch_size}, γ {config.gamma}, target copied every "
        f"{config.target_update_interval:,} steps"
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


def smoke_test(reproduction: Reproduction) -> Reproduction:
    """The same pipeline at a budget of seconds, to check it end to end."""
    return dataclasses.replace(
        reproduction,
        dqn=dataclasses.replace(
            reproduction.dqn, total_steps=20_000, learning_starts=2_000, log_interval=10_000
        ),
        demo_steps=2_000,
        alphas=(1.0,),
        distill=dataclasses.replace(reproduction.distill, epochs=1),
        episodes=4,
        eval_num_envs=2,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("game", choices=sorted(REPRODUCTIONS))
    parser.add_argument(
        "--smoke", action="store_true", help="tiny budgets; print the section, write nothing"
    )
    arguments = parser.parse_args()
    torch.set_num_threads(1)
    reproduction = REPRODUCTIONS[arguments.game]
    if arguments.smoke:
        print(reproduce(smoke_test(reproduction), figures=ARTIFACTS / "smoke"))
        return
    body = reproduce(reproduction, figures=FIGURES)
    replace_section(RESULTS_MD, reproduction.heading, body, title="Results")
    print(body)


if __name__ == "__main__":
    main()
