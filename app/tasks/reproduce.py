"""The `reproduce` job kind: a whole paper table for one game (`agents.pipelines`).

It runs `agents.pipelines.discrete.reproduce` or `agents.pipelines.racer.reproduce` in the job,
the recipe being the game's (or its smoke recipe) with the job's parameters over it; its files
go to `artifacts/reproductions/job-{id}/`, and its teacher and students are registered as
policies. A pipeline keeps no checkpoint: a stopped `reproduce` starts over on its next attempt.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

from pydantic import model_validator

from agents.configs import (
    CONTINUOUS_TIMING_DESIGNS,
    TIMING_DESIGNS,
    ContinuousTimingDesign,
    DistillConfig,
    DQNConfig,
    EnvSteps,
    TimingDesign,
    describe,
    field_bounds,
    within,
)
from agents.pipelines.racer_recipe import RacerRecipe, smoke_recipe
from app.jobs.kinds import (
    FieldError,
    JobContext,
    JobKind,
    JobParams,
    JobStopped,
    Seed,
    config_field,
)
from app.policies import register_policy
from app.tasks.common import device_of, jsonable
from app.tasks.sweep import SweepGame, alpha_phase, summary_dict
from app.tasks.training import Device, Timing


class ReproduceParams(JobParams):
    game: SweepGame = "apple"
    smoke: bool = False
    """Start from the pipeline's smoke recipe (seconds of training, a check end to end) instead
    of the paper's."""
    alphas: list[float] | None = None
    """The students' α (default: the recipe's; the racer's must hold 0 and 0.5)."""
    episodes: int | None = config_field(RacerRecipe, "eval_episodes", None)
    """Episodes of every score row (default: the recipe's: 400 Apple, 30 Gopher, 20 racer)."""
    teacher_steps: int | None = config_field(DQNConfig, "total_steps", None)
    """The teacher's env steps (DQN's total_steps, the racer's ddpg_steps)."""
    teacher_eval_every: int | None = config_field(DQNConfig, "eval_every", None)
    """Env steps between scorings of the teacher's checkpoints; the teacher is then the best
    one rather than the last (DQN's eval_every, on selection episodes of their own; the racer's
    ddpg_eval_every). 0 keeps the last; default: the recipe's (Apple 0, Gopher 100,000, racer
    25,000)."""
    demo_steps: EnvSteps | None = None
    """Apple, Gopher: agent steps of bot demonstrations."""
    epochs: int | None = config_field(DistillConfig, "epochs", None)
    """Apple, Gopher: every student's epochs."""
    timing: Timing | ContinuousTimingDesign | None = None
    """The students' design in time. Apple, Gopher: `train_student`'s `timing` (`hold`,
    `context`, `markov`); default the game's (`app.tasks.training.DEFAULT_TIMING`: Apple `hold`,
    Gopher `markov`, the paper's). Racer: `train_gail`'s (`markov`, the default, or
    `previous_action`), for every student of the table."""
    demo_episodes: int | None = config_field(RacerRecipe, "demo_episodes", None)
    """Racer: episodes of the human stand-in's demonstrations."""
    teacher_episodes: int | None = config_field(RacerRecipe, "teacher_episodes", None)
    """Racer: episodes of τ_RL."""
    gail_steps: int | None = config_field(RacerRecipe, "gail_steps", None)
    """Racer: plain GAIL's env steps."""
    hybrid_steps: int | None = config_field(RacerRecipe, "hybrid_steps", None)
    """Racer: each hybrid's env steps (default 1.5 × gail_steps)."""
    bc_steps: int | None = config_field(RacerRecipe, "bc_steps", None)
    """Racer: the students' behaviour-cloning warm start."""
    compile_updates: bool = False
    """Racer: torch.compile the teacher's updates (needs a C compiler; the bench turns it on)."""
    teacher_double_q: bool | None = None
    """Apple, Gopher: Double DQN targets for the teacher (default: the recipe's, plain DQN)."""
    teacher_n_step: int | None = config_field(DQNConfig, "n_step", None)
    """Apple, Gopher: the teacher's n-step returns (DQN's n_step; default the recipe's, 1)."""
    teacher_reward_scale: float | None = config_field(DQNConfig, "reward_scale", None)
    """Apple, Gopher: factor on the rewards the teacher learns from (DQN's reward_scale;
    default the recipe's, 1)."""
    seed: Seed | None = None
    """Default: the recipe's (0)."""
    device: Device | None = None

    @model_validator(mode="after")
    def _fits_the_game(self) -> ReproduceParams:
        discrete_only = (
            "demo_steps",
            "epochs",
            "teacher_double_q",
            "teacher_n_step",
            "teacher_reward_scale",
        )
        racer_only = ("demo_episodes", "teacher_episodes", "gail_steps", "hybrid_steps", "bc_steps")
        wrong = racer_only if self.game != "racer" else discrete_only
        for name in wrong:
            if getattr(self, name) is not None:
                raise FieldError(name, f"{name} is not a setting of the {self.game} pipeline")
        designs = CONTINUOUS_TIMING_DESIGNS if self.game == "racer" else TIMING_DESIGNS
        if self.timing is not None and self.timing not in designs:
            raise FieldError(
                "timing",
                f"the {self.game} students' timing is one of {', '.join(designs)}, "
                f"not {self.timing}",
            )
        if self.alphas is not None:
            bounds = field_bounds(DistillConfig, "alpha")
            if not all(within(alpha, bounds) for alpha in self.alphas):
                raise FieldError("alphas", f"every α must be {describe(bounds)}")
            if self.game == "racer" and not {0.0, 0.5} <= set(self.alphas):
                raise FieldError("alphas", "the racer's alphas must include 0 and 0.5")
        return self


