"""The paper's discrete-action pipeline (Tables 1-2, Fig. 4 and 6) for Apple and Gopher.

One run does everything the paper did, at a CPU-sized budget (`APPLE`, `GOPHER`):

1. `train_teacher`: the DQN teacher (`agents.dqn`);
2. `record_demonstrations`: the game's scripted bot stands in for the human, `demo_steps` agent
   steps of demos (Apple: 16,000 frames, as the paper); `score_demonstrator`: the
   demonstrator's score row from `episodes` further bot episodes;
3. `evaluate_teacher`: the teacher scored over `episodes` episodes (paper: 400 on Apple);
4. `train_students`: the α sweep (`agents.pipelines.sweep`), one student per α, BC at α = 0,
   each scored the same way;
5. `check_shape`: the hybrid picked as the paper did (the smallest α of the grid beating the
   demonstrator) and the paper's ordering checked: DQN > hybrid > demonstrator ≈ BC (within
   15 %), each comparison with its Welch test.

`reproduce` runs the stages in order and returns a `DiscreteResult`. Its seed is the teacher's
(`recipe.dqn.seed`): it also picks the demos' and the demonstrator's episodes (`run_seeds`), so
runs at seeds 0, 1, … are independent repeats whose means and intervals docs/results.md reports
(`bench/paper/orderings_over_seeds.py`).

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

import dataclasses
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents import dqn
from agents.configs import DistillConfig, DQNConfig, EnvSteps, Episodes, NumEnvs, Unit, check_fields
from agents.demonstrations import Demonstrations, gopher_agent_steps, record_bot
from agents.dqn import apple_config, gopher_config
from agents.evaluate import ScoreSummary, evaluate_policy, summarize_demonstrations
from agents.pipelines.common import (
    AgentScore,
    PipelineStopped,
    ShapeCheck,
    check_stop,
    phase_progress,
    report_evaluation,
    welch_test,
)
from agents.pipelines.data_sizes import BC_TOLERANCE
from agents.pipelines.sweep import SweepResult, SweepRow, run_sweep, smallest_alpha_beating
from agents.policy import Policy, save_policy
from agents.training import ProgressCallback, StopCallback, TrainResult
from games import GAMES, gopher

GOPHER_SESSION_STEPS = int(gopher.PLAY_DURATION_S * gopher.FPS) // gopher.AGENT_FRAME_SKIP
DEMO_SEED = 0
DEMONSTRATOR_SEED = 10_000
EVAL_SEED = 20_000
SELECTION_SEED = 30_000
"""The teacher's checkpoints are scored on episodes of their own (`teacher_selection_score`),
never on the evaluation episodes every row is reported on: picking the best of several noisy
scores on the reported episodes would report the luck of the pick."""
RUN_SEED_STRIDE = 1_000
"""A run at seed s (the teacher's and the students' `seed`) records its demos from episode seed
DEMO_SEED + s * RUN_SEED_STRIDE and scores its demonstrator from DEMONSTRATOR_SEED + s * stride,
so that runs at different seeds are independent repeats of the whole experiment (other
demonstrations, another demonstrator sample), while every run scores its agents on the same
evaluation episodes (EVAL_SEED)."""


def run_seeds(seed: int) -> tuple[int, int]:
    """The first episode seeds of a run's demos and of its demonstrator's score row."""
    if seed < 0:
        raise ValueError(f"a run's seed must be at least 0, got {seed}")
    return DEMO_SEED + seed * RUN_SEED_STRIDE, DEMONSTRATOR_SEED + seed * RUN_SEED_STRIDE


@dataclass
class DiscreteRecipe:
    """Every setting of one discrete reproduction."""

    game: str
    heading: str
    """The section of docs/results.md it fills."""
    dqn: DQNConfig
    bot: str
    """The `games.GAMES[game].bots` entry standing in for the human."""
    demo_steps: EnvSteps
    alphas: tuple[Unit, ...]
    distill: DistillConfig
    """The students' settings; α and T are set per student and from the teacher."""
    episodes: Episodes
    """Episodes per score row."""
    eval_num_envs: NumEnvs
    eval_env_kwargs: dict[str, Any] = field(default_factory=dict)
    paper_note: str = ""
    """The paper's figures for this table, in words."""
    teacher_selection_episodes: Episodes = 20
    """Episodes (from `SELECTION_SEED`) each checkpoint of the teacher is scored on when
    `dqn.eval_every` is set; the teacher is then the best-scoring checkpoint, not the last
    iterate (DQN's greedy policy swings between nearby updates, as Gopher's did)."""

    def __post_init__(self) -> None:
        check_fields(self)

    def evaluation(self) -> dict[str, Any]:
        """Keyword arguments of `agents.evaluate.evaluate_policy` for every agent's row."""
        evaluation: dict[str, Any] = {"num_envs": self.eval_num_envs, "seed": EVAL_SEED}
        if self.eval_env_kwargs:
            evaluation["env_kwargs"] = self.eval_env_kwargs
        return evaluation


