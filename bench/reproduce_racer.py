"""Reproduce the shape of the paper's TORCS results (its Table 3 and Fig. 8) on the racer.

The steps, as in the paper's §4.3:

1. the human stand-in: the racer's `humanlike` bot, played through the racer's key map exactly as
   a person's keys are (`agents.demonstrations.record_bot`), records `--demo-episodes` episodes
   of 60 s (the paper recorded 220 people's episodes; far fewer here, on a CPU);
2. the RL teacher: DDPG (`agents.ddpg`) trained for `--ddpg-steps` env steps (paper 1e7);
3. τ_RL: the teacher's trajectories, `--teacher-episodes` episodes, with Gaussian noise of σ
   `--teacher-noise` on its actions (0: its deterministic policy; the paper does not say);
4. the students: GAIL (α = 0, human demos only, `--gail-steps` env steps) and the hybrids of
   Eq. (1) for each other α of `--alphas` (`--hybrid-steps`; by default 1.5 times GAIL's, the
   paper's 7.5e6 against 5e6), with a TRPO generator, their discriminator regularised by a
   gradient penalty of weight `--gradient-penalty` (0: the paper's unregularised one);
5. every agent, and the demonstrator on fresh episodes, is scored on `--eval-episodes` racer
   episodes (the paper's metric: mean metres per 5 s window, 0 for a window with a crash or with
   the car off the track) as Max, Min, Average, Std.

Writes the `## Racer` section of docs/results.md (Table 3's format and a check of the paper's
shape: DDPG > hybrid α = 0.5 > demonstrator ≥ GAIL on average), the α sweep as
docs/results/racer-alpha-sweep.csv and .png (Fig. 8), and the trained policies under
`--artifacts`. Every figure is measured by this run.

    nice -n 10 python -m bench.reproduce_racer --train-teacher-only   # DDPG: ~25 min on a CPU core
    nice -n 10 python -m bench.reproduce_racer --teacher bench/out/racer/ddpg.pt --jobs 2
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import scipy.stats  # noqa: E402
import torch  # noqa: E402

from agents import ddpg, gail  # noqa: E402
from agents.continuous import action_to_unit  # noqa: E402
from agents.demonstrations import Demonstrations, record_bot, record_policy  # noqa: E402
from agents.evaluate import ScoreSummary, evaluate_policy, summarize_scores  # noqa: E402
from agents.policy import Policy, load_policy, save_policy  # noqa: E402
from agents.training import Progress  # noqa: E402
from agents.trpo import TRPOConfig  # noqa: E402
from bench.doc_sections import replace_section  # noqa: E402
from games import GAMES  # noqa: E402

ENV_ID = "humanlike/Racer-v0"
EVAL_SEED = 10_000
SELECTION_SEED = 20_000
"""Episodes the teacher's checkpoints are chosen on: other episodes than the scored ones, so the
choice does not flatter the DDPG row of the table."""
SELECTION_EPISODES = 30
"""Enough that the best of many checkpoints is not chosen by luck (docs/results.md, Racer: other
runs)."""


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo-episodes", type=int, default=100)
    parser.add_argument("--teacher-episodes", type=int, default=100)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--ddpg-steps", type=int, default=400_000)
    parser.add_argument("--ddpg-num-envs", type=int, default=8)
    parser.add_argument("--gail-steps", type=int, default=1_500_000, help="plain GAIL's (α = 0)")
    parser.add_argument(
        "--hybrid-steps",
        type=int,
        help="each hybrid's (α > 0); default 1.5 × --gail-steps, the paper's 7.5e6 against 5e6",
    )
    parser.add_argument(
        "--bc-steps", type=int, default=20_000, help="behaviour-cloning warm start of the students"
    )
    parser.add_argument(
        "--gradient-penalty",
        type=float,
        default=10.0,
        help="weight of the discriminator's gradient penalty (DAC's 10; 0: the paper's "
        "unregularised discriminator)",
    )
    parser.add_argument(
        "--teacher-noise",
        type=float,
        default=0.2,
        help="σ of the Gaussian noise on the teacher's actions while τ_RL is recorded (unit box)",
    )
    parser.add_argument(
        "--policy-averaging",
        type=float,
        default=0.0,
        help="decay of the moving average of each student's iterates that is scored and kept "
        "(agents.gail GAILConfig.policy_averaging; 0: the iterate itself)",
    )
    parser.add_argument(
        "--stagger",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="spread the students' cars over the lap's clock at the start (agents.trpo "
        "TRPOConfig.stagger_episodes); without it the 8 cars drive in lockstep",
    )
    parser.add_argument(
        "--steps-per-iteration",
        type=int,
        default=2_048,
        help="env steps (over the 8 cars) in each TRPO batch of the students",
    )
    parser.add_argument(
        "--nearest-obstacles",
        type=int,
        default=0,
        help="the racer's nearest_obstacles: append the K nearest stationary cars ahead (arc "
        "distance, lateral offset) to every agent's observation (0: TORCS' sensors only)",
    )
    parser.add_argument("--alphas", default="0,0.25,0.5,0.75,1")
    parser.add_argument("--ddpg-gradient-steps", type=int, default=8)
    parser.add_argument("--ddpg-noise", type=float, default=0.2, help="exploration noise σ")
    parser.add_argument("--ddpg-learning-starts", type=int, default=5_000)
    parser.add_argument(
        "--ddpg-pedal-bias", type=float, default=0.3, help="mean of the pedal's exploration noise"
    )
    parser.add_argument(
        "--ddpg-layer-norm",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="normalise the hidden layers of actor and critic (Baselines' default)",
    )
    parser.add_argument(
        "--ddpg-action-smoothness",
        type=float,
        default=0.0,
        help="weight of the teacher's temporal action smoothness term (CAPS; 0: plain DDPG)",
    )
    parser.add_argument(
        "--ddpg-stagger",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="spread the teacher's cars over the lap's clock at the start (agents.ddpg "
        "DDPGConfig.stagger_episodes)",
    )
    parser.add_argument(
        "--ddpg-warm-up-noise",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="add the exploration noise to the teacher's random warm-up actions "
        "(DDPGConfig.warm_up_noise)",
    )
    parser.add_argument(
        "--ddpg-compile",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="compile the teacher's updates (agents.ddpg compile_updates); --no-ddpg-compile "
        "trains bitwise like the eager trainer",
    )
    parser.add_argument(
        "--ddpg-eval-every",
        type=int,
        default=25_000,
        help="env steps between evaluations of the teacher; the best one is kept (0: the last)",
    )
    parser.add_argument(
        "--gail-eval-every",
        type=int,
        default=100_000,
        help="env steps between evaluations of each student; the best one is kept (0: the last)",
    )
    parser.add_argument(
        "--jobs", type=int, default=1, help="students trained at once, one process and CPU each"
    )
    parser.add_argument("--teacher", type=Path, help="a saved DDPG policy to use as the teacher")
    parser.add_argument(
        "--teacher-steps",
        type=int,
        help="env steps the --teacher had trained for when it was saved, if its run was stopped "
        "before its total_steps (a checkpoint of a longer run)",
    )
    parser.add_argument(
        "--train-teacher-only",
        action="store_true",
        help="train and save the DDPG teacher (under --artifacts), then stop",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--artifacts", type=Path, default=Path("bench/out/racer"))
    parser.add_argument("--results", type=Path, default=Path("docs/results.md"))
    parser.add_argument(
        "--sweep-csv", type=Path, default=Path("docs/results/racer-alpha-sweep.csv")
    )
    parser.add_argument(
        "--sweep-png", type=Path, default=Path("docs/results/racer-alpha-sweep.png")
    )
    args = parser.parse_args()
    args.alpha_values = sorted({float(value) for value in args.alphas.split(",")})
    if args.hybrid_steps is None:
        args.hybrid_steps = args.gail_steps * 3 // 2
    if 0.0 not in args.alpha_values or 0.5 not in args.alpha_values:
        parser.error("--alphas must include 0 (plain GAIL) and 0.5 (the paper's hybrid)")
    if any(not 0.0 <= alpha <= 1.0 for alpha in args.alpha_values):
        parser.error("every alpha must be in [0, 1]")
    return args


def racer_kwargs(args: argparse.Namespace) -> dict[str, int]:
    """The racer's env kwargs every env of the run is made with (teacher, students, bot, scores)."""
    return {"nearest_obstacles": args.nearest_obstacles} if args.nearest_obstacles else {}


