"""The shape of the paper's TORCS results (its Table 3 and Fig. 8) on the racer, §4.3's steps:

1. `record_human`: the human stand-in, the racer's `humanlike` bot played through the racer's key
   map exactly as a person's keys are, `demo_episodes` episodes of 60 s (the paper recorded 220
   people's episodes; far fewer here, on a CPU);
2. `train_teacher`: the RL teacher, DDPG (`agents.ddpg`) for `ddpg_steps` env steps (paper
   1e7), its actor chosen among evaluations on selection episodes (other seeds than the scored
   ones); or a saved teacher loaded from `teacher`;
3. `record_teacher_demos`: τ_RL, the teacher's trajectories, `teacher_episodes` episodes, with
   Gaussian noise of σ `teacher_noise` on its actions (0: its deterministic policy; the paper
   does not say);
4. `train_students`: GAIL (α = 0, human demos only, `gail_steps` env steps) and the hybrids of
   Eq. (1) for each other α of `alphas` (`hybrid_steps`; by default 1.5 times GAIL's, the
   paper's 7.5e6 against 5e6), with a TRPO generator, their discriminator regularised by a
   gradient penalty of weight `gradient_penalty` (0: the paper's unregularised one);
5. every agent, and the demonstrator on fresh episodes (`score_demonstrator`), is scored on
   `eval_episodes` racer episodes (the paper's metric: mean metres per 5 s window, 0 for a
   window with a crash or with the car off the track) as Max, Min, Average, Std, and how it
   steers is measured (`SteeringStyle`);
6. `check_shape`: the paper's shape, DDPG > hybrid α = 0.5 > demonstrator ≥ GAIL on average, each
   comparison with its Welch test.

`reproduce` runs them in order and returns a `RacerResult`; `write_sweep_csv` and `plot_sweep`
write Fig. 8's α sweep. The recipe (`RacerRecipe`, `smoke_recipe`) and the seeds live in
`agents.pipelines.racer_recipe`, free of torch, and are re-exported here.
"""

from __future__ import annotations

import csv
import functools
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from agents import ddpg, gail
from agents.continuous import action_to_unit
from agents.demonstrations import Demonstrations, record_bot, record_policy
from agents.evaluate import ScoreSummary, evaluate_policy, summarize_scores
from agents.pipelines.common import (
    AgentScore,
    PipelineStopped,
    ShapeCheck,
    check_stop,
    phase_progress,
    report_evaluation,
    welch_test,
)
from agents.pipelines.racer_recipe import (
    ENV_ID,
    EVAL_NUM_ENVS,
    EVAL_SEED,
    PAPER_HYBRID_ALPHA,
    SELECTION_SEED,
    STYLE_SEED,
    RacerRecipe,
)
from agents.pipelines.racer_recipe import SELECTION_EPISODES as SELECTION_EPISODES
from agents.pipelines.racer_recipe import smoke_recipe as smoke_recipe
from agents.pipelines.sweep import alpha_phase
from agents.policy import Policy, load_policy, save_policy
from agents.training import Progress, ProgressCallback, StopCallback
from games import GAMES


@dataclass(frozen=True)
class SteeringStyle:
    """How a driver steers: the share of steps at full lock (|steering| > 0.95) and how often
    per second the steering changes side (sign changes outside a ±0.05 dead band)."""

    full_lock: float
    side_changes_per_s: float

    @classmethod
    def of(cls, actions: np.ndarray, fps: int) -> SteeringStyle:
        """Of unit-box actions (steering first)."""
        steering = actions[:, 0]
        signs = np.sign(steering[np.abs(steering) > 0.05])
        changes = int(np.count_nonzero(np.diff(signs)))
        return cls(
            full_lock=float(np.mean(np.abs(steering) > 0.95)),
            side_changes_per_s=changes / (len(steering) / fps),
        )

    def __str__(self) -> str:
        return (
            f"{self.full_lock:.0%} of steps at full lock, "
            f"{self.side_changes_per_s:.1f} side changes/s"
        )


@dataclass
class RacerTeacher:
    policy: Policy
    loaded_from: Path | None
    """The policy file it was loaded from; None when this run trained it."""
    policy_file: Path | None
    """Where this run saved it (None when loaded)."""
    wall_s: float | None = None
    """Training seconds (None when loaded)."""
    best_evaluation: tuple[int, float] | None = None
    """(env steps, selection score) of the actor kept, when this run trained it with
    evaluations; a loaded teacher says it in `policy.metadata["checkpoint"]`."""
    evaluations: list[tuple[int, float]] = field(default_factory=list)


