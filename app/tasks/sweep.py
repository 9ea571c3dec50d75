"""The `sweep_alpha` job kind: one student per α, each a job of its own (`agents.pipelines.sweep`).

It fans out: on its first attempt it submits one child job per α (`train_student` on Apple and
Gopher, `train_gail` on the racer) with `parent_id` set, so every worker of the queue may take
one. Then it waits for them, reporting their mean fraction (phase "α = …"), and while a child
waits in the queue it runs it itself (a worker busy with the parent is not idle, and a sweep run
by `jobs run` without any worker still ends). A later attempt of the parent (its worker stopped
or died) finds its children by `parent_id` and submits none again. Cancelling the parent cancels
its unfinished children. Once every child succeeded, each child's policy is scored (as an
`evaluate` job would), the demonstrator (the demo selection's recorded scores) and the teacher
too, and the sweep's CSV and plot (`agents.pipelines.sweep`) go to `artifacts/sweeps/job-{id}/`.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, model_validator
from sqlalchemy.orm import Session

from agents.configs import DistillConfig, describe, field_bounds, within
from agents.control_rate import judged_frame_skip
from agents.csv_cells import safe_cell
from agents.pipelines.racer_recipe import RacerRecipe
from app.demos import DemoSelection
from app.jobs.children import children_of, wait_for_children
from app.jobs.kinds import (
    FieldError,
    JobContext,
    JobKind,
    JobParams,
    JobParamsError,
    JobStopped,
    Seed,
    config_field,
)
from app.jobs.progress import ProgressReporter
from app.jobs.submit import FINISHED, submit_job
from app.models import Job, JobStatus
from app.policies import get_policy_row, record_evaluation
from app.tasks.common import check_teacher, job_demonstrations, jsonable, load_policy_of
from app.tasks.evaluation import EPISODES, NUM_ENVS, SEEDS, env_kwargs
from app.tasks.training import TRAIN_GAIL, TRAIN_STUDENT, Device
from games import GAMES

if TYPE_CHECKING:
    from agents.evaluate import ScoreSummary

SweepGame = Literal["apple", "gopher", "racer"]
CHILD_KIND = {"apple": TRAIN_STUDENT, "gopher": TRAIN_STUDENT, "racer": TRAIN_GAIL}
"""The kind of a sweep's children, by game."""
DEFAULT_ALPHAS: dict[str, tuple[float, ...]] = {
    # agents.pipelines.discrete.APPLE / GOPHER and agents.pipelines.racer_recipe.RacerRecipe
    "apple": (0.0, 0.05, 0.1, 0.2, 0.4, 0.6, 0.8, 0.9, 0.93, 0.96, 1.0),
    "gopher": (0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0),
    "racer": (0.0, 0.25, 0.5, 0.75, 1.0),
}
EVALUATION_SHARE = 0.1
"""The part of a sweep's progress its final evaluations take."""
ALL_STATUSES = ["completed", "interrupted", "abandoned", "running"]


def _human_demos() -> DemoSelection:
    return DemoSelection(source=["human"])


def alpha_phase(alpha: float) -> str:
    """The phase of α's student (as `agents.pipelines.sweep.alpha_phase` names it)."""
    return f"α = {alpha:g}"


# ---------------------------------------------------------------------------------------------
# sweep_alpha