def evaluate(policy: Policy, episodes: int, env_kwargs: dict[str, int]) -> ScoreSummary:
    return evaluate_policy(
        policy, "racer", num_episodes=episodes, num_envs=10, seed=EVAL_SEED, env_kwargs=env_kwargs
    )


def selection_score(policy: Policy, env_kwargs: dict[str, int]) -> float:
    """The score checkpoints are chosen by, on the selection episodes."""
    summary = evaluate_policy(
        policy,
        "racer",
        num_episodes=SELECTION_EPISODES,
        num_envs=10,
        seed=SELECTION_SEED,
        env_kwargs=env_kwargs,
    )
    return summary.average


def train_teacher(args: argparse.Namespace) -> tuple[Policy, str]:
    if args.teacher is not None:
        teacher = load_policy(args.teacher, game="racer")
        trained = teacher.metadata["hyperparameters"]
        steps = (
            f"{trained['total_steps']:,} steps"
            if args.teacher_steps is None
            else f"{args.teacher_steps:,} steps of a run of {trained['total_steps']:,}"
        )
        checkpoint = teacher.metadata.get("checkpoint")
        kept = (
            f"; the actor kept is the one of {checkpoint['env_steps']:,} steps, the best of its "
            f"evaluations every {trained['eval_every']:,} steps on {SELECTION_EPISODES} selection "
            f"episodes (other seeds than the scored ones): {checkpoint['selection_score']:.1f}"
            if checkpoint
            else ""
        )
        return teacher, (
            f"loaded from `{args.teacher}` (trained for {steps}, "
            f"{trained['num_envs']} cars batched, {trained['gradient_steps']} updates per "
            f"batched step, exploration σ {trained['exploration_noise']} with mean "
            f"{trained['exploration_bias']}, critic lr {trained['critic_lr']}, actor lr "
            f"{trained['actor_lr']}, action smoothness λ_T "
            f"{trained.get('action_smoothness', 0.0)}, cars staggered "
            f"{'yes' if trained.get('stagger_episodes') else 'no'}, warm-up noise "
            f"{'yes' if trained.get('warm_up_noise') else 'no'}, by `--train-teacher-only` of this "
            f"script{kept})"
        )
    config = ddpg.DDPGConfig(
        num_envs=args.ddpg_num_envs,
        gradient_steps=args.ddpg_gradient_steps,
        total_steps=args.ddpg_steps,
        buffer_size=min(args.ddpg_steps, 1_000_000),
        learning_starts=args.ddpg_learning_starts,
        exploration_noise=args.ddpg_noise,
        exploration_bias=(0.0, args.ddpg_pedal_bias),
        hidden_sizes=(64, 64),
        layer_norm=args.ddpg_layer_norm,
        action_smoothness=args.ddpg_action_smoothness,
        eval_every=args.ddpg_eval_every,
        compile_updates=args.ddpg_compile,
        stagger_episodes=args.ddpg_stagger,
        warm_up_noise=args.ddpg_warm_up_noise,
        env_kwargs=racer_kwargs(args),
        seed=args.seed,
        device="auto",
    )
    reported = 0

    def report(progress: Progress) -> None:
        # Once per num_envs episodes finished: the mean return of the last num_envs.
        nonlocal reported
        point = progress.point or {}
        finished = int(point.get("episodes", 0)) // args.ddpg_num_envs
        if finished > reported:
            reported = finished
            recent = point["mean_return"]
            print(f"ddpg {int(progress.done):,} steps: mean return {recent:.0f} m", flush=True)

    best_score = float("-inf")

    def select(policy: Policy) -> float:
        nonlocal best_score
        score = selection_score(policy, racer_kwargs(args))
        print(f"ddpg checkpoint: selection score {score:.1f}", flush=True)
        if score > best_score:
            # Saved as it is found, so that a stopped run still leaves its best actor behind.
            best_score = score
            save_policy(policy, args.artifacts / "ddpg-best-so-far.pt")
        return score

    result = ddpg.train(config, progress=report, evaluate=select)
    teacher, metrics = result.policy, result.metrics
    save_policy(teacher, args.artifacts / "ddpg.pt")
    return teacher, (
        f"trained for {args.ddpg_steps:,} steps ({args.ddpg_num_envs} cars batched, "
        f"{args.ddpg_gradient_steps} updates per batched step, {metrics['wall_s']:.0f} s)"
        + describe_selection(metrics["best_evaluation"])
    )