@dataclass
class RacerStudent:
    """The (hybrid) GAIL student of one α, scored."""

    alpha: float
    summary: ScoreSummary
    wall_s: float
    kept: tuple[int, float] | None
    """(env steps, selection score) of the evaluation it was kept from; None: the last iterate."""
    evaluations: list[tuple[int, float]]
    """Its selection curve: (env steps, selection score) of every evaluation."""
    style: SteeringStyle
    policy_file: Path


@dataclass
class RacerResult:
    recipe: RacerRecipe
    teacher: RacerTeacher
    human_transitions: int
    """Steps of the human stand-in's demonstrations the students learnt from."""
    agents: list[AgentScore]
    """Demonstrator, teacher (DDPG), its τ_RL recordings, GAIL (α = 0), the hybrid α = 0.5."""
    styles: dict[str, SteeringStyle]
    """"demonstrator" and "teacher"; the students' are in `students`."""
    students: list[RacerStudent]
    """One per α, in increasing α."""
    checks: list[ShapeCheck]
    wall_s: float

    def agent(self, name: str) -> AgentScore:
        return next(row for row in self.agents if row.agent == name)

    def student(self, alpha: float) -> RacerStudent:
        return next(student for student in self.students if student.alpha == alpha)


def _score_episodes(
    recipe: RacerRecipe, policy: Policy, num_episodes: int, seed: int
) -> ScoreSummary:
    """`policy` on `num_episodes` racer episodes from `seed`, in the run's env settings."""
    return evaluate_policy(
        policy,
        "racer",
        num_episodes=num_episodes,
        num_envs=EVAL_NUM_ENVS,
        seed=seed,
        env_kwargs=recipe.env_kwargs(),
    )


def evaluate(recipe: RacerRecipe, policy: Policy) -> ScoreSummary:
    """A policy's row: `eval_episodes` episodes from `EVAL_SEED`."""
    return _score_episodes(recipe, policy, recipe.eval_episodes, EVAL_SEED)


def selection_score(recipe: RacerRecipe, policy: Policy) -> float:
    """The score checkpoints are chosen by, on the selection episodes."""
    return _score_episodes(recipe, policy, recipe.selection_episodes, SELECTION_SEED).average


def unit_actions(demos: Demonstrations, action_space: gym.spaces.Space) -> np.ndarray:
    """The demonstrations' actions in the unit box (as a policy reads them)."""
    if not isinstance(action_space, gym.spaces.Box):
        raise ValueError(f"steering needs Box actions, not {action_space}")
    return action_to_unit(demos.transitions().actions, action_space)


def policy_style(recipe: RacerRecipe, policy: Policy) -> SteeringStyle:
    demos = record_policy(
        policy, ENV_ID, recipe.style_episodes, seed=STYLE_SEED, env_kwargs=recipe.env_kwargs()
    )
    return SteeringStyle.of(unit_actions(demos, policy.action_space), GAMES["racer"].fps)


def train_teacher(
    recipe: RacerRecipe,
    out_dir: str | Path,
    *,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
) -> RacerTeacher:
    """The DDPG teacher, reported in the phase "teacher": `recipe.teacher` loaded, or trained and
    saved as `out_dir/ddpg.pt` (the best actor so far is saved as `ddpg-best-so-far.pt` as it
    is found, so a stopped run leaves it behind). Raises `PipelineStopped` if stopped."""
    if recipe.teacher is not None:
        return RacerTeacher(
            load_policy(recipe.teacher, game="racer"), loaded_from=recipe.teacher, policy_file=None
        )
    check_stop(should_stop, "teacher")
    out_dir = Path(out_dir)
    best_score = float("-inf")

    def select(policy: Policy) -> float:
        nonlocal best_score
        score = selection_score(recipe, policy)
        if score > best_score:
            best_score = score
            save_policy(policy, out_dir / "ddpg-best-so-far.pt")
        return score

    result = ddpg.train(
        recipe.ddpg_config(),
        progress=phase_progress(progress, "teacher"),
        should_stop=should_stop,
        evaluate=select,
    )
    if result.stopped:
        raise PipelineStopped("teacher")
    return RacerTeacher(
        result.policy,
        loaded_from=None,
        policy_file=save_policy(result.policy, out_dir / "ddpg.pt"),
        wall_s=result.metrics["wall_s"],
        best_evaluation=result.metrics["best_evaluation"],
        evaluations=list(result.metrics["evaluations"]),
    )


def record_human(recipe: RacerRecipe) -> Demonstrations:
    """The human stand-in's demonstrations: `demo_episodes` episodes of the `humanlike` bot."""
    return record_bot(
        GAMES["racer"],
        "humanlike",
        num_episodes=recipe.demo_episodes,
        seed=recipe.seed,
        env_kwargs=recipe.env_kwargs(),
    )


