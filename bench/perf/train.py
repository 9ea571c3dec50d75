"""Training speed of the discrete agents, side by side with Stable-Baselines3, written to
`docs/benchmarks.md` (`## Training (discrete)`).

    nice -n 10 python -m bench.perf.train [--repeats 3]

Three measurements, each repeated, medians reported:

1. Our DQN (`agents.dqn`) against SB3's DQN on Apple: the same Q-network (MLP 64-64, ReLU), the
   same env (`humanlike/Apple-v0`; SB3 through its `DummyVecEnv` over the single env, its usual
   setting: one game, a gradient step every 4 env steps), the same hyperparameters where both
   have them (lr, γ, batch, replay size, ε schedule, target interval, Huber loss, gradient
   clipping 10), the same number of env steps. Ours steps `OUR_NUM_ENVS` games at once and
   takes `OUR_UPDATES` gradient steps per vector step, with the settings of `OUR_OVERRIDES` in
   place of the shared ones (SB3 keeps the shared ones and its defaults). Reported: env steps
   per second (wall and process CPU time, training only) and the final greedy score over
   `EVAL_EPISODES` episodes.
   The two runs of a repeat are interleaved in one process.
2. Wall time for our DQN to reach 1.5× the `humanlike` bot's average on Apple: the greedy policy
   is scored every `CHECK_INTERVAL` env steps (scoring time excluded).
3. Student training time on 16,000 demo frames (`agents.distill` at the paper's settings: the
   Markov student; the timed one beside it is `bench/perf/timed_students.py`).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DQN as SB3DQN
from stable_baselines3.common.vec_env import DummyVecEnv

from agents import distill
from agents.demonstrations import record_bot
from agents.distill import DistillConfig
from agents.dqn import DQNConfig, apple_config, train
from agents.evaluate import evaluate_policy, summarize_demonstrations
from agents.policy import Policy
from agents.training import Progress
from bench.doc_sections import publish
from bench.paths import BENCHMARKS_MD
from games import GAMES

ENV_ID = "humanlike/Apple-v0"
SIDE_BY_SIDE_STEPS = 300_000
OUR_NUM_ENVS = 32
OUR_UPDATES = 3
EVAL_EPISODES = 100
CHECK_INTERVAL = 100_000
TARGET_FACTOR = 1.5

SHARED = {
    "learning_rate": 5e-4,
    "gamma": 0.99,
    "batch_size": 128,
    "buffer_size": SIDE_BY_SIDE_STEPS,
    "learning_starts": 10_000,
    "target_update_interval": 5_000,
    "exploration_fraction": 0.3,
    "start_epsilon": 1.0,
    "end_epsilon": 0.1,
}

# Ours takes 3 gradient steps per 32 env steps (0.094 per env step, SB3 0.25): more would cost
# the speed, so each step must teach more. These settings make up for it at no cost in speed;
# how each was chosen, with its scores, is in docs/benchmarks.md ("Our DQN settings").
OUR_OVERRIDES: dict[str, Any] = {
    "exploration_fraction": 0.1,
    "double_q": True,
    "learning_rate": 1e-3,
    "target_update_interval": 2_500,
}


def _ours_config(seed: int) -> DQNConfig:
    return apple_config(
        **{**SHARED, **OUR_OVERRIDES},
        num_envs=OUR_NUM_ENVS,
        updates_per_step=OUR_UPDATES,
        total_steps=SIDE_BY_SIDE_STEPS,
        log_interval=SIDE_BY_SIDE_STEPS,
        hidden_sizes=(64, 64),
        seed=seed,
        device="cpu",
    )


class SB3Actor:
    def __init__(self, model: SB3DQN) -> None:
        self.model = model

    def act(self, observations: np.ndarray) -> np.ndarray:
        return self.model.predict(observations, deterministic=True)[0]


def _timed(run: Callable[[], Any]) -> tuple[Any, float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    result = run()
    return result, time.perf_counter() - wall, time.process_time() - cpu


def run_ours(seed: int) -> dict[str, float]:
    result, wall, cpu = _timed(lambda: train(_ours_config(seed)))
    score = evaluate_policy(result.policy, "apple", EVAL_EPISODES, seed=50_000).average
    return {
        "steps_per_s_wall": SIDE_BY_SIDE_STEPS / wall,
        "steps_per_s_cpu": SIDE_BY_SIDE_STEPS / cpu,
        "score": score,
    }


def run_sb3(seed: int) -> dict[str, float]:
    envs = DummyVecEnv([lambda: gym.make(ENV_ID)])
    model = SB3DQN(
        "MlpPolicy",
        envs,
        learning_rate=SHARED["learning_rate"],
        gamma=SHARED["gamma"],
        batch_size=SHARED["batch_size"],
        buffer_size=SHARED["buffer_size"],
        learning_starts=SHARED["learning_starts"],
        target_update_interval=SHARED["target_update_interval"],
        exploration_fraction=SHARED["exploration_fraction"],
        exploration_initial_eps=SHARED["start_epsilon"],
        exploration_final_eps=SHARED["end_epsilon"],
        train_freq=4,
        gradient_steps=1,
        max_grad_norm=10.0,
        policy_kwargs={"net_arch": [64, 64]},
        seed=seed,
        device="cpu",
    )
    _, wall, cpu = _timed(lambda: model.learn(total_timesteps=SIDE_BY_SIDE_STEPS))
    score = evaluate_policy(SB3Actor(model), "apple", EVAL_EPISODES, seed=50_000).average
    return {
        "steps_per_s_wall": SIDE_BY_SIDE_STEPS / wall,
        "steps_per_s_cpu": SIDE_BY_SIDE_STEPS / cpu,
        "score": score,
    }


def time_to_target(target: float, seed: int) -> dict[str, float]:
    """Seconds of training until the greedy policy averages `target` over 50 episodes."""
    reached: dict[str, float] = {}
    scores: list[float] = []

    def evaluate(policy: Policy) -> float:
        scores.append(evaluate_policy(policy, "apple", 50, seed=60_000).average)
        return scores[-1]

    def note(progress: Progress) -> None:
        # The policy of this row was scored just before the row was made.
        if not reached and scores and scores[-1] >= target and progress.point is not None:
            point = progress.point
            reached.update(seconds=point["seconds"], env_steps=point["env_steps"], score=scores[-1])

    config = apple_config(
        num_envs=64,
        total_steps=3_000_000,
        exploration_fraction=0.1,
        log_interval=CHECK_INTERVAL,
        eval_every=CHECK_INTERVAL,
        seed=seed,
        device="cpu",
    )
    result = train(config, progress=note, should_stop=lambda: bool(reached), evaluate=evaluate)
    return reached or {
        "seconds": float("nan"),
        "env_steps": result.curve[-1]["env_steps"],
        "score": float("nan"),
    }


def student_seconds(seed: int) -> float:
    demos = record_bot(GAMES["apple"], "humanlike", num_steps=16_000, seed=seed)
    teacher_config = apple_config(
        num_envs=16, total_steps=20_000, learning_starts=1_000, device="cpu"
    )
    teacher = train(teacher_config).policy
    result = distill.train(
        DistillConfig(alpha=0.93, seed=seed, device="cpu", timing="markov"), demos, teacher=teacher
    )
    return result.curve[-1]["seconds"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--sb3-repeats", type=int, default=None, help="SB3 runs (default: --repeats)"
    )
    arguments = parser.parse_args()
    torch.set_num_threads(1)
    load_before = Path("/proc/loadavg").read_text().split()[:3]

    sb3_repeats = arguments.repeats if arguments.sb3_repeats is None else arguments.sb3_repeats
    ours, sb3 = [], []
    for repeat in range(max(arguments.repeats, sb3_repeats)):
        if repeat < arguments.repeats:
            ours.append(run_ours(seed=repeat))
        if repeat < sb3_repeats:
            sb3.append(run_sb3(seed=repeat))
        print(f"repeat {repeat}: ours {ours[-1:]} SB3 {sb3[-1:]}", flush=True)

    bot = record_bot(GAMES["apple"], "humanlike", num_episodes=100, seed=10_000)
    bot_average = summarize_demonstrations(bot).average
    target = TARGET_FACTOR * bot_average
    reach = [time_to_target(target, seed=repeat) for repeat in range(arguments.repeats)]
    print(f"time to {target:.2f}: {reach}", flush=True)
    students = [student_seconds(seed=repeat) for repeat in range(arguments.repeats)]
    print(f"student seconds: {students}", flush=True)
    load_after = Path("/proc/loadavg").read_text().split()[:3]

    def median(rows: list[dict[str, float]], key: str) -> float:
        return statistics.median(row[key] for row in rows)

    speed_ratio = median(ours, "steps_per_s_wall") / median(sb3, "steps_per_s_wall")
    cpu_ratio = median(ours, "steps_per_s_cpu") / median(sb3, "steps_per_s_cpu")
    score_gap = median(ours, "score") - median(sb3, "score")
    shared = ", ".join(f"{key} {value:g}" for key, value in SHARED.items())
    overrides = ", ".join(f"{key} {value}" for key, value in OUR_OVERRIDES.items())
    side_by_side = [
        f"| {name} | {median(rows, 'steps_per_s_wall'):,.0f} | "
        f"{median(rows, 'steps_per_s_cpu'):,.0f} | {median(rows, 'score'):.2f} | "
        + ", ".join(f"{row['score']:.2f}" for row in rows)
        + " |"
        for name, rows in (("ours (agents.dqn)", ours), ("SB3 DQN", sb3))
    ]
    reach_runs = ", ".join(
        f"{run['seconds']:.0f} s at {run['env_steps']:,.0f} steps, score {run['score']:.2f}"
        for run in reach
    )
    body = "\n".join(
        [
            f"`nice -n 10 python -m bench.perf.train --repeats {arguments.repeats} --sb3-repeats "
            f"{sb3_repeats}` "
            f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}) on the 2-core CPU, no GPU, "
            f"shared with other work (load average {' '.join(load_before)} before, "
            f"{' '.join(load_after)} after), one torch thread. Medians of "
            f"{arguments.repeats} repeats ({sb3_repeats} for SB3, the slow side); wall time "
            "includes what other work took from the "
            "core, process CPU time is the code's own cost.",
            "",
            f"DQN on Apple, {SIDE_BY_SIDE_STEPS:,} env steps each, same MLP 64-64, same env and "
            f"shared hyperparameters ({shared}); ours: {OUR_NUM_ENVS} games in the NumPy vector "
            f"env, {OUR_UPDATES} gradient steps per vector step, and in place of the shared "
            f"settings: {overrides} (see `OUR_OVERRIDES`); SB3 2.9: `DummyVecEnv` of one "
            "env, a gradient step every 4 env steps. Final score: greedy policy, "
            f"{EVAL_EPISODES} episodes, same seeds.",
            "",
            "| | env steps/s (wall) | env steps/s (CPU) | final score (median) | per repeat |",
            "|---|---|---|---|---|",
            *side_by_side,
            f"| ratio ours / SB3 | {speed_ratio:.1f}× | {cpu_ratio:.1f}× | {score_gap:+.2f} | "
            "target ≥ 5× at a score ≥ SB3's |",
            "",
            f"Time for our DQN to reach {TARGET_FACTOR}× the `humanlike` bot's average "
            f"({bot_average:.2f} over 100 episodes, so {target:.2f}) on Apple: 64 games, "
            f"greedy score over 50 episodes checked every {CHECK_INTERVAL:,} env steps (checking "
            f"excluded): median {statistics.median(run['seconds'] for run in reach):.0f} s "
            f"({reach_runs}); target ≤ 10 min.",
            "",
            "Student training on 16,000 demo frames (14,500 train / 1,500 test, MLP 256-256, "
            f"dropout 0.5, Adam lr 1e-4, batch 64, {DistillConfig().epochs} epochs, α = 0.93): "
            f"median {statistics.median(students):.0f} s "
            f"(runs: {', '.join(f'{seconds:.0f} s' for seconds in students)}); target ≤ 60 s.",
        ]
    )
    publish(BENCHMARKS_MD, "Training (discrete)", body)


if __name__ == "__main__":
    main()
