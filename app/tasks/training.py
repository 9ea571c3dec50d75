"""The training job kinds: `train_dqn`, `train_ddpg`, `train_student`, `train_gail`.

Each is a pydantic parameter model (defaults: the paper's settings at the CPU budgets of
docs/results.md, i.e. `agents.pipelines`' recipes) and a `run` of a few lines: build the
trainer's config, call its `train` with the job's progress, stop and checkpoint, and register
the policy (`app.tasks.common.finish_training`). A hyperparameter left at None takes the game's
preset (the discrete recipes' teacher, `STUDENT_EPOCHS`, ...), so one kind serves Apple and
Gopher with each game's own settings. docs/jobs.md lists every parameter.

A stopped run (the worker shutting down, the job cancelled) keeps its checkpoint under
`artifacts/checkpoints/job-{id}.ckpt`; the job's next attempt resumes from it and ends with the
same policy as a run never stopped.
"""

from __future__ import annotations

import functools
from typing import Any, Literal

from pydantic import Field, model_validator
from sqlalchemy.orm import Session

from agents.configs import (
    ContinuousTimingDesign,
    DDPGConfig,
    Device,
    DistillConfig,
    DQNConfig,
    GAILConfig,
    TRPOConfig,
    Width,
)
from agents.control_rate import check_frame_skip
from agents.pipelines.racer_recipe import RacerRecipe
from app.demos import DemoSelection
from app.jobs.kinds import FieldError, JobContext, JobKind, JobParams, Seed, config_field
from app.tasks.common import (
    check_teacher,
    checkpoint_of,
    device_of,
    finish_training,
    job_demonstrations,
    load_policy_of,
)
from app.tasks.in_time import TIMING_EPISODES, TimingEpisodes, timing_of

Timing = Literal["hold", "context", "markov"]
"""A student's design in time (`agents.timing.TIMING_DESIGNS`)."""


def _human_demos() -> DemoSelection:
    return DemoSelection(source=["human"])


class TrainingParams(JobParams):
    seed: Seed = 0
    name: str | None = Field(default=None, max_length=128)
    """The policy's name (default `{game}-{algorithm}-job{id}`)."""
    device: Device | None = None
    """Torch device (default `HUMANLIKE_DEVICE`)."""


# ---------------------------------------------------------------------------------------------
# train_dqn


class TrainDQNParams(TrainingParams):
    game: Literal["apple", "gopher"] = "apple"
    total_steps: int | None = config_field(DQNConfig, "total_steps", None)
    num_envs: int | None = config_field(DQNConfig, "num_envs", None)
    buffer_size: int | None = config_field(DQNConfig, "buffer_size", None)
    learning_starts: int | None = config_field(DQNConfig, "learning_starts", None)
    learning_rate: float | None = config_field(DQNConfig, "learning_rate", None)
    batch_size: int | None = config_field(DQNConfig, "batch_size", None)
    exploration_fraction: float | None = config_field(DQNConfig, "exploration_fraction", None)
    target_update_interval: int | None = config_field(DQNConfig, "target_update_interval", None)
    hidden_sizes: list[Width] | None = config_field(DQNConfig, "hidden_sizes", None)
    log_interval: int | None = config_field(DQNConfig, "log_interval", None)
    eval_every: int | None = config_field(DQNConfig, "eval_every", None)
    double_q: bool | None = None
    n_step: int | None = config_field(DQNConfig, "n_step", None)
    reward_scale: float | None = config_field(DQNConfig, "reward_scale", None)


def dqn_config(params: TrainDQNParams, device: str) -> Any:
    """The game's teacher of the discrete pipeline (`agents.pipelines.discrete.RECIPES`, the
    budget of docs/results.md) with the job's settings over it."""
    import dataclasses

    from agents.pipelines.discrete import RECIPES

    chosen = params.model_dump(exclude={"game", "seed", "name", "device"}, exclude_none=True)
    if "hidden_sizes" in chosen:
        chosen["hidden_sizes"] = tuple(chosen["hidden_sizes"])
    preset = RECIPES[params.game].dqn
    return dataclasses.replace(preset, **chosen, seed=params.seed, device=device)