def describe_selection(best: tuple[int, float] | None) -> str:
    if best is None:
        return ", the last actor"
    return (
        f", the actor of the best of its evaluations every so many steps on "
        f"{SELECTION_EPISODES} selection episodes (other seeds than the scored ones): "
        f"{best[1]:.1f} at {best[0]:,} steps"
    )


STYLE_EPISODES = 5
STYLE_SEED = 30_000


@dataclasses.dataclass(frozen=True)
class SteeringStyle:
    """How a driver steers: the share of steps at full lock (|steering| > 0.95) and how often
    per second the steering changes side (sign changes outside a ±0.05 dead band)."""

    full_lock: float
    side_changes_per_s: float

    @classmethod
    def of(cls, actions: np.ndarray, fps: int) -> SteeringStyle:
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


def unit_actions(demos: Demonstrations, policy: Policy) -> np.ndarray:
    """The demonstrations' actions in the unit box (the racer's bounds, as the policy reads)."""
    return action_to_unit(demos.transitions().actions, policy.action_space)


def policy_style(policy: Policy, env_kwargs: dict[str, int]) -> SteeringStyle:
    demos = record_policy(policy, ENV_ID, STYLE_EPISODES, seed=STYLE_SEED, env_kwargs=env_kwargs)
    return SteeringStyle.of(unit_actions(demos, policy), GAMES["racer"].fps)


