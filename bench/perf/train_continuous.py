"""DDPG training speed and score on the racer: ours (`agents.ddpg`) against Stable-Baselines3's.

Both train the same networks (actor and critic MLPs with the same hidden layers, ReLU, tanh
actor output, layer normalisation unless `--no-layer-norm`; SB3's actor and critic are swapped
for ours) for the same number of environment steps, with the same batch size, γ, τ, the paper's
learning rates (critic 1e-4, actor 1e-3; SB3's single schedule is overridden) and the same
Gaussian exploration noise, on a CPU thread each (one torch thread). The differences are the ones
the design is about: ours drives `--num-envs` cars in one batched env and keeps its replay buffer
in preallocated tensors; SB3 steps one car per gradient update through NumPy buffers.

Reported per implementation and seed (`--seeds`; DDPG's score on the racer varies a lot from
seed to seed, so one run each says little): training steps/s over the whole run (env steps plus
updates), the number of gradient updates, and the final deterministic policy's score table on
`--eval-episodes` racer episodes (the paper's 5 s window metric, `agents.evaluate`); then the
mean score over seeds and interleaved speed repeats. The table replaces the
`## Training (continuous)` section of docs/benchmarks.md.

    nice -n 10 python -m bench.perf.train_continuous --total-steps 100000

The training settings are `agents.ddpg.DDPGConfig`'s fields as flags (`bench.cli`), at this
bench's defaults (`SCRIPT_DEFAULTS`); SB3 trains from the same config with one car.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.spaces.utils import flatdim

import games  # noqa: F401  (registers humanlike/Racer-v0)
from agents.ddpg import DDPGConfig
from agents.ddpg import train as train_ddpg
from agents.evaluate import ScoreSummary, evaluate_policy
from agents.networks import build_network, mlp_spec
from bench.cli import add_fields, command_flags, from_args
from bench.doc_sections import publish
from bench.paths import BENCHMARKS_MD

ENV_ID = "humanlike/Racer-v0"


class SB3Actor:
    """SB3's deterministic actor behind the `act(batch)` interface of `agents.evaluate`."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def act(self, observations: np.ndarray) -> np.ndarray:
        actions, _ = self.model.predict(observations, deterministic=True)
        return actions


def layer_normalised_sb3_policy() -> type:
    """SB3's TD3/DDPG policy with our layer-normalised MLPs as actor and critic, so that both
    implementations train the same networks (SB3's own MLPs have no layer normalisation)."""
    from stable_baselines3.td3.policies import TD3Policy

    class LayerNormPolicy(TD3Policy):
        def make_actor(self, features_extractor: Any = None) -> Any:
            actor = super().make_actor(features_extractor)
            actor.mu = build_network(
                mlp_spec(
                    actor.features_dim,
                    flatdim(self.action_space),
                    self.net_arch,
                    output_activation="tanh",
                    layer_norm=True,
                )
            ).to(self.device)
            return actor

        def make_critic(self, features_extractor: Any = None) -> Any:
            critic = super().make_critic(features_extractor)
            input_dim = critic.features_extractor.features_dim + flatdim(self.action_space)
            for index in range(critic.n_critics):
                network = build_network(mlp_spec(input_dim, 1, self.net_arch, layer_norm=True)).to(
                    self.device
                )
                setattr(critic, f"qf{index}", network)
                critic.q_networks[index] = network
            return critic

    return LayerNormPolicy