def run_train_dqn(context: JobContext, params: TrainDQNParams) -> dict[str, Any]:
    from agents import dqn
    from agents.pipelines.discrete import RECIPES, teacher_selection_score

    config = dqn_config(params, device_of(context, params.device))
    context.log(f"DQN on {config.env_id}, {config.total_steps} env steps")
    # With eval_every, the policy is the best checkpoint on the recipe's selection episodes.
    select = functools.partial(teacher_selection_score, RECIPES[params.game])
    result = dqn.train(
        config,
        progress=context.trainer_progress("training"),
        should_stop=context.should_stop,
        checkpoint=checkpoint_of(context),
        evaluate=select if config.eval_every else None,
    )
    default = f"{params.game}-dqn-job{context.job_id}"
    return finish_training(context, result, name=params.name, default_name=default)


# ---------------------------------------------------------------------------------------------
# train_ddpg

RACER = RacerRecipe()
"""The racer pipeline's recipe at its defaults: the one source of `train_ddpg`'s and
`train_gail`'s defaults (`agents.pipelines.racer_recipe`)."""


class TrainDDPGParams(TrainingParams):
    game: Literal["racer"] = "racer"
    total_steps: int = config_field(DDPGConfig, "total_steps", RACER.ddpg_steps)
    num_envs: int = config_field(DDPGConfig, "num_envs", RACER.ddpg_num_envs)
    gradient_steps: int = config_field(DDPGConfig, "gradient_steps", RACER.ddpg_gradient_steps)
    """Updates per batched step."""
    learning_starts: int = config_field(DDPGConfig, "learning_starts", RACER.ddpg_learning_starts)
    exploration_noise: float = config_field(DDPGConfig, "exploration_noise", RACER.ddpg_noise)
    pedal_bias: float = config_field(RacerRecipe, "ddpg_pedal_bias", RACER.ddpg_pedal_bias)
    """Mean of the pedal's exploration noise (the steering's is 0)."""
    hidden_sizes: list[Width] = config_field(
        DDPGConfig, "hidden_sizes", default_factory=lambda: list(RACER.ddpg_hidden_sizes)
    )
    layer_norm: bool = RACER.ddpg_layer_norm
    action_smoothness: float = config_field(
        DDPGConfig, "action_smoothness", RACER.ddpg_action_smoothness
    )
    stagger: bool = RACER.ddpg_stagger
    """Cars start staggered over the episode's clock, as the bench trains them."""
    warm_up_noise: bool = RACER.ddpg_warm_up_noise
    compile_updates: bool = False
    """torch.compile the updates (faster, needs a C compiler; the bench turns it on)."""
    eval_every: int = config_field(DDPGConfig, "eval_every", RACER.ddpg_eval_every)
    """Env steps between evaluations on the selection episodes; the best actor is kept."""
    selection_episodes: int = config_field(
        RacerRecipe, "selection_episodes", RACER.selection_episodes
    )


def ddpg_recipe(params: TrainDDPGParams, device: str) -> RacerRecipe:
    """The racer recipe of a `train_ddpg` job (its teacher's settings)."""
    return RacerRecipe(
        ddpg_steps=params.total_steps,
        ddpg_num_envs=params.num_envs,
        ddpg_gradient_steps=params.gradient_steps,
        ddpg_learning_starts=params.learning_starts,
        ddpg_noise=params.exploration_noise,
        ddpg_pedal_bias=params.pedal_bias,
        ddpg_hidden_sizes=tuple(params.hidden_sizes),
        ddpg_layer_norm=params.layer_norm,
        ddpg_action_smoothness=params.action_smoothness,
        ddpg_stagger=params.stagger,
        ddpg_warm_up_noise=params.warm_up_noise,
        ddpg_compile=params.compile_updates,
        ddpg_eval_every=params.eval_every,
        selection_episodes=params.selection_episodes,
        seed=params.seed,
        device=device,
    )


def selection_score(recipe: RacerRecipe) -> Any:
    """The racer pipeline's checkpoint selection score (other seeds than the scored ones)."""
    from agents.pipelines import racer

    return functools.partial(racer.selection_score, recipe)


def run_train_ddpg(context: JobContext, params: TrainDDPGParams) -> dict[str, Any]:
    from agents import ddpg

    recipe = ddpg_recipe(params, device_of(context, params.device))
    result = ddpg.train(
        recipe.ddpg_config(),
        progress=context.trainer_progress("training"),
        should_stop=context.should_stop,
        checkpoint=checkpoint_of(context),
        evaluate=selection_score(recipe) if params.eval_every else None,
    )
    default = f"racer-ddpg-job{context.job_id}"
    return finish_training(context, result, name=params.name, default_name=default)