def gail_config(args: argparse.Namespace, alpha: float) -> gail.GAILConfig:
    return gail.GAILConfig(
        alpha=alpha,
        bc_warm_start_steps=args.bc_steps,
        eval_every=args.gail_eval_every,
        gradient_penalty=args.gradient_penalty,
        policy_averaging=args.policy_averaging,
        trpo=TRPOConfig(
            num_envs=8,
            steps_per_iteration=args.steps_per_iteration,
            total_steps=args.gail_steps if alpha == 0.0 else args.hybrid_steps,
            gamma=0.995,
            gae_lambda=0.97,
            max_kl=1e-2,
            stagger_episodes=args.stagger,
            env_kwargs=racer_kwargs(args),
            seed=args.seed,
            device="auto",
        ),
    )


def train_student(
    args: argparse.Namespace,
    alpha: float,
    human: Demonstrations,
    teacher_demos: Demonstrations,
) -> tuple[float, ScoreSummary, float, tuple[int, float] | None, SteeringStyle]:
    """Train, save and score the student of one α (in a worker process); also says which
    evaluation it was kept from and how it steers."""
    torch.set_num_threads(1)
    env_kwargs = racer_kwargs(args)
    result = gail.train(
        gail_config(args, alpha),
        human if alpha < 1.0 else None,
        teacher_demos=teacher_demos if alpha > 0.0 else None,
        evaluate=functools.partial(selection_score, env_kwargs=env_kwargs)
        if args.gail_eval_every
        else None,
    )
    student, metrics = result.policy, result.metrics
    save_policy(student, args.artifacts / f"gail_alpha{alpha:g}.pt")
    # The selection curve says whether the student was still improving when it stopped.
    curve = args.artifacts / f"gail_alpha{alpha:g}-evaluations.json"
    curve.write_text(json.dumps(metrics["evaluations"]))
    print(f"alpha {alpha:g} selection curve", metrics["evaluations"], flush=True)
    summary = evaluate(student, args.eval_episodes, env_kwargs)
    style = policy_style(student, env_kwargs)
    return alpha, summary, metrics["wall_s"], metrics["best_evaluation"], style


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    args.artifacts.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    racer = GAMES["racer"]

    teacher, teacher_origin = train_teacher(args)
    if args.train_teacher_only:
        print(teacher_origin)
        return
    env_kwargs = racer_kwargs(args)
    human = record_bot(
        racer, "humanlike", num_episodes=args.demo_episodes, seed=args.seed, env_kwargs=env_kwargs
    )
    human_eval = record_bot(
        racer, "humanlike", num_episodes=args.eval_episodes, seed=EVAL_SEED, env_kwargs=env_kwargs
    )
    rows: dict[str, ScoreSummary] = {
        "Demonstrator (humanlike bot)": summarize_scores(human_eval.scores())
    }
    print("demonstrator", rows["Demonstrator (humanlike bot)"], flush=True)
    rows["DDPG (RL)"] = evaluate(teacher, args.eval_episodes, env_kwargs)
    print("ddpg", rows["DDPG (RL)"], flush=True)
    teacher_demos = record_policy(
        teacher,
        ENV_ID,
        args.teacher_episodes,
        seed=args.seed,
        env_kwargs=env_kwargs,
        action_noise=args.teacher_noise,
    )
    rows["DDPG's τ_RL (recorded episodes)"] = summarize_scores(teacher_demos.scores())

    styles = {
        "Demonstrator (humanlike bot)": SteeringStyle.of(
            unit_actions(human_eval, teacher), racer.fps
        ),
        "DDPG (RL)": policy_style(teacher, env_kwargs),
    }
    print("steering", {name: str(style) for name, style in styles.items()}, flush=True)
    sweep: dict[float, ScoreSummary] = {}
    kept: dict[float, tuple[int, float] | None] = {}
    student_styles: dict[float, SteeringStyle] = {}
    jobs = [(args, alpha, human, teacher_demos) for alpha in args.alpha_values]
    # Each student is independent: one process (and one torch thread) per student.
    with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        for alpha, summary, wall_s, best, style in pool.map(
            train_student, *zip(*jobs, strict=True)
        ):
            sweep[alpha], kept[alpha], student_styles[alpha] = summary, best, style
            print(f"alpha {alpha:g}", summary, f"{wall_s:.0f} s, kept {best}, {style}", flush=True)
    rows["GAIL (IL, α = 0)"] = sweep[0.0]
    rows["Hybrid (RL+IL), α = 0.5"] = sweep[0.5]

    write_sweep(args, sweep, rows)
    transitions = human.num_steps
    write_results(
        args,
        rows,
        sweep,
        kept,
        styles,
        student_styles,
        teacher_origin,
        transitions,
        time.perf_counter() - started,
    )


