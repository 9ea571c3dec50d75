"""What a timed student costs beside the paper's Markov one, side by side, written to
`docs/benchmarks.md` (`## Timed students`).

    python -m bench.perf.timed_students [--repeats 3]

Each repeat records 16,000 Apple demo frames of the `humanlike` bot and a small DQN teacher
(20,000 env steps, as `bench/perf/train.py`'s student measurement), then trains the hybrid at
α = 0.93 twice on them, once Markov (`timing="markov"`) and once timed (`timing="hold"`, the
default), the two interleaved in one process, and times each design's acting: 900 steps of a
batch of 100 Apple games (`Policy.act`, the timed student carrying its context). Medians over the
repeats; one torch thread.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from agents import distill
from agents.demonstrations import record_bot
from agents.distill import DistillConfig
from agents.dqn import apple_config, train
from agents.envs import VectorStepper, make_vector_env
from agents.policy import Policy
from bench.doc_sections import publish
from bench.paths import BENCHMARKS_MD
from games import GAMES

DESIGNS = ("markov", "hold")
ACT_STEPS = 900
ACT_GAMES = 100


def act_seconds(policy: Policy) -> float:
    """Seconds of `Policy.act` alone over `ACT_STEPS` steps of `ACT_GAMES` games."""
    stepper = VectorStepper(make_vector_env(GAMES["apple"].env_id, ACT_GAMES), reward_dtype=None)
    observations = stepper.reset(seed=0)
    policy.seed(0)
    policy.reset()
    acting = 0.0
    for _ in range(ACT_STEPS):
        started = time.perf_counter()
        actions = np.asarray(policy.act(observations))
        acting += time.perf_counter() - started
        step = stepper.step(actions)
        observations = step.obs
        policy.start_episodes(~step.valid)
    stepper.envs.close()
    return acting


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    arguments = parser.parse_args()
    torch.set_num_threads(1)
    load_before = Path("/proc/loadavg").read_text().split()[:3]
    trained: dict[str, list[float]] = {design: [] for design in DESIGNS}
    acting: dict[str, list[float]] = {design: [] for design in DESIGNS}
    for repeat in range(arguments.repeats):
        demos = record_bot(GAMES["apple"], "humanlike", num_steps=16_000, seed=repeat)
        teacher_config = apple_config(
            num_envs=16, total_steps=20_000, learning_starts=1_000, device="cpu", seed=repeat
        )
        teacher = train(teacher_config).policy
        for design in DESIGNS:
            config = DistillConfig(alpha=0.93, seed=repeat, device="cpu", timing=design)
            result = distill.train(config, demos, teacher=teacher)
            trained[design].append(result.curve[-1]["seconds"])
            acting[design].append(act_seconds(result.policy))
            print(design, trained[design][-1], acting[design][-1], flush=True)
    load_after = Path("/proc/loadavg").read_text().split()[:3]

    def runs(values: list[float], digits: int) -> str:
        return ", ".join(f"{value:.{digits}f} s" for value in values)

    median = {design: statistics.median(trained[design]) for design in DESIGNS}
    act_median = {design: statistics.median(acting[design]) for design in DESIGNS}
    body = "\n".join(
        [
            f"`python -m bench.perf.timed_students --repeats {arguments.repeats}` (load average "
            f"{' '.join(load_before)} before, {' '.join(load_after)} after; 2-core CPU, one "
            "torch thread). The hybrid at α = 0.93 on 16,000 Apple demo frames, 100 epochs, "
            "MLP 256-256, Markov and timed from the same demos and teacher, interleaved; acting: "
            f"{ACT_STEPS} steps of {ACT_GAMES} games, `Policy.act` alone.",
            "",
            "| student | training (median) | runs | acting (median) | runs |",
            "|---|---|---|---|---|",
            *(
                f"| {design} | {median[design]:.1f} s | {runs(trained[design], 1)} | "
                f"{act_median[design]:.2f} s | {runs(acting[design], 2)} |"
                for design in DESIGNS
            ),
            f"| ratio hold / markov | {median['hold'] / median['markov']:.2f}× | | "
            f"{act_median['hold'] / act_median['markov']:.2f}× | |",
            "",
            "The timed student reads a longer input (the context) and its loss forms the whole "
            "distribution given the context; acting, it builds each row's context in NumPy. Per "
            f"step of {ACT_GAMES} games it acts in "
            f"{act_median['hold'] / ACT_STEPS * 1000:.2f} ms, against a 30 frames/s game's "
            "33 ms tick.",
        ]
    )
    publish(BENCHMARKS_MD, "Timed students", body)


if __name__ == "__main__":
    main()