def run_sb3(config: DDPGConfig) -> tuple[SB3Actor, dict[str, float]]:
    from stable_baselines3 import DDPG
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.utils import update_learning_rate

    class PaperRatesDDPG(DDPG):
        """SB3's DDPG with the paper's two learning rates (SB3 has one schedule for both)."""

        def _update_learning_rate(self, optimizers: Any) -> None:
            update_learning_rate(self.actor.optimizer, config.actor_lr)
            update_learning_rate(self.critic.optimizer, config.critic_lr)

    env = gym.make(ENV_ID)
    act_dim = env.action_space.shape[0]
    model = PaperRatesDDPG(
        layer_normalised_sb3_policy() if config.layer_norm else "MlpPolicy",
        env,
        learning_rate=config.actor_lr,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=config.tau,
        gamma=config.gamma,
        action_noise=NormalActionNoise(
            np.asarray(config.exploration_bias or np.zeros(act_dim)),
            config.exploration_noise * np.ones(act_dim),
        ),
        policy_kwargs={"net_arch": list(config.hidden_sizes)},
        seed=config.seed,
        device="cpu",
    )
    started = time.perf_counter()
    model.learn(total_timesteps=config.total_steps)
    wall_s = time.perf_counter() - started
    env.close()
    return SB3Actor(model), {
        "steps_per_second": config.total_steps / wall_s,
        "wall_s": wall_s,
        "gradient_updates": float(model._n_updates),
    }


def speed_repeats(config: DDPGConfig, speed_steps: int, repeats: int) -> dict[str, list[float]]:
    """Steps/s of short runs, interleaved: ours as configured, ours with as many updates per
    env step as SB3 (only when that differs from ours as configured), and SB3."""
    short = dataclasses.replace(
        config, total_steps=speed_steps, learning_starts=1_024, buffer_size=speed_steps
    )
    ours = {"ours": short}
    if short.gradient_steps != short.num_envs:
        ours["ours_equal"] = dataclasses.replace(short, gradient_steps=short.num_envs)
    sb3 = dataclasses.replace(short, num_envs=1, gradient_steps=1)
    speeds: dict[str, list[float]] = {key: [] for key in (*ours, "sb3")}
    for repeat in range(repeats):
        for key, ours_config in ours.items():
            speeds[key].append(train_ddpg(ours_config).metrics["steps_per_second"])
        speeds["sb3"].append(run_sb3(sb3)[1]["steps_per_second"])
        print(
            f"speed repeat {repeat}:", {key: round(v[-1]) for key, v in speeds.items()}, flush=True
        )
    return speeds


def score_verdict(
    runs: dict[tuple[str, int], tuple[dict[str, float], ScoreSummary]], seeds: list[int]
) -> str:
    """Ours against SB3 on the seeds' average scores: 'equal' while the difference is within two
    standard errors of the seed-to-seed spread (with one seed, the plain comparison)."""
    ours = [runs["ours", seed][1].average for seed in seeds]
    sb3 = [runs["sb3", seed][1].average for seed in seeds]
    difference = statistics.mean(ours) - statistics.mean(sb3)
    count = len(seeds)
    if count > 1:
        error = (statistics.variance(ours) / count + statistics.variance(sb3) / count) ** 0.5
        if abs(difference) < 2 * error:
            return (
                f"equal within the seeds' spread: difference {difference:+.1f}, standard error "
                f"{error:.1f}"
            )
    verdict = "better" if difference > 0 else "worse" if difference < 0 else "equal"
    return f"{verdict}: difference {difference:+.1f}"


SCRIPT_DEFAULTS = {
    "total_steps": 100_000,
    "num_envs": 8,
    "gradient_steps": 8,
    "learning_starts": 5_000,
    "hidden_sizes": (64, 64),
    "layer_norm": True,
    "exploration_noise": 0.2,
    "exploration_bias": (0.0, 0.3),
    "warm_up_noise": True,
    "compile_updates": True,
    "stagger_episodes": True,
    "device": "cpu",
}
"""This bench's settings where they are not `DDPGConfig`'s: a short run of small networks that
explores with the pedal pressed, as DDPG drivers for TORCS do."""
SHOWN = ("total_steps", "num_envs", "gradient_steps", "exploration_noise", "exploration_bias")
"""The fields the section's command line always names; any other is named where it differs
from this bench's default."""