def welch_test(first: ScoreSummary, second: ScoreSummary) -> tuple[float, float, float]:
    """Difference of the averages, Welch's t and its two-sided p-value, from the summaries
    (their population standard deviations turned into sample ones)."""

    def sample_std(summary: ScoreSummary) -> float:
        return summary.std * (summary.episodes / max(summary.episodes - 1, 1)) ** 0.5

    result = scipy.stats.ttest_ind_from_stats(
        first.average,
        sample_std(first),
        first.episodes,
        second.average,
        sample_std(second),
        second.episodes,
        equal_var=False,
    )
    return first.average - second.average, float(result.statistic), float(result.pvalue)


def write_sweep(
    args: argparse.Namespace, sweep: dict[float, ScoreSummary], rows: dict[str, ScoreSummary]
) -> None:
    args.sweep_csv.parent.mkdir(parents=True, exist_ok=True)
    args.sweep_png.parent.mkdir(parents=True, exist_ok=True)
    with args.sweep_csv.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["alpha", "episodes", "max", "min", "average", "std"])
        for alpha, summary in sweep.items():
            writer.writerow(
                [alpha, summary.episodes, summary.max, summary.min, summary.average, summary.std]
            )
    figure, axes = plt.subplots(figsize=(6, 4))
    alphas = list(sweep)
    axes.errorbar(
        alphas,
        [sweep[alpha].average for alpha in alphas],
        yerr=[sweep[alpha].std for alpha in alphas],
        marker="o",
        capsize=4,
        label="hybrid GAIL (α = 0: GAIL)",
    )
    for name, style in (("DDPG (RL)", "--"), ("Demonstrator (humanlike bot)", ":")):
        axes.axhline(rows[name].average, linestyle=style, color="grey", label=name)
    axes.set_xlabel("trade-off α (0 = human demos only, 1 = DDPG demos only)")
    axes.set_ylabel("score (m per 5 s window)")
    axes.set_title("Racer: effect of α on the hybrid agent's score")
    axes.legend(fontsize="small")
    figure.tight_layout()
    figure.savefig(args.sweep_png, dpi=120, metadata={"Software": None})
    plt.close(figure)