APPLE = DiscreteRecipe(
    game="apple",
    heading="Apple",
    dqn=apple_config(
        num_envs=64, total_steps=1_500_000, exploration_fraction=0.2, log_interval=100_000
    ),
    bot="humanlike",
    demo_steps=16_000,
    # 0.05 and 0.1: the timed students' hybrids beat the demonstrator from there, and their
    # holds shorten with α (docs/results.md, "In time").
    alphas=(0.0, 0.05, 0.1, 0.2, 0.4, 0.6, 0.8, 0.9, 0.93, 0.96, 1.0),
    distill=DistillConfig(epochs=100),
    episodes=400,
    eval_num_envs=100,
    paper_note=(
        "Paper (Table 1, 400 episodes): human 18.71 ± 2.86, DQN 36.27 ± 5.44, BC 17.57 ± 4.37, "
        "hybrid (α = 0.93) 22.02 ± 3.70."
    ),
)

GOPHER = DiscreteRecipe(
    game="gopher",
    heading="Gopher",
    # Double DQN with 3-step returns on rewards scaled by 1/100, the best of its checkpoints:
    # plain DQN levelled off near the bot's score even at the paper's 2.5e6 steps, this teacher
    # passes it from 1e6 (docs/results.md, Gopher over seeds).
    dqn=gopher_config(
        num_envs=16,
        total_steps=1_000_000,
        buffer_size=300_000,
        learning_starts=10_000,
        exploration_fraction=0.25,
        target_update_interval=8_000,
        batch_size=128,
        learning_rate=2.5e-4,
        hidden_sizes=(128, 128),
        log_interval=50_000,
        double_q=True,
        n_step=3,
        reward_scale=0.01,
        eval_every=100_000,
        env_kwargs={"max_episode_steps": GOPHER_SESSION_STEPS},
    ),
    bot="heuristic",
    demo_steps=16_000,
    alphas=(0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0),
    # The paper's Markov students: on Gopher's 4-frame agent steps the timed ones lost 60 % of
    # BC's score (docs/results.md, "In time").
    distill=DistillConfig(epochs=40, timing="markov"),
    episodes=100,
    eval_num_envs=10,
    eval_env_kwargs={"max_episode_steps": GOPHER_SESSION_STEPS},
    paper_note=(
        "Paper (Table 2, game points on an unstated scale, see docs/games.md): human "
        "23.87 ± 19.81, DQN 40.30 ± 36.81, BC 23.91 ± 23.79, hybrid (α = 0.8) 26.05 ± 24.31; "
        "DQN trained on 1e7 frames."
    ),
)

RECIPES = {"apple": APPLE, "gopher": GOPHER}


def smoke_recipe(recipe: DiscreteRecipe) -> DiscreteRecipe:
    """The same pipeline at a budget of seconds, to check it end to end."""
    return dataclasses.replace(
        recipe,
        dqn=dataclasses.replace(
            recipe.dqn, total_steps=20_000, learning_starts=2_000, log_interval=10_000
        ),
        demo_steps=2_000,
        alphas=(1.0,),
        distill=dataclasses.replace(recipe.distill, epochs=1),
        episodes=4,
        eval_num_envs=2,
        teacher_selection_episodes=2,
    )