class SweepParams(JobParams):
    game: SweepGame = "apple"
    alphas: list[float] | None = None
    """The α grid (each in [0, 1]; 0, the BC or plain-GAIL reference, is always added); default:
    the pipeline recipe's grid."""
    teacher: int
    """The teacher's policy id (a DQN on Apple and Gopher, a DDPG on the racer)."""
    demos: DemoSelection = Field(default_factory=_human_demos)
    """The demonstrations every student learns from, and the demonstrator it is compared with."""
    child: dict[str, Any] = Field(default_factory=dict)
    """More parameters of every child job (`train_student`'s or `train_gail`'s: epochs,
    total_steps, learning_rate, ...); not game, alpha, teacher, demos or name."""
    episodes: int | None = config_field(RacerRecipe, "eval_episodes", None)
    """Episodes of every score row; default: the `evaluate` kind's (400 Apple, 30 Gopher, 20
    racer)."""
    evaluation_seed: Seed | None = None
    """Default: the `evaluate` kind's (20,000 on Apple and Gopher, 10,000 on the racer)."""
    seed: Seed = 0
    """Every child's seed."""
    name: str | None = Field(default=None, max_length=100)
    """Prefix of the children's policy names (default `{game}-sweep-job{id}`)."""
    device: Device | None = None
    judge: bool = False
    """After the scores, judge every student and the teacher against the sweep's demos
    (`agents.pipelines.sweep_judge.judge_sweep`) and recommend an α."""
    judge_episodes: int = Field(default=10, gt=0, le=10_000)
    """Episodes of every student's and the teacher's rollout for the judge."""
    judge_window_s: float | None = Field(default=None, gt=0)
    """The judge's window (default: the study length of the game)."""
    judge_folds: int = Field(default=2, ge=2, le=100)
    judge_bootstrap: int = Field(default=200, ge=1, le=100_000)

    @model_validator(mode="after")
    def _grid(self) -> SweepParams:
        bounds = field_bounds(DistillConfig, "alpha")
        if self.alphas is not None and not all(within(alpha, bounds) for alpha in self.alphas):
            raise FieldError("alphas", f"every α must be {describe(bounds)}")
        reserved = sorted({"game", "alpha", "teacher", "demos", "name"} & set(self.child))
        if reserved:
            raise FieldError("child", f"the sweep sets {', '.join(reserved)} itself")
        return self

    def grid(self) -> list[float]:
        alphas = DEFAULT_ALPHAS[self.game] if self.alphas is None else self.alphas
        return sorted({0.0, *(float(alpha) for alpha in alphas)})


def child_params(
    params: SweepParams, alpha: float, demo_ids: list[Any], prefix: str
) -> dict[str, Any]:
    """The parameters of α's child job: the sweep's demos (exactly its frozen episodes), its
    teacher, seed and device, and `child`."""
    demos = {
        "source": [],
        "status": ALL_STATUSES,
        "episodes": [str(episode_id) for episode_id in demo_ids],
        "exclude_practice": False,
    }
    return {
        **params.child,
        "game": params.game,
        "alpha": alpha,
        "teacher": params.teacher,
        "demos": demos,
        "seed": params.seed,
        "device": params.device,
        "name": f"{prefix}-a{alpha:g}",
    }


def check_sweep(session: Session, params: SweepParams) -> None:
    check_teacher(session, params.teacher, params.game, "teacher")
    kind = CHILD_KIND[params.game]
    for alpha in params.grid():
        child = child_params(params, alpha, ["-"], "sweep")
        try:
            kind.parse_params(child)
        except JobParamsError as error:
            problems = [(f"child.{name}", message) for name, message in error.problems]
            text = "; ".join(f"{name}: {message}" for name, message in problems)
            message = f"bad child parameters (α = {alpha:g}): {text}"
            raise JobParamsError(message, problems) from None


def submit_children(context: JobContext, params: SweepParams) -> dict[float, int]:
    """α → child job id: the children an earlier attempt submitted, else new ones (one
    transaction, so an attempt that dies midway leaves all of them or none)."""
    prefix = params.name or f"{params.game}-sweep-job{context.job_id}"
    with context.session_factory() as session:
        existing = children_of(session, context.job_id)
        if existing:
            context.log(f"found the {len(existing)} children of an earlier attempt")
            return {float(job.params["alpha"]): job.id for job in existing}
        parent = session.get_one(Job, context.job_id)
        children = {}
        for alpha in params.grid():
            child = submit_job(
                session,
                context.kinds,
                CHILD_KIND[params.game].name,
                child_params(params, alpha, context.demo_episode_ids, prefix),
                created_by_id=parent.created_by_id,
                parent_id=context.job_id,
                max_attempts=parent.max_attempts,
            )
            children[alpha] = child.id
        session.commit()
    context.log(f"submitted children {sorted(children.values())} for α = {sorted(children)}")
    return children


def child_fraction(job: Job) -> float:
    if job.status == JobStatus.SUCCEEDED:
        return 1.0
    fraction = (job.progress or {}).get("fraction")
    return float(fraction) if isinstance(fraction, int | float) else 0.0


