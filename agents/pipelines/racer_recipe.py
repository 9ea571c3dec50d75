"""The racer's recipe (`RacerRecipe`): every setting of the racer pipeline, and the one place
the racer's training defaults live.

A module of its own, free of torch: the job kinds' parameter models (`train_ddpg`,
`train_gail`, `reproduce`), which the web service imports to check and describe a request, take
their defaults from it without loading the trainers. Its fields carry the bounds of
`agents.configs`; `ddpg_config()` and `gail_config(α)` build the trainers' configs.
`agents.pipelines.racer` re-exports everything here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.configs import (
    Bias,
    ContinuousTimingDesign,
    DDPGConfig,
    Decay,
    DeviceName,
    EnvSteps,
    Episodes,
    Epochs,
    GAILConfig,
    HiddenSizes,
    NonNegative,
    NumEnvs,
    Positive,
    Repeats,
    Seed,
    StepCount,
    TRPOConfig,
    Unit,
    check_fields,
)

ENV_ID = "humanlike/Racer-v0"
EVAL_SEED = 10_000
SELECTION_SEED = 20_000
"""Episodes the checkpoints are chosen on: other episodes than the scored ones, so the choice
does not flatter the table's rows."""
SELECTION_EPISODES = 30
"""Enough that the best of many checkpoints is not chosen by luck (docs/results.md, Racer: other
runs)."""
STYLE_SEED = 30_000
EVAL_NUM_ENVS = 10
PAPER_HYBRID_ALPHA = 0.5