@dataclass
class DiscreteResult:
    recipe: DiscreteRecipe
    teacher: TrainResult
    """The DQN's training: the teacher policy, its metrics and learning curve."""
    teacher_file: Path
    num_demo_steps: int
    num_demo_episodes: int
    temperature: float
    agents: list[AgentScore]
    """Demonstrator, teacher, BC and (when one beat the demonstrator) the hybrid, in this order."""
    sweep: SweepResult
    checks: list[ShapeCheck]
    wall_s: float

    def agent(self, name: str) -> AgentScore | None:
        return next((row for row in self.agents if row.agent == name), None)

    @property
    def hybrid(self) -> AgentScore | None:
        return self.agent("hybrid")


def train_teacher(
    recipe: DiscreteRecipe,
    *,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
) -> TrainResult:
    """The DQN teacher, reported in the phase "teacher"; raises `PipelineStopped` if stopped."""
    check_stop(should_stop, "teacher")
    select = recipe.dqn.eval_every > 0
    result = dqn.train(
        recipe.dqn,
        progress=phase_progress(progress, "teacher"),
        should_stop=should_stop,
        evaluate=functools.partial(teacher_selection_score, recipe) if select else None,
    )
    if result.stopped:
        raise PipelineStopped("teacher")
    return result


def teacher_selection_score(recipe: DiscreteRecipe, policy: Policy) -> float:
    """The score the teacher's checkpoints are chosen by: the average over
    `teacher_selection_episodes` episodes from `SELECTION_SEED`, the rows' env settings."""
    evaluation = {
        **recipe.evaluation(),
        "seed": SELECTION_SEED,
        "num_envs": min(recipe.eval_num_envs, recipe.teacher_selection_episodes),
    }
    summary = evaluate_policy(
        policy, recipe.game, num_episodes=recipe.teacher_selection_episodes, **evaluation
    )
    return summary.average


def record_demonstrations(recipe: DiscreteRecipe, seed: int = DEMO_SEED) -> Demonstrations:
    """The bot's `demo_steps` demos as the agent env sees them (Gopher: played at 60 frames/s,
    blocked into agent steps)."""
    spec = GAMES[recipe.game]
    if recipe.game != "gopher":
        return record_bot(spec, recipe.bot, num_steps=recipe.demo_steps, seed=seed)
    frames = record_bot(
        spec,
        recipe.bot,
        num_steps=recipe.demo_steps * gopher.AGENT_FRAME_SKIP,
        seed=seed,
        make_env=spec.make_play_env,
    )
    return Demonstrations(tuple(gopher_agent_steps(episode) for episode in frames))


def score_demonstrator(recipe: DiscreteRecipe, seed: int = DEMONSTRATOR_SEED) -> ScoreSummary:
    """The demonstrator's row: `episodes` fresh bot episodes (Gopher's on the play env)."""
    spec = GAMES[recipe.game]
    make_env: Callable[[], gym.Env] | None = spec.make_play_env if recipe.game == "gopher" else None
    episodes = record_bot(
        spec, recipe.bot, num_episodes=recipe.episodes, seed=seed, make_env=make_env
    )
    return summarize_demonstrations(episodes)


def evaluate_teacher(recipe: DiscreteRecipe, teacher: Policy) -> ScoreSummary:
    return evaluate_policy(teacher, recipe.game, recipe.episodes, **recipe.evaluation())


def teacher_temperature(teacher: Policy, observations: np.ndarray) -> float:
    """A fifth of the median gap between a state's best and median Q-value (module docstring)."""
    q_values = teacher.outputs(observations)
    gaps = q_values.max(dim=1).values - q_values.median(dim=1).values
    return float(gaps.median()) / 5.0


def train_students(
    recipe: DiscreteRecipe,
    demos: Demonstrations,
    teacher: Policy,
    *,
    out_dir: str | Path,
    references: dict[str, float],
    alphas: tuple[float, ...] | None = None,
    temperature: float | None = None,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
) -> SweepResult:
    """The α sweep over `alphas` (default: the recipe's), BC always included, at the teacher's
    temperature (`teacher_temperature` on the demo frames unless given); each student's epochs
    are reported in the phase "α = <α>". `references` are the plot's lines (label → average)."""
    if temperature is None:
        temperature = teacher_temperature(teacher, demos.transitions().observations)
    return run_sweep(
        demos,
        teacher,
        recipe.alphas if alphas is None else alphas,
        out_dir=out_dir,
        references=references,
        distill_config=dataclasses.replace(recipe.distill, temperature=temperature),
        num_episodes=recipe.episodes,
        name=f"{recipe.game}-alpha-sweep",
        evaluation=recipe.evaluation(),
        progress=progress,
        should_stop=should_stop,
    )