def write_results(
    args: argparse.Namespace,
    rows: dict[str, ScoreSummary],
    sweep: dict[float, ScoreSummary],
    kept: dict[float, tuple[int, float] | None],
    styles: dict[str, SteeringStyle],
    student_styles: dict[float, SteeringStyle],
    teacher_origin: str,
    human_transitions: int,
    wall_s: float,
) -> None:
    demonstrator = rows["Demonstrator (humanlike bot)"].average
    ddpg_average = rows["DDPG (RL)"].average
    hybrid = rows["Hybrid (RL+IL), α = 0.5"].average
    plain = rows["GAIL (IL, α = 0)"].average
    checks = [
        ("DDPG average > hybrid α = 0.5 average", ddpg_average > hybrid),
        ("hybrid α = 0.5 average > demonstrator average", hybrid > demonstrator),
        ("GAIL average ≤ demonstrator average", plain <= demonstrator),
    ]
    hybrid_test = welch_test(rows["Hybrid (RL+IL), α = 0.5"], rows["Demonstrator (humanlike bot)"])
    config = gail_config(args, 0.5)
    lines = [
        "`python -m bench.reproduce_racer "
        + " ".join(
            f"--{name.replace('_', '-')} {value}".rstrip()
            for name, value in (
                ("demo_episodes", args.demo_episodes),
                ("teacher_episodes", args.teacher_episodes),
                ("teacher_noise", args.teacher_noise),
                ("gradient_penalty", args.gradient_penalty),
                ("policy_averaging", args.policy_averaging or None),
                ("eval_episodes", args.eval_episodes),
                ("ddpg_steps", None if args.teacher else args.ddpg_steps),
                ("gail_steps", args.gail_steps),
                ("hybrid_steps", args.hybrid_steps),
                ("bc_steps", args.bc_steps),
                ("steps_per_iteration", args.steps_per_iteration),
                ("nearest_obstacles", args.nearest_obstacles or None),
                ("alphas", args.alphas),
                ("gail_eval_every", args.gail_eval_every),
                ("seed", args.seed),
                ("no_stagger", None if args.stagger else ""),
                ("teacher", args.teacher),
                ("teacher_steps", args.teacher_steps),
            )
            if value is not None
        )
        + f"` ({wall_s / 60:.0f} min on a shared 2-core CPU, no GPU).",
        "",
        f"Stand-in for the human: the racer's `humanlike` bot through the racer's key map, "
        f"{args.demo_episodes} episodes of 60 s ({human_transitions:,} transitions; the paper: "
        f"220 episodes, 792,000 transitions). "
        + (
            f"Every driver, the bot included, races the racer with `nearest_obstacles` "
            f"{args.nearest_obstacles}: its 65 TORCS-like features plus the arc distance and "
            f"lateral offset of the {args.nearest_obstacles} nearest stationary cars ahead. "
            if args.nearest_obstacles
            else ""
        )
        + "DDPG teacher "
        f"{teacher_origin} (paper: 1e7 steps); τ_RL: {args.teacher_episodes} episodes of its "
        + (
            f"policy with Gaussian noise σ {args.teacher_noise} on its actions in the unit box "
            "(the executed, noisy actions are the demonstrations; the row 'DDPG's τ_RL' scores "
            "them). "
            if args.teacher_noise
            else "deterministic policy. "
        )
        + f"GAIL and the hybrids: TRPO generator, {args.gail_steps:,} steps for GAIL and "
        f"{args.hybrid_steps:,} for each hybrid (paper: 5e6 and 7.5e6) after a warm start of "
        f"{args.bc_steps:,} steps of behaviour cloning on the same α-weighted demonstrators "
        "(the Gaussian's mean by regression, its σ from the residuals; a CPU-budget shortcut "
        "the paper does not use), "
        f"KL bound {config.trpo.max_kl}, discriminator Adam lr "
        f"{config.discriminator_lr}"
        + (
            f", discriminator gradient penalty λ {config.gradient_penalty} (DAC's, at points "
            "between policy and demonstrated pairs; the paper's discriminator is "
            "unregularised). "
            if config.gradient_penalty
            else ". "
        )
        + (
            f"Each student scored is the moving average of its iterates' weights (decay "
            f"{config.policy_averaging} per TRPO iteration of {config.trpo.steps_per_iteration:,} "
            "steps, `GAILConfig.policy_averaging`), not one iterate. "
            if config.policy_averaging
            else ""
        )
        + (
            f"The students' {config.trpo.num_envs} cars start staggered over the episode's "
            "60 s (`TRPOConfig.stagger_episodes`), so that each TRPO batch of "
            f"{config.trpo.steps_per_iteration:,} steps spans the lap rather than the same "
            f"{config.trpo.steps_per_iteration / config.trpo.num_envs / GAMES['racer'].fps:.1f} "
            "s of it in every car. "
            if config.trpo.stagger_episodes
            else f"The students' {config.trpo.num_envs} cars drive in lockstep (`--no-stagger`). "
        )
        + (
            f"Each student is evaluated every {args.gail_eval_every:,} steps on the "
            f"{SELECTION_EPISODES} selection episodes, the behaviour-cloned start too (as "
            "the iterate of 0 steps), and the best is kept (the column 'kept at' below), as "
            "for the teacher; the adversarial game does not settle on a point, and the paper "
            "does not say which iterate it scored. "
            if args.gail_eval_every
            else ""
        )
        + f"Scores: {args.eval_episodes} fresh episodes per agent "
        "(the demonstrator's on fresh bot episodes too), the paper's metric: mean metres raced "
        "per 5 s window, 0 for a window with a crash or off-track.",
        "",
        "| Agent | Max | Min | Average | Std. | Identified as human |",
        "|---|---|---|---|---|---|",
    ]
    for name, summary in rows.items():
        lines.append(
            f"| {name} | {summary.max:.1f} | {summary.min:.1f} | {summary.average:.1f} | "
            f"{summary.std:.1f} | — |"
        )
    lines += [
        "",
        "The last column comes from a double-blind study of clips of these policies (run one "
        "from the service); it is not measured here.",
        "",
        "The paper's shape:",
        "",
        *(f"- {claim}: {'yes' if holds else '**no**'}" for claim, holds in checks),
        "",
        f"Hybrid α = 0.5 against the demonstrator, Welch's t-test over the scored episodes: "
        f"difference {hybrid_test[0]:+.1f} m per window, t = {hybrid_test[1]:.2f}, two-sided "
        f"p = {hybrid_test[2]:.2f}"
        + (" (not significant at 0.05)" if hybrid_test[2] >= 0.05 else "")
        + ".",
        "",
        "Paper (Table 3, metres per 5 s in TORCS): human 637.2 ± 31.1, DDPG 819.6 ± 0.5, GAIL "
        "527.3 ± 72.4, hybrid (α = 0.5) 661.2 ± 179.2.",
        "",
        f"α sweep (Fig. 8; [CSV]({os.path.relpath(args.sweep_csv, args.results.parent)})):",
        "",
        "| α | Average | Std. | Min | Max | kept at (env steps, selection score) "
        "| full lock | side changes/s |",
        "|---|---|---|---|---|---|---|---|",
        *(
            f"| {alpha:g} | {s.average:.1f} | {s.std:.1f} | {s.min:.1f} | {s.max:.1f} | "
            + ("last" if kept[alpha] is None else f"{kept[alpha][0]:,}, {kept[alpha][1]:.1f}")
            + f" | {student_styles[alpha].full_lock:.0%} "
            f"| {student_styles[alpha].side_changes_per_s:.1f} |"
            for alpha, s in sweep.items()
        ),
        "",
        f"Steering (the last two columns; {STYLE_EPISODES} episodes of each policy, seed "
        f"{STYLE_SEED:,}; the demonstrator on its scored episodes): the share of steps at full "
        "lock (|steering| > 0.95) and how often per second the steering changes side. "
        + "; ".join(f"{name}: {style}" for name, style in styles.items())
        + ".",
        "",
        f"![Racer: score against α]({os.path.relpath(args.sweep_png, args.results.parent)})",
        "",
        "Hyperparameters of the α = 0.5 run: `"
        + json.dumps(dataclasses.asdict(config), default=str)
        + "`.",
    ]
    replace_section(args.results, "Racer", "\n".join(lines), title="Results")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