TEACHER_SETTINGS = {
    "teacher_eval_every": "eval_every",
    "teacher_double_q": "double_q",
    "teacher_n_step": "n_step",
    "teacher_reward_scale": "reward_scale",
    "seed": "seed",
}
"""`reproduce`'s settings that go to the DQN teacher as they are: job parameter → DQNConfig."""


def discrete_recipe(params: ReproduceParams, device: str) -> Any:
    import dataclasses

    from agents.pipelines import discrete

    recipe = discrete.RECIPES[params.game]
    if params.smoke:
        recipe = discrete.smoke_recipe(recipe)
    dqn = dataclasses.replace(recipe.dqn, device=device)
    if params.teacher_steps is not None:
        dqn = dataclasses.replace(
            dqn,
            total_steps=params.teacher_steps,
            learning_starts=min(dqn.learning_starts, params.teacher_steps // 2),
        )
    chosen = {
        setting: getattr(params, name)
        for name, setting in TEACHER_SETTINGS.items()
        if getattr(params, name) is not None
    }
    dqn = dataclasses.replace(dqn, **chosen)
    distill = dataclasses.replace(recipe.distill, device=device)
    if params.epochs is not None:
        distill = dataclasses.replace(distill, epochs=params.epochs)
    if params.seed is not None:
        distill = dataclasses.replace(distill, seed=params.seed)
    if params.timing is not None:
        distill = dataclasses.replace(distill, timing=cast(TimingDesign, params.timing))
    changes: dict[str, Any] = {"dqn": dqn, "distill": distill}
    if params.alphas is not None:
        changes["alphas"] = tuple(params.alphas)
    if params.episodes is not None:
        changes["episodes"] = params.episodes
        changes["eval_num_envs"] = min(recipe.eval_num_envs, params.episodes)
    if params.demo_steps is not None:
        changes["demo_steps"] = params.demo_steps
    return dataclasses.replace(recipe, **changes)


def racer_recipe(params: ReproduceParams, device: str) -> Any:
    import dataclasses

    recipe = smoke_recipe() if params.smoke else RacerRecipe()
    changes: dict[str, Any] = {"device": device, "ddpg_compile": params.compile_updates}
    for name, field in (
        ("teacher_steps", "ddpg_steps"),
        ("teacher_eval_every", "ddpg_eval_every"),
        ("episodes", "eval_episodes"),
        ("demo_episodes", "demo_episodes"),
        ("teacher_episodes", "teacher_episodes"),
        ("gail_steps", "gail_steps"),
        ("hybrid_steps", "hybrid_steps"),
        ("bc_steps", "bc_steps"),
        ("seed", "seed"),
        ("timing", "gail_timing"),
    ):
        if getattr(params, name) is not None:
            changes[field] = getattr(params, name)
    if params.teacher_steps is not None:
        starts = min(recipe.ddpg_learning_starts, params.teacher_steps // 2)
        changes["ddpg_learning_starts"] = starts
    if params.alphas is not None:
        changes["alphas"] = tuple(params.alphas)
    return dataclasses.replace(recipe, **changes)


def phase_spans(phases: list[str]) -> dict[str, tuple[float, float]]:
    """Each phase's part of the job: the teacher 40 %, the demonstrations and evaluations 5 %,
    the students the rest in equal shares."""
    spans = {"teacher": (0.0, 0.4), "demonstrations": (0.4, 0.42), "evaluation": (0.42, 0.45)}
    share = 0.55 / max(1, len(phases))
    for index, phase in enumerate(phases):
        spans[phase] = (0.45 + index * share, 0.45 + (index + 1) * share)
    spans["students"] = (0.45, 1.0)
    return spans


def pipeline_progress(context: JobContext, student_phases: list[str]) -> Any:
    """The pipeline's `progress=`: each phase's fraction mapped onto its part of the job."""
    spans = phase_spans(student_phases)
    callbacks = {phase: context.trainer_progress(phase, *span) for phase, span in spans.items()}
    fallback = context.trainer_progress(None)

    def on_progress(progress: Any) -> None:
        callbacks.get(progress.phase, fallback)(progress)

    return on_progress


def check_row(check: Any) -> dict[str, Any]:
    welch = check.welch
    return {
        "name": check.name,
        "claim": check.claim,
        "holds": bool(check.holds),
        "welch": None
        if welch is None
        else jsonable(
            {
                "difference": welch.difference,
                "t": welch.t,
                "p_value": welch.p_value,
                "significant": welch.significant,
            }
        ),
    }


def agent_rows(agents: list[Any]) -> list[dict[str, Any]]:
    return [{"agent": row.agent, "alpha": row.alpha, **summary_dict(row.summary)} for row in agents]


def register(
    context: JobContext,
    policy: Any,
    name: str,
    *,
    teacher_id: int | None = None,
    metrics: dict[str, Any] | None = None,
) -> int:
    with context.session_factory() as session:
        row = register_policy(
            session,
            context.settings,
            policy,
            name=name,
            job_id=context.job_id,
            teacher_id=teacher_id,
            metrics=jsonable(metrics or {}),
        )
        session.commit()
        return row.id


OUTPUT_PREFIX = "reproductions/job-{job}"
"""Where a reproduction's files (CSV, plot, its working files) go in the artifact store."""


def relative(context: JobContext, path: Any, out_dir: Any) -> str:
    """The artifact name `path`, a file or folder written under the staging folder `out_dir`,
    has once stored."""
    inside = Path(path).resolve().relative_to(Path(out_dir).resolve()).as_posix()
    prefix = OUTPUT_PREFIX.format(job=context.job_id)
    return prefix if inside == "." else f"{prefix}/{inside}"


def run_reproduce(context: JobContext, params: ReproduceParams) -> dict[str, Any]:
    from agents.pipelines.common import PipelineStopped, software_versions

    device = device_of(context, params.device)
    prefix = f"{params.game}-reproduce-job{context.job_id}"
    try:
        with context.artifacts.staging(OUTPUT_PREFIX.format(job=context.job_id)) as out_dir:
            if params.game == "racer":
                result = reproduce_racer(context, params, device, out_dir, prefix)
            else:
                result = reproduce_discrete(context, params, device, out_dir, prefix)
    except PipelineStopped as stopped:
        context.log(f"stopped in phase {stopped.phase!r}; the next attempt starts over")
        raise JobStopped from None
    return {**result, "software": software_versions()}


def reproduce_discrete(
    context: JobContext, params: ReproduceParams, device: str, out_dir: Any, prefix: str
) -> dict[str, Any]:
    from agents.pipelines import discrete

    recipe = discrete_recipe(params, device)
    grid = sorted({0.0, *recipe.alphas})
    context.log(f"{recipe.heading}: teacher {recipe.dqn.total_steps} steps, α = {grid}")
    result = discrete.reproduce(
        recipe,
        out_dir,
        progress=pipeline_progress(context, [alpha_phase(alpha) for alpha in grid]),
        should_stop=context.should_stop,
    )
    scores = {row.agent: row for row in result.agents}
    teacher_id = register(
        context,
        result.teacher.policy,
        f"{prefix}-teacher",
        metrics={"evaluation": summary_dict(scores["teacher"].summary)},
    )
    students = []
    for row in result.sweep.rows:
        policy_id = register(
            context,
            result.sweep.students[row.alpha],
            f"{prefix}-a{row.alpha:g}",
            teacher_id=teacher_id,
            metrics={
                "alpha": row.alpha,
                "temperature": result.temperature,
                "evaluation": summary_dict(row.summary),
            },
        )
        students.append({"alpha": row.alpha, "policy": policy_id, **summary_dict(row.summary)})
    hybrid = result.hybrid
    return {
        "game": params.game,
        "smoke": params.smoke,
        "agents": agent_rows(result.agents),
        "checks": [check_row(check) for check in result.checks],
        "teacher": teacher_id,
        "teacher_evaluations": [list(point) for point in result.teacher.metrics["evaluations"]],
        "students": students,
        "policies": [teacher_id, *(student["policy"] for student in students)],
        "hybrid_alpha": None if hybrid is None else hybrid.alpha,
        "temperature": result.temperature,
        "demo_steps": result.num_demo_steps,
        "demo_episodes": result.num_demo_episodes,
        "csv": relative(context, result.sweep.csv_path, out_dir),
        "plot": relative(context, result.sweep.png_path, out_dir),
        "out_dir": relative(context, out_dir, out_dir),
        "wall_s": result.wall_s,
    }


def reproduce_racer(
    context: JobContext, params: ReproduceParams, device: str, out_dir: Any, prefix: str
) -> dict[str, Any]:
    from agents.pipelines import racer
    from agents.policy import load_policy

    recipe = racer_recipe(params, device)
    context.log(f"racer: teacher {recipe.ddpg_steps} steps, α = {list(recipe.alphas)}")
    result = racer.reproduce(
        recipe,
        out_dir,
        progress=pipeline_progress(context, [alpha_phase(alpha) for alpha in recipe.alphas]),
        should_stop=context.should_stop,
    )
    csv_path = racer.write_sweep_csv(result, out_dir / "racer-alpha-sweep.csv")
    png_path = racer.plot_sweep(result, out_dir / "racer-alpha-sweep.png")
    teacher_score = result.agent("teacher").summary
    teacher_id = register(
        context,
        result.teacher.policy,
        f"{prefix}-teacher",
        metrics={"evaluation": summary_dict(teacher_score)},
    )
    students = []
    for student in result.students:
        policy_id = register(
            context,
            load_policy(student.policy_file, game="racer"),
            f"{prefix}-a{student.alpha:g}",
            teacher_id=teacher_id,
            metrics={"alpha": student.alpha, "evaluation": summary_dict(student.summary)},
        )
        students.append(
            {"alpha": student.alpha, "policy": policy_id, **summary_dict(student.summary)}
        )
    return {
        "game": "racer",
        "smoke": params.smoke,
        "agents": agent_rows(result.agents),
        "checks": [check_row(check) for check in result.checks],
        "teacher": teacher_id,
        "students": students,
        "policies": [teacher_id, *(student["policy"] for student in students)],
        "hybrid_alpha": racer.PAPER_HYBRID_ALPHA,
        "human_transitions": result.human_transitions,
        "styles": {
            name: {"full_lock": style.full_lock, "side_changes_per_s": style.side_changes_per_s}
            for name, style in result.styles.items()
        },
        "csv": relative(context, csv_path, out_dir),
        "plot": relative(context, png_path, out_dir),
        "out_dir": relative(context, out_dir, out_dir),
        "wall_s": result.wall_s,
    }


REPRODUCE = JobKind(
    "reproduce",
    ReproduceParams,
    run_reproduce,
    uses_torch=True,
    description="a whole paper table for one game (teacher, demos, students, scores, checks)",
)