def score_demonstrator(recipe: RacerRecipe) -> tuple[ScoreSummary, SteeringStyle]:
    """The demonstrator's row and steering, on `eval_episodes` fresh bot episodes."""
    episodes = record_bot(
        GAMES["racer"],
        "humanlike",
        num_episodes=recipe.eval_episodes,
        seed=EVAL_SEED,
        env_kwargs=recipe.env_kwargs(),
    )
    env = gym.make(ENV_ID, **recipe.env_kwargs())
    space = env.action_space
    env.close()
    style = SteeringStyle.of(unit_actions(episodes, space), GAMES["racer"].fps)
    return summarize_scores(episodes.scores()), style


def record_teacher_demos(
    recipe: RacerRecipe, teacher: Policy, policy_id: int | None = None
) -> Demonstrations:
    """τ_RL: `teacher_episodes` episodes of the teacher with `teacher_noise` on its actions
    (`policy_id`: the teacher's id in the policy store, recorded with the episodes)."""
    return record_policy(
        teacher,
        ENV_ID,
        recipe.teacher_episodes,
        seed=recipe.seed,
        env_kwargs=recipe.env_kwargs(),
        action_noise=recipe.teacher_noise,
        policy_id=policy_id,
    )


def train_student(
    recipe: RacerRecipe,
    alpha: float,
    human: Demonstrations,
    teacher_demos: Demonstrations | None,
    out_dir: str | Path,
    *,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
) -> RacerStudent:
    """Train, save and score the student of one α, reported in the phase "α = <α>"; it is saved
    as `out_dir/gail_alpha<α>.pt`, with its selection curve beside it (`-evaluations.json`: was
    it still improving when it stopped?). Plain GAIL (α = 0) learns from `human` alone and needs
    no `teacher_demos`. Raises `PipelineStopped` if stopped."""
    if alpha > 0.0 and teacher_demos is None:
        raise ValueError(f"the student of α = {alpha:g} learns from τ_RL: give teacher_demos")
    phase = alpha_phase(alpha)
    check_stop(should_stop, phase)
    out_dir = Path(out_dir)
    result = gail.train(
        recipe.gail_config(alpha),
        human if alpha < 1.0 else None,
        teacher_demos=teacher_demos if alpha > 0.0 else None,
        progress=phase_progress(progress, phase),
        should_stop=should_stop,
        evaluate=functools.partial(selection_score, recipe) if recipe.gail_eval_every else None,
    )
    if result.stopped:
        raise PipelineStopped(phase)
    policy_file = save_policy(result.policy, out_dir / f"gail_alpha{alpha:g}.pt")
    evaluations = list(result.metrics["evaluations"])
    (out_dir / f"gail_alpha{alpha:g}-evaluations.json").write_text(json.dumps(evaluations))
    return RacerStudent(
        alpha=alpha,
        summary=evaluate(recipe, result.policy),
        wall_s=result.metrics["wall_s"],
        kept=result.metrics["best_evaluation"],
        evaluations=evaluations,
        style=policy_style(recipe, result.policy),
        policy_file=policy_file,
    )


def _student_in_worker(
    recipe: RacerRecipe,
    alpha: float,
    human: Demonstrations,
    teacher_demos: Demonstrations,
    out_dir: Path,
) -> RacerStudent:
    torch.set_num_threads(1)
    return train_student(recipe, alpha, human, teacher_demos, out_dir)


def train_students(
    recipe: RacerRecipe,
    human: Demonstrations,
    teacher_demos: Demonstrations,
    out_dir: str | Path,
    *,
    alphas: tuple[float, ...] | None = None,
    jobs: int = 1,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
) -> list[RacerStudent]:
    """One student per α (default: the recipe's), in increasing α.

    With `jobs` = 1 they train one after the other in this process, each reporting its
    iterations in its phase "α = <α>" and asking `should_stop` between them. With `jobs` > 1
    they train in that many processes (spawned, one torch thread each): `progress` then hears of
    each finished student (phase "students", unit "students"), and a stop asked for between two
    finished students cancels those not started (the running ones finish first) and raises
    `PipelineStopped`."""
    out_dir = Path(out_dir)
    grid = recipe.alphas if alphas is None else tuple(sorted({float(a) for a in alphas}))
    if jobs <= 1:
        return [
            train_student(
                recipe,
                alpha,
                human,
                teacher_demos,
                out_dir,
                progress=progress,
                should_stop=should_stop,
            )
            for alpha in grid
        ]
    students: list[RacerStudent] = []
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [
            pool.submit(_student_in_worker, recipe, alpha, human, teacher_demos, out_dir)
            for alpha in grid
        ]
        for future in futures:
            students.append(future.result())
            if progress is not None:
                progress(Progress(len(students), len(grid), "students", unit="students"))
            if len(students) < len(grid) and should_stop is not None and should_stop():
                pool.shutdown(cancel_futures=True)
                raise PipelineStopped("students")
    return students