def check_shape(
    demonstrator: ScoreSummary,
    teacher: ScoreSummary,
    bc: ScoreSummary,
    hybrid: ScoreSummary | None,
) -> list[ShapeCheck]:
    """The paper's ordering: DQN > hybrid > demonstrator, and BC within `BC_TOLERANCE` of the
    demonstrator. Without a hybrid (no α beat the demonstrator) its two claims fail."""
    bc_gap = (bc.average - demonstrator.average) / demonstrator.average
    return [
        ShapeCheck(
            "teacher_above_hybrid",
            "DQN average > hybrid average",
            hybrid is not None and teacher.average > hybrid.average,
            welch_test(teacher, hybrid) if hybrid is not None else None,
        ),
        ShapeCheck(
            "hybrid_above_demonstrator",
            "hybrid average > demonstrator average",
            hybrid is not None and hybrid.average > demonstrator.average,
            welch_test(hybrid, demonstrator) if hybrid is not None else None,
        ),
        ShapeCheck(
            "bc_near_demonstrator",
            f"BC within {BC_TOLERANCE:.0%} of the demonstrator ({bc_gap:+.1%})",
            abs(bc_gap) <= BC_TOLERANCE,
            welch_test(bc, demonstrator),
        ),
    ]


def score_rows(
    demonstrator: ScoreSummary, teacher: ScoreSummary, sweep: SweepResult
) -> list[AgentScore]:
    """The table's rows: demonstrator, teacher, BC (α = 0) and the hybrid, if one beat the
    demonstrator (the smallest such α)."""
    rows = [
        AgentScore("demonstrator", demonstrator),
        AgentScore("teacher", teacher),
        AgentScore("bc", sweep.bc.summary, alpha=sweep.bc.alpha),
    ]
    hybrid: SweepRow | None = smallest_alpha_beating(sweep.rows, demonstrator.average)
    if hybrid is not None:
        rows.append(AgentScore("hybrid", hybrid.summary, alpha=hybrid.alpha))
    return rows


def reproduce(
    recipe: DiscreteRecipe,
    out_dir: str | Path,
    *,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
) -> DiscreteResult:
    """Every stage in order; the teacher and the students' files, the sweep's CSV and PNG go
    under `out_dir`. Progress comes in the phases "teacher", "demonstrations", "evaluation"
    and "α = <α>"; a stop raises `PipelineStopped` naming the phase it ended."""
    started = time.perf_counter()
    out_dir = Path(out_dir)
    trained = train_teacher(recipe, progress=progress, should_stop=should_stop)
    teacher = trained.policy
    teacher_file = save_policy(teacher, out_dir / "dqn.pt")

    demo_seed, demonstrator_seed = run_seeds(recipe.dqn.seed)
    check_stop(should_stop, "demonstrations")
    demos = record_demonstrations(recipe, seed=demo_seed)
    check_stop(should_stop, "evaluation")
    demonstrator = score_demonstrator(recipe, seed=demonstrator_seed)
    report_evaluation(progress, 1, 2)
    teacher_score = evaluate_teacher(recipe, teacher)
    report_evaluation(progress, 2, 2)

    temperature = teacher_temperature(teacher, demos.transitions().observations)
    sweep = train_students(
        recipe,
        demos,
        teacher,
        out_dir=out_dir,
        references={"demonstrator": demonstrator.average, "DQN": teacher_score.average},
        temperature=temperature,
        progress=progress,
        should_stop=should_stop,
    )
    agents = score_rows(demonstrator, teacher_score, sweep)
    hybrid = next((row.summary for row in agents if row.agent == "hybrid"), None)
    return DiscreteResult(
        recipe=recipe,
        teacher=trained,
        teacher_file=teacher_file,
        num_demo_steps=demos.num_steps,
        num_demo_episodes=len(demos),
        temperature=temperature,
        agents=agents,
        sweep=sweep,
        checks=check_shape(demonstrator, teacher_score, sweep.bc.summary, hybrid),
        wall_s=time.perf_counter() - started,
    )