# ---------------------------------------------------------------------------------------------
# train_student

STUDENT_EPOCHS = {"apple": 100, "gopher": 40}
DEFAULT_TIMING: dict[str, Timing] = {"apple": "hold", "gopher": "markov"}
"""Each game's default student design, the better by measurement (docs/results.md, "In time"):
on Apple the timed student holds and reacts as its demonstrator at the Markov student's score;
on Gopher it lost 57 % of BC's score at the play env's 60 steps/s and 60 % at agent steps (the
`heuristic` bot is itself a Markov player of the RAM), so the paper's student stays the
default there."""


DEFAULT_FRAME_SKIP = {"apple": 1, "gopher": 1}
"""Each game's default control rate of a behaviour-cloned student (frame skip: the game's frames
per decision), the better by measurement (docs/results.md, "In time", Gopher): Gopher's BC
learning and acting at its demos' 60 decisions a second scores 3.7× BC of 4-frame agent steps.
A hybrid's default is its teacher's rate (Gopher's DQN: agent steps), where its scores were
measured."""


class StudentParams(TrainingParams):
    game: Literal["apple", "gopher"] = "apple"
    alpha: float = config_field(DistillConfig, "alpha", 0.0)
    """Weight of the teacher; 0 is behaviour cloning (no teacher needed)."""
    temperature: float | None = config_field(DistillConfig, "temperature", None)
    """Softness T of the teacher's labels; default: a fifth of the teacher's median gap between
    a state's best and median Q-value on the demo frames (the pipelines' rule)."""
    teacher: int | None = None
    """The teacher policy's id (needed for α > 0)."""
    demos: DemoSelection = Field(default_factory=_human_demos)
    epochs: int | None = config_field(DistillConfig, "epochs", None)
    """Default: 100 on Apple, 40 on Gopher."""
    learning_rate: float = config_field(DistillConfig, "learning_rate", 1e-4)
    batch_size: int = config_field(DistillConfig, "batch_size", 64)
    dropout: float = config_field(DistillConfig, "dropout", 0.5)
    hidden_sizes: list[Width] = config_field(
        DistillConfig, "hidden_sizes", default_factory=lambda: [256, 256]
    )
    timing: Timing | None = None
    """`hold`: a student that sees what it did at the previous step, for how long, and how long
    ago a new target appeared, and holds keys, waits and changes as its demonstrators do
    (`agents.timing`); `context`: the same context without the explicit hold/change decision;
    `markov`: the paper's π(a | s). Default: the game's (`DEFAULT_TIMING`)."""
    timing_episodes: TimingEpisodes = TIMING_EPISODES
    """Episodes of the student rolled out to store its timing beside its demonstrators'
    (`app.tasks.in_time`); 0 stores none."""
    frame_skip: int | None = None
    """The student's control rate, the game's frames per decision: it learns from its demos at
    that rate and acts at it everywhere (`agents.control_rate`). Gopher: 1 learns the play env's
    60 Hz recordings as decided, 4 blocks them into the agent env's steps first; Apple: 1.
    Default: `DEFAULT_FRAME_SKIP` for behaviour cloning, the teacher's for a hybrid."""

    @model_validator(mode="after")
    def _teacher_for_alpha(self) -> StudentParams:
        if self.alpha > 0 and self.teacher is None:
            raise FieldError("teacher", f"alpha = {self.alpha} needs a teacher (a policy id)")
        return self

    @model_validator(mode="after")
    def _frame_skip_of_game(self) -> StudentParams:
        if self.frame_skip is not None:
            try:
                check_frame_skip(self.game, self.frame_skip)
            except ValueError as error:
                raise FieldError("frame_skip", str(error)) from None
        return self


def check_student(session: Session, params: StudentParams) -> None:
    check_teacher(session, params.teacher, params.game, "teacher")