@dataclass
class RacerRecipe:
    """Every setting of the racer's reproduction (defaults: `bench.paper.reproduce_racer`'s)."""

    demo_episodes: Episodes = 100
    teacher_episodes: Episodes = 100
    eval_episodes: Episodes = 20
    ddpg_steps: EnvSteps = 400_000
    ddpg_num_envs: NumEnvs = 8
    gail_steps: EnvSteps = 1_500_000
    """Plain GAIL's (α = 0) env steps."""
    hybrid_steps: EnvSteps | None = None
    """Each hybrid's (α > 0); None: 1.5 × `gail_steps`, the paper's 7.5e6 against 5e6."""
    bc_steps: StepCount = 20_000
    """Behaviour-cloning warm start of the students."""
    gradient_penalty: NonNegative = 10.0
    """Weight of the discriminator's gradient penalty (DAC's 10; 0: the paper's unregularised
    discriminator)."""
    teacher_noise: NonNegative = 0.2
    """σ of the Gaussian noise on the teacher's actions while τ_RL is recorded (unit box)."""
    policy_averaging: Decay = 0.0
    """`GAILConfig.policy_averaging` of every student (0: the iterate itself)."""
    stagger: bool = True
    """Spread the students' cars over the lap's clock at the start (`TRPOConfig.stagger_episodes`);
    without it the 8 cars drive in lockstep."""
    steps_per_iteration: EnvSteps = 2_048
    """Env steps (over the 8 cars) in each TRPO batch of the students."""
    gail_num_envs: NumEnvs = 8
    """Cars of each student's TRPO batch."""
    max_kl: Positive = 0.01
    """TRPO's trust region of the students."""
    gamma: Unit = 0.995
    gae_lambda: Unit = 0.97
    discriminator_lr: Positive = 1e-3
    discriminator_epochs: Epochs = 1
    nearest_obstacles: int = 0
    """The racer's `nearest_obstacles` for every env of the run (0: TORCS' sensors only)."""
    alphas: tuple[Unit, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    """The students' α; must hold 0 (plain GAIL) and 0.5 (the paper's hybrid)."""
    ddpg_gradient_steps: Repeats = 8
    ddpg_noise: NonNegative = 0.2
    """The teacher's exploration noise σ."""
    ddpg_learning_starts: StepCount = 5_000
    ddpg_pedal_bias: Bias = 0.3
    """Mean of the pedal's exploration noise."""
    ddpg_hidden_sizes: HiddenSizes = (64, 64)
    ddpg_layer_norm: bool = True
    ddpg_action_smoothness: NonNegative = 0.0
    ddpg_stagger: bool = True
    ddpg_warm_up_noise: bool = True
    ddpg_compile: bool = True
    """Compile the teacher's updates (`DDPGConfig.compile_updates`)."""
    ddpg_eval_every: StepCount = 25_000
    """Env steps between evaluations of the teacher; the best one is kept (0: the last)."""
    gail_eval_every: StepCount = 100_000
    """Env steps between evaluations of each student; the best one is kept (0: the last)."""
    gail_timing: ContinuousTimingDesign = "markov"
    """Every student's design in time (`GAILConfig.timing`): the paper's `markov`, or
    `previous_action`, a student that sees the steering it took a step before (docs/results.md,
    "In time", Racer)."""
    teacher: Path | None = None
    """A saved DDPG policy to use as the teacher instead of training one."""
    teacher_steps: StepCount | None = None
    """Env steps `teacher` had trained for when it was saved, if its run was stopped before its
    total_steps."""
    seed: Seed = 0
    selection_episodes: Episodes = SELECTION_EPISODES
    style_episodes: Episodes = 5
    """Episodes of each policy its steering style is measured on."""
    device: DeviceName = "auto"
    """Of the trainers ("auto": CUDA when available)."""

    def __post_init__(self) -> None:
        self.alphas = tuple(sorted({float(alpha) for alpha in self.alphas}))
        if 0.0 not in self.alphas or PAPER_HYBRID_ALPHA not in self.alphas:
            raise ValueError("alphas must include 0 (plain GAIL) and 0.5 (the paper's hybrid)")
        if self.teacher is not None:
            self.teacher = Path(self.teacher)
        self.ddpg_hidden_sizes = tuple(self.ddpg_hidden_sizes)
        check_fields(self)

    @property
    def hybrid_total_steps(self) -> int:
        return self.gail_steps * 3 // 2 if self.hybrid_steps is None else self.hybrid_steps

    def student_steps(self, alpha: float) -> int:
        """The env steps of the student of `alpha`: `gail_steps` for plain GAIL, else the
        hybrids'."""
        return self.gail_steps if alpha == 0.0 else self.hybrid_total_steps

    def env_kwargs(self) -> dict[str, Any]:
        """The racer's env kwargs every env of the run is made with (teacher, students, bot,
        scores)."""
        return {"nearest_obstacles": self.nearest_obstacles} if self.nearest_obstacles else {}

    def ddpg_config(self) -> DDPGConfig:
        return DDPGConfig(
            env_id=ENV_ID,
            num_envs=self.ddpg_num_envs,
            gradient_steps=self.ddpg_gradient_steps,
            total_steps=self.ddpg_steps,
            buffer_size=min(self.ddpg_steps, 1_000_000),
            learning_starts=self.ddpg_learning_starts,
            exploration_noise=self.ddpg_noise,
            exploration_bias=(0.0, self.ddpg_pedal_bias),
            hidden_sizes=self.ddpg_hidden_sizes,
            layer_norm=self.ddpg_layer_norm,
            action_smoothness=self.ddpg_action_smoothness,
            eval_every=self.ddpg_eval_every,
            compile_updates=self.ddpg_compile,
            stagger_episodes=self.ddpg_stagger,
            warm_up_noise=self.ddpg_warm_up_noise,
            env_kwargs=self.env_kwargs(),
            seed=self.seed,
            device=self.device,
        )

    def gail_config(self, alpha: float) -> GAILConfig:
        return GAILConfig(
            alpha=alpha,
            bc_warm_start_steps=self.bc_steps,
            eval_every=self.gail_eval_every,
            gradient_penalty=self.gradient_penalty,
            policy_averaging=self.policy_averaging,
            discriminator_lr=self.discriminator_lr,
            discriminator_epochs=self.discriminator_epochs,
            timing=self.gail_timing,
            trpo=TRPOConfig(
                env_id=ENV_ID,
                num_envs=self.gail_num_envs,
                steps_per_iteration=self.steps_per_iteration,
                total_steps=self.student_steps(alpha),
                gamma=self.gamma,
                gae_lambda=self.gae_lambda,
                max_kl=self.max_kl,
                stagger_episodes=self.stagger,
                env_kwargs=self.env_kwargs(),
                seed=self.seed,
                device=self.device,
            ),
        )


def smoke_recipe(recipe: RacerRecipe | None = None) -> RacerRecipe:
    """The racer pipeline at a budget of seconds, to check it end to end (the tests' tiny run,
    and `reproduce` jobs with `smoke`)."""
    return dataclasses.replace(
        recipe or RacerRecipe(),
        demo_episodes=2,
        teacher_episodes=1,
        eval_episodes=2,
        ddpg_steps=1_000,
        ddpg_num_envs=2,
        ddpg_learning_starts=500,
        ddpg_eval_every=0,
        ddpg_compile=False,
        gail_steps=256,
        hybrid_steps=256,
        bc_steps=20,
        steps_per_iteration=256,
        alphas=(0.0, 0.5),
        gail_eval_every=0,
        selection_episodes=1,
        style_episodes=1,
    )