def report_children(context: JobContext, by_alpha: dict[float, Job]) -> None:
    fractions = {alpha: child_fraction(job) for alpha, job in by_alpha.items()}
    running = [alpha for alpha, job in by_alpha.items() if job.status == JobStatus.RUNNING]
    waiting = [alpha for alpha, job in by_alpha.items() if job.status not in FINISHED]
    shown = min(running or waiting or [max(by_alpha)])
    done = sum(fractions.values())
    # Built aside (not reported), then reported once with the children's rows added.
    report = ProgressReporter(lambda _report: None).update(
        phase=alpha_phase(shown),
        done=round(done, 6),
        total=len(by_alpha),
        unit="students",
        fraction=(1 - EVALUATION_SHARE) * done / len(by_alpha),
    )
    children_rows = [
        {
            "job": job.id,
            "alpha": alpha,
            "status": job.status.value,
            "fraction": round(fractions[alpha], 6),
        }
        for alpha, job in sorted(by_alpha.items())
    ]
    context.report_progress({**report, "children": children_rows})


def score_policy(context: JobContext, policy_id: int, game: str, episodes: int, seed: int) -> Any:
    from agents.evaluate import evaluate_policy

    return evaluate_policy(
        load_policy_of(context, policy_id),
        game,
        episodes,
        num_envs=min(NUM_ENVS[game], episodes),
        seed=seed,
        env_kwargs=env_kwargs(game) or None,
    )


def summary_dict(summary: ScoreSummary) -> dict[str, Any]:
    return jsonable(summary.as_row())


def run_sweep_alpha(context: JobContext, params: SweepParams) -> dict[str, Any]:
    from agents.evaluate import summarize_demonstrations
    from agents.pipelines.sweep import SweepRow, plot_sweep, smallest_alpha_beating, write_sweep_csv

    children = submit_children(context, params)
    report = functools.partial(report_children, context)
    finished = wait_for_children(context, children, report, alpha_phase)

    game = params.game
    episodes = params.episodes or EPISODES[game]
    seed = SEEDS[game] if params.evaluation_seed is None else params.evaluation_seed
    human = job_demonstrations(context, game)
    demonstrator = summarize_demonstrations(human)
    total = len(finished) + 1
    context.progress.update(
        phase="evaluation", done=0, total=total, unit="agents", fraction=1 - EVALUATION_SHARE
    )
    teacher = score_policy(context, params.teacher, game, episodes, seed)
    rows: list[SweepRow] = []
    students = []
    for done, (alpha, job) in enumerate(sorted(finished.items()), start=2):
        result = job.result or {}
        policy_id = int(result["policy"])
        summary = score_policy(context, policy_id, game, episodes, seed)
        evaluation = {"game": game, "policy": policy_id, **summary_dict(summary), "seed": seed}
        with context.session_factory() as session:
            row = get_policy_row(session, policy_id)
            record_evaluation(session, row, evaluation)
            path = row.path
            session.commit()
        accuracy = result.get("best_test_accuracy")
        rows.append(
            SweepRow(
                alpha=alpha,
                summary=summary,
                test_accuracy=float("nan") if accuracy is None else float(accuracy),
                train_seconds=float(result.get("wall_s") or 0.0),
                policy_file=path,
            )
        )
        students.append(
            {"alpha": alpha, "job": job.id, "policy": policy_id, **summary_dict(summary)}
        )
        context.progress.update(
            phase="evaluation",
            done=done,
            total=total,
            unit="agents",
            fraction=1 - EVALUATION_SHARE + EVALUATION_SHARE * done / total,
        )

    prefix = f"sweeps/job-{context.job_id}"
    name = f"{game}-alpha-sweep"
    csv_name, png_name = f"{prefix}/{name}.csv", f"{prefix}/{name}.png"
    teacher_label = "DDPG" if game == "racer" else "DQN"
    bc_label = "GAIL" if game == "racer" else "BC"
    references = {
        "demonstrator": demonstrator.average,
        teacher_label: teacher.average,
        bc_label: rows[0].average,
    }
    beating = smallest_alpha_beating(rows, demonstrator.average)
    judged: dict[str, Any] = {}
    store = context.artifacts
    with store.staging(prefix) as out_dir:
        csv_path = write_sweep_csv(rows, out_dir / f"{name}.csv")
        plot_sweep(rows, references, out_dir / f"{name}.png", title=f"{game}: score vs α")
        if params.judge:
            policies = {student["alpha"]: int(student["policy"]) for student in students}
            judged = judge_students(
                context, params, rows, policies, human, demonstrator.average, seed
            )
            add_csv_columns(csv_path, judged["rows"])
            for student, row in zip(students, judged["rows"], strict=True):
                student.update({key: value for key, value in row.items() if key not in student})
    context.log(f"sweep written to {csv_name}")
    extra = {"judge": judged} if judged else {}
    return {
        "game": game,
        "alphas": [row.alpha for row in rows],
        "students": students,
        "policies": [student["policy"] for student in students],
        "children": [student["job"] for student in students],
        "demonstrator": summary_dict(demonstrator),
        "teacher": {"policy": params.teacher, **summary_dict(teacher)},
        "smallest_alpha_beating_demonstrator": None if beating is None else beating.alpha,
        "csv": csv_name,
        "plot": png_name,
        "csv_file": str(store.local_path(csv_name).resolve()),
        "plot_file": str(store.local_path(png_name).resolve()),
        "episodes": episodes,
        "seed": seed,
        **extra,
    }