def check_shape(
    demonstrator: ScoreSummary, teacher: ScoreSummary, plain: ScoreSummary, hybrid: ScoreSummary
) -> list[ShapeCheck]:
    """The paper's shape: DDPG > hybrid α = 0.5 > demonstrator ≥ GAIL, on average."""
    return [
        ShapeCheck(
            "teacher_above_hybrid",
            "DDPG average > hybrid α = 0.5 average",
            teacher.average > hybrid.average,
            welch_test(teacher, hybrid),
        ),
        ShapeCheck(
            "hybrid_above_demonstrator",
            "hybrid α = 0.5 average > demonstrator average",
            hybrid.average > demonstrator.average,
            welch_test(hybrid, demonstrator),
        ),
        ShapeCheck(
            "gail_not_above_demonstrator",
            "GAIL average ≤ demonstrator average",
            plain.average <= demonstrator.average,
            welch_test(plain, demonstrator),
        ),
    ]


def reproduce(
    recipe: RacerRecipe,
    out_dir: str | Path,
    *,
    jobs: int = 1,
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
) -> RacerResult:
    """Every stage in order; the teacher's and the students' files go under `out_dir`. Progress
    comes in the phases "teacher", "demonstrations", "evaluation" and "α = <α>" (or "students",
    see `train_students`); a stop raises `PipelineStopped` naming the phase it ended."""
    started = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    teacher = train_teacher(recipe, out_dir, progress=progress, should_stop=should_stop)
    check_stop(should_stop, "demonstrations")
    human = record_human(recipe)
    check_stop(should_stop, "evaluation")
    demonstrator, demonstrator_style = score_demonstrator(recipe)
    report_evaluation(progress, 1, 2)
    teacher_score = evaluate(recipe, teacher.policy)
    report_evaluation(progress, 2, 2)
    check_stop(should_stop, "demonstrations")
    teacher_demos = record_teacher_demos(recipe, teacher.policy)
    styles = {"demonstrator": demonstrator_style, "teacher": policy_style(recipe, teacher.policy)}
    students = train_students(
        recipe,
        human,
        teacher_demos,
        out_dir,
        jobs=jobs,
        progress=progress,
        should_stop=should_stop,
    )
    by_alpha = {student.alpha: student for student in students}
    plain, hybrid = by_alpha[0.0].summary, by_alpha[PAPER_HYBRID_ALPHA].summary
    agents = [
        AgentScore("demonstrator", demonstrator),
        AgentScore("teacher", teacher_score),
        AgentScore("teacher_demos", summarize_scores(teacher_demos.scores())),
        AgentScore("gail", plain, alpha=0.0),
        AgentScore("hybrid", hybrid, alpha=PAPER_HYBRID_ALPHA),
    ]
    return RacerResult(
        recipe=recipe,
        teacher=teacher,
        human_transitions=human.num_steps,
        agents=agents,
        styles=styles,
        students=students,
        checks=check_shape(demonstrator, teacher_score, plain, hybrid),
        wall_s=time.perf_counter() - started,
    )


def write_sweep_csv(result: RacerResult, path: str | Path) -> Path:
    """Fig. 8's numbers: one row per α (alpha, episodes, max, min, average, std)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["alpha", "episodes", "max", "min", "average", "std"])
        for student in result.students:
            summary = student.summary
            writer.writerow(
                [
                    student.alpha,
                    summary.episodes,
                    summary.max,
                    summary.min,
                    summary.average,
                    summary.std,
                ]
            )
    return path


def plot_sweep(result: RacerResult, path: str | Path) -> Path:
    """Fig. 8: the students' average (± std) against α, DDPG and the demonstrator as lines."""
    # Matplotlib's object API, imported here: no pyplot, so no backend to choose and no global
    # figure state, and a process that never plots never loads it.
    from matplotlib.figure import Figure

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure = Figure(figsize=(6, 4))
    axes = figure.subplots()
    alphas = [student.alpha for student in result.students]
    axes.errorbar(
        alphas,
        [student.summary.average for student in result.students],
        yerr=[student.summary.std for student in result.students],
        marker="o",
        capsize=4,
        label="hybrid GAIL (α = 0: GAIL)",
    )
    for agent, name, style in (
        ("teacher", "DDPG (RL)", "--"),
        ("demonstrator", "Demonstrator (humanlike bot)", ":"),
    ):
        axes.axhline(result.agent(agent).summary.average, linestyle=style, color="grey", label=name)
    axes.set_xlabel("trade-off α (0 = human demos only, 1 = DDPG demos only)")
    axes.set_ylabel("score (m per 5 s window)")
    axes.set_title("Racer: effect of α on the hybrid agent's score")
    axes.legend(fontsize="small")
    figure.tight_layout()
    figure.savefig(path, dpi=120, metadata={"Software": None})
    return path