def parser() -> argparse.ArgumentParser:
    """Every `DDPGConfig` field as a flag (`bench.cli`) at this bench's defaults, but those the
    bench sets itself (the env, the seeds, a replay buffer holding the whole run); and the
    bench's own."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_fields(
        parser,
        DDPGConfig,
        defaults=SCRIPT_DEFAULTS,
        exclude=("env_id", "env_kwargs", "buffer_size", "seed"),
    )
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=3, help="training runs per implementation")
    parser.add_argument(
        "--first-seed", type=int, default=0, help="the runs' seeds: first, first + 1, ..."
    )
    parser.add_argument("--speed-repeats", type=int, default=3)
    parser.add_argument("--speed-steps", type=int, default=10_000)
    parser.add_argument("--output", type=Path, default=BENCHMARKS_MD)
    return parser


def _rate(value: float) -> str:
    """A learning rate as the paper writes it: 1e-4."""
    return f"{value:.0e}".replace("e-0", "e-")


def main() -> None:
    command_line = parser()
    args = command_line.parse_args()
    config = from_args(
        DDPGConfig,
        argparse.Namespace(**vars(args), buffer_size=min(args.total_steps, 1_000_000)),
        command_line,
    )
    torch.set_num_threads(1)

    # (implementation, seed) → the run's metrics and the final policy's scores
    runs: dict[tuple[str, int], tuple[dict[str, float], ScoreSummary]] = {}
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    for seed in seeds:
        seeded = dataclasses.replace(config, seed=seed)
        ours = train_ddpg(seeded)
        ours_policy, ours_metrics = ours.policy, ours.metrics
        print(f"ours seed {seed}: {ours_metrics['steps_per_second']:.0f} steps/s", flush=True)
        sb3_actor, sb3_metrics = run_sb3(dataclasses.replace(seeded, num_envs=1, gradient_steps=1))
        print(f"SB3 seed {seed}: {sb3_metrics['steps_per_second']:.0f} steps/s", flush=True)
        for key, actor, metrics in (
            ("ours", ours_policy, ours_metrics),
            ("sb3", sb3_actor, sb3_metrics),
        ):
            summary = evaluate_policy(
                actor, "racer", num_episodes=args.eval_episodes, num_envs=10, seed=10_000
            )
            runs[key, seed] = (metrics, summary)
            print(key, seed, summary, flush=True)
    names = {
        "ours": f"ours ({config.num_envs} cars batched)",
        "sb3": "Stable-Baselines3 DDPG (1 car)",
    }
    mean_score = {
        key: statistics.mean(runs[key, seed][1].average for seed in seeds) for key in names
    }

    speeds = speed_repeats(config, args.speed_steps, args.speed_repeats)
    # The long runs' speed with the compilation counted as training time.
    whole_run_ratio = statistics.mean(
        config.total_steps / (runs["ours", seed][0]["wall_s"] + runs["ours", seed][0]["compile_s"])
        for seed in seeds
    ) / statistics.mean(runs["sb3", seed][0]["steps_per_second"] for seed in seeds)
    ratio = statistics.median(speeds["ours"]) / statistics.median(speeds["sb3"])
    equal_ratio = (
        statistics.median(speeds["ours_equal"]) / statistics.median(speeds["sb3"])
        if "ours_equal" in speeds
        else ratio
    )
    lines = [
        f"`python -m {__spec__.name} {command_flags(config, command_line, SHOWN)} "
        f"--eval-episodes {args.eval_episodes} --seeds {args.seeds}"
        f"{f' --first-seed {args.first_seed}' if args.first_seed else ''}` "
        f"(`nice -n 10`, one torch thread each, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, both in the same process, one after the other, seed by "
        f"seed). Same actor and critic MLPs {list(config.hidden_sizes)}"
        f"{' with layer normalisation' if config.layer_norm else ''}, batch {config.batch_size}, "
        f"γ {config.gamma}, τ {config.tau}, critic lr {_rate(config.critic_lr)}, actor lr "
        f"{_rate(config.actor_lr)}, Gaussian noise σ {config.exploration_noise}"
        f"{f' (pedal mean {config.exploration_bias[1]})' if config.exploration_bias else ''}, "
        f"{config.learning_starts:,} random steps first, {config.total_steps:,} env steps each. "
        "One training run per seed and implementation; "
        f"the score is the final deterministic policy (no checkpoint selection) over "
        f"{args.eval_episodes} racer episodes of 60 s (score = mean metres per 5 s window, 0 for "
        "a window with a crash or off-track).",
        "",
        "| implementation | seed | steps/s | gradient updates | wall s | compile s | score avg "
        "| std | min | max |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (key, seed), (metrics, summary) in sorted(runs.items()):
        lines.append(
            f"| {names[key]} | {seed} | {metrics['steps_per_second']:,.0f} | "
            f"{metrics['gradient_updates']:,.0f} | {metrics['wall_s']:,.0f} | "
            f"{metrics.get('compile_s', 0.0):.0f} | {summary.average:.1f} | {summary.std:.1f} | "
            f"{summary.min:.1f} | {summary.max:.1f} |"
        )
    lines += ["", "Mean over seeds of the average score:", ""]
    for key, name in names.items():
        averages = [runs[key, seed][1].average for seed in seeds]
        spread = f" ± {statistics.stdev(averages):.1f}" if len(averages) > 1 else ""
        lines.append(f"- {name}: {mean_score[key]:.1f}{spread} ({args.seeds} seeds)")
    lines += [
        "",
        f"Speed, {args.speed_repeats} interleaved repeats of {args.speed_steps:,} steps each "
        "(1,024 random steps, then learning; medians, min–max), so that both see the same "
        "machine load; ours' steps/s leave out its compilation, which the long runs above "
        "count:",
        "",
        "| implementation | updates per env step | steps/s (median) | min–max |",
        "|---|---|---|---|",
    ]
    for key, name, updates in (
        ("ours", f"ours, {config.num_envs} cars batched", config.gradient_steps / config.num_envs),
        ("ours_equal", f"ours, {config.num_envs} cars, as many updates as SB3", 1.0),
        ("sb3", "Stable-Baselines3 DDPG, 1 car", 1.0),
    ):
        if key not in speeds:
            continue  # ours as configured already makes as many updates as SB3
        values = speeds[key]
        lines.append(
            f"| {name} | {updates:g} | {statistics.median(values):,.0f} | "
            f"{min(values):,.0f}–{max(values):,.0f} |"
        )
    lines += [
        "",
        f"Speed ratio ours / SB3: **{ratio:.1f}×** (target ≥ 3× at an equal or better score); "
        f"at an equal number of updates {equal_ratio:.1f}×; over the long runs above, with our "
        f"compilation counted as training time (the 'compile s' column: "
        f"{'on' if config.compile_updates else 'off'}, `--compile-updates`), "
        f"{whole_run_ratio:.1f}×. Final score, "
        f"mean over {args.seeds} seed(s): ours {mean_score['ours']:.1f}, SB3 "
        f"{mean_score['sb3']:.1f} ({score_verdict(runs, seeds)})"
        + (
            "; neither policy drives yet at this budget, so the scores say nothing about "
            "which learns better."
            if max(mean_score.values()) < 1.0
            else "."
        ),
        (
            "Ours makes `--gradient-steps` updates per batched step of all cars, so it does "
            "fewer, not cheaper, updates per env step than SB3; that buys speed at the cost of "
            "score per env step."
            if config.gradient_steps < config.num_envs
            else "Ours makes as many updates per env step as SB3 (`--gradient-steps` = "
            "`--num-envs`): the same algorithm at the same update-to-data ratio, so the speed "
            "ratio is the cost of an update and of an env step, not fewer updates."
        ),
    ]
    publish(args.output, "Training (continuous)", "\n".join(lines))


if __name__ == "__main__":
    main()