def judge_students(
    context: JobContext,
    params: SweepParams,
    rows: list[Any],
    policies: dict[float, int],
    human: Any,
    demonstrator_average: float,
    seed: int,
) -> dict[str, Any]:
    """The judge's rate, interval, pairwise rate and behaviour distances of every student (the
    teacher judged beside them), and the α it recommends."""
    from agents.demonstrations import record_policy
    from agents.judge import at_agent_rate
    from agents.pipelines.sweep_judge import judge_sweep, rollout_students

    context.progress.update(phase="judge", done=0, total=1, unit="sweeps", fraction=1.0)
    env_id, kwargs = GAMES[params.game].env_id, env_kwargs(params.game) or None
    students = {alpha: load_policy_of(context, policy) for alpha, policy in policies.items()}
    teacher_policy = load_policy_of(context, params.teacher)
    rollouts = rollout_students(
        students, env_id, params.judge_episodes, seed=seed, env_kwargs=kwargs
    )
    teacher = record_policy(
        teacher_policy,
        env_id,
        params.judge_episodes,
        seed=seed,
        env_kwargs=kwargs,
        policy_id=params.teacher,
    )
    # Every source at one rate, as the judge kind builds them (`agents.control_rate`).
    rate = judged_frame_skip(params.game, [*students.values(), teacher_policy])
    human = at_agent_rate(human, rate)
    rollouts = {alpha: at_agent_rate(rollout, rate) for alpha, rollout in rollouts.items()}
    teacher = at_agent_rate(teacher, rate)
    if context.should_stop():
        raise JobStopped
    judgement = judge_sweep(
        rows,
        rollouts,
        human,
        demonstrator_average,
        others={"teacher": teacher},
        window_s=params.judge_window_s,
        folds=params.judge_folds,
        bootstrap=params.judge_bootstrap,
        seed=seed,
    )
    teacher_judged = judgement.report.judgements["teacher"]
    recommended = judgement.recommended
    context.log(
        "judge: recommended α = "
        + (
            "none (no student beats the demonstrator)"
            if recommended is None
            else f"{recommended.alpha:g}"
        )
    )
    return jsonable(
        {
            "rows": [row.csv_row() for row in judgement.rows],
            "recommended_alpha": None if recommended is None else recommended.alpha,
            "teacher": {
                "judge_rate": teacher_judged.rate,
                "judge_low": teacher_judged.interval[0],
                "judge_high": teacher_judged.interval[1],
                "pairwise": teacher_judged.pairwise,
            },
            "human_rate": {
                name: judged.human_rate for name, judged in judgement.report.judgements.items()
            },
            "window_s": judgement.report.window_s,
            "episodes": params.judge_episodes,
            "folds": params.judge_folds,
            "bootstrap": params.judge_bootstrap,
        }
    )


def add_csv_columns(path: Any, extra: list[dict[str, Any]]) -> None:
    """Append the judge's columns (all but `alpha` and `average`) to the sweep CSV's rows."""
    import csv

    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        columns = list(reader.fieldnames or [])
        lines = list(reader)
    added = [key for key in extra[0] if key not in ("alpha", "average")] if extra else []
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[*columns, *added])
        writer.writeheader()
        for line, row in zip(lines, extra, strict=True):
            cells = {key: "" if row[key] is None else safe_cell(row[key]) for key in added}
            writer.writerow({**line, **cells})


SWEEP_ALPHA = JobKind(
    "sweep_alpha",
    SweepParams,
    run_sweep_alpha,
    uses_torch=True,
    check=check_sweep,
    description="one student per α as child jobs, each scored; the sweep's CSV and plot",
)