def run_train_student(context: JobContext, params: StudentParams) -> dict[str, Any]:
    from agents import distill
    from agents.judge import at_agent_rate
    from agents.pipelines.discrete import teacher_temperature

    teacher = load_policy_of(context, params.teacher) if params.teacher is not None else None
    frame_skip = params.frame_skip
    if frame_skip is None:
        frame_skip = DEFAULT_FRAME_SKIP[params.game] if teacher is None else teacher.frame_skip
    # The demos read at the student's rate (Gopher's 60 Hz recordings blocked into its steps).
    demos = at_agent_rate(job_demonstrations(context, params.game), frame_skip)
    temperature = params.temperature
    if temperature is None:
        if teacher is None:
            temperature = 1.0
        else:
            temperature = teacher_temperature(teacher, demos.transitions().observations)
    timing = params.timing or DEFAULT_TIMING[params.game]
    config = distill.DistillConfig(
        alpha=params.alpha,
        temperature=temperature,
        hidden_sizes=tuple(params.hidden_sizes),
        dropout=params.dropout,
        learning_rate=params.learning_rate,
        batch_size=params.batch_size,
        epochs=params.epochs or STUDENT_EPOCHS[params.game],
        seed=params.seed,
        device=device_of(context, params.device),
        timing=timing,
    )
    context.log(
        f"student α = {params.alpha:g}, T = {temperature:g}, timing {timing}, "
        f"frame skip {frame_skip}, {demos.num_steps} frames"
    )
    result = distill.train(
        config,
        demos,
        teacher=teacher,
        progress=context.trainer_progress(f"α = {params.alpha:g}"),
        should_stop=context.should_stop,
        checkpoint=checkpoint_of(context),
    )
    default = f"{params.game}-student-a{params.alpha:g}-job{context.job_id}"
    extra = {
        "alpha": params.alpha,
        "temperature": temperature,
        "timing": timing,
        "frame_skip": result.policy.frame_skip,
    }
    extra |= timing_of(context, result, demos, params.timing_episodes)
    return finish_training(
        context,
        result,
        name=params.name,
        default_name=default,
        teacher_id=params.teacher,
        extra=extra,
    )


# ---------------------------------------------------------------------------------------------
# train_gail


class TrainGAILParams(TrainingParams):
    game: Literal["racer"] = "racer"
    alpha: float = config_field(GAILConfig, "alpha", 0.0)
    """Weight of the teacher's demonstrations τ_RL; 0 is plain GAIL (no teacher needed)."""
    teacher: int | None = None
    """The RL teacher's policy id, recorded for τ_RL (needed for α > 0)."""
    demos: DemoSelection | None = Field(default_factory=_human_demos)
    """The human demonstrations (unused, and may be null, at α = 1)."""
    teacher_episodes: int = config_field(RacerRecipe, "teacher_episodes", RACER.teacher_episodes)
    """Episodes of τ_RL."""
    teacher_noise: float = config_field(RacerRecipe, "teacher_noise", RACER.teacher_noise)
    """σ of the Gaussian noise on the teacher's actions (unit box) while τ_RL is recorded."""
    total_steps: int | None = config_field(TRPOConfig, "total_steps", None)
    """Default: 1,500,000 for α = 0, 2,250,000 for a hybrid (the paper's 5e6 : 7.5e6)."""
    num_envs: int = config_field(TRPOConfig, "num_envs", RACER.gail_num_envs)
    steps_per_iteration: int = config_field(
        TRPOConfig, "steps_per_iteration", RACER.steps_per_iteration
    )
    max_kl: float = config_field(TRPOConfig, "max_kl", RACER.max_kl)
    gamma: float = config_field(TRPOConfig, "gamma", RACER.gamma)
    gae_lambda: float = config_field(TRPOConfig, "gae_lambda", RACER.gae_lambda)
    stagger: bool = RACER.stagger
    discriminator_lr: float = config_field(GAILConfig, "discriminator_lr", RACER.discriminator_lr)
    discriminator_epochs: int = config_field(
        GAILConfig, "discriminator_epochs", RACER.discriminator_epochs
    )
    gradient_penalty: float = config_field(GAILConfig, "gradient_penalty", RACER.gradient_penalty)
    bc_steps: int = config_field(GAILConfig, "bc_warm_start_steps", RACER.bc_steps)
    """Behaviour-cloning warm start (α-weighted demonstrators)."""
    policy_averaging: float = config_field(GAILConfig, "policy_averaging", RACER.policy_averaging)
    eval_every: int = config_field(GAILConfig, "eval_every", RACER.gail_eval_every)
    selection_episodes: int = config_field(
        RacerRecipe, "selection_episodes", RACER.selection_episodes
    )
    timing: ContinuousTimingDesign = RACER.gail_timing
    """`previous_action`: a student that sees the steering and pedal it took a step before, as
    do its value baseline and the discriminator, so it can steer as smoothly as its
    demonstrators (`agents.timing`, "Continuous students"); `markov`: the paper's π(a | s), the
    default (docs/results.md, "In time", Racer)."""
    timing_episodes: TimingEpisodes = TIMING_EPISODES
    """Episodes of the student rolled out to store its timing beside the human demonstrators'
    (`app.tasks.in_time`; none at α = 1); 0 stores none."""

    @model_validator(mode="after")
    def _sources(self) -> TrainGAILParams:
        if self.alpha > 0 and self.teacher is None:
            raise FieldError("teacher", f"alpha = {self.alpha} needs a teacher (a policy id)")
        if self.alpha < 1 and self.demos is None:
            raise FieldError("demos", f"alpha = {self.alpha} needs human demos")
        return self


def check_gail(session: Session, params: TrainGAILParams) -> None:
    check_teacher(session, params.teacher, params.game, "teacher")


def gail_recipe(params: TrainGAILParams, device: str) -> RacerRecipe:
    """The racer recipe of a `train_gail` job (its student's settings)."""
    return RacerRecipe(
        gail_steps=params.total_steps or RACER.gail_steps,
        hybrid_steps=params.total_steps,
        bc_steps=params.bc_steps,
        gradient_penalty=params.gradient_penalty,
        teacher_episodes=params.teacher_episodes,
        teacher_noise=params.teacher_noise,
        policy_averaging=params.policy_averaging,
        stagger=params.stagger,
        steps_per_iteration=params.steps_per_iteration,
        gail_num_envs=params.num_envs,
        max_kl=params.max_kl,
        gamma=params.gamma,
        gae_lambda=params.gae_lambda,
        discriminator_lr=params.discriminator_lr,
        discriminator_epochs=params.discriminator_epochs,
        gail_eval_every=params.eval_every,
        gail_timing=params.timing,
        selection_episodes=params.selection_episodes,
        seed=params.seed,
        device=device,
    )


def run_train_gail(context: JobContext, params: TrainGAILParams) -> dict[str, Any]:
    from agents import gail
    from agents.pipelines.racer import record_teacher_demos

    recipe = gail_recipe(params, device_of(context, params.device))
    human = job_demonstrations(context, params.game) if params.alpha < 1 else None
    teacher_demos = None
    if params.alpha > 0 and params.teacher is not None:
        teacher = load_policy_of(context, params.teacher)
        teacher_demos = record_teacher_demos(recipe, teacher, policy_id=params.teacher)
        context.log(f"τ_RL: {len(teacher_demos)} episodes of policy {params.teacher}")
    result = gail.train(
        recipe.gail_config(params.alpha),
        human,
        teacher_demos=teacher_demos,
        progress=context.trainer_progress(f"α = {params.alpha:g}"),
        should_stop=context.should_stop,
        checkpoint=checkpoint_of(context),
        evaluate=selection_score(recipe) if params.eval_every else None,
    )
    default = f"racer-gail-a{params.alpha:g}-job{context.job_id}"
    return finish_training(
        context,
        result,
        name=params.name,
        default_name=default,
        teacher_id=params.teacher,
        extra={
            "alpha": params.alpha,
            "timing": params.timing,
            **timing_of(context, result, human, params.timing_episodes),
        },
    )


TRAIN_DQN = JobKind(
    "train_dqn",
    TrainDQNParams,
    run_train_dqn,
    uses_torch=True,
    description="a DQN teacher (Apple, Gopher)",
)
TRAIN_DDPG = JobKind(
    "train_ddpg",
    TrainDDPGParams,
    run_train_ddpg,
    uses_torch=True,
    description="a DDPG teacher (racer)",
)
TRAIN_STUDENT = JobKind(
    "train_student",
    StudentParams,
    run_train_student,
    uses_torch=True,
    check=check_student,
    description="a distilled student (α, T, teacher); α = 0 is behaviour cloning",
)
TRAIN_GAIL = JobKind(
    "train_gail",
    TrainGAILParams,
    run_train_gail,
    uses_torch=True,
    check=check_gail,
    description="a (hybrid) GAIL student on the racer (α, teacher, τ_RL, TRPO settings)",
)
