"""Gopher's batched envs side by side: ale-py's `AtariVectorEnv` against gymnasium's
`SyncVectorEnv`, the same number of games, the same random actions, repeats interleaved.

    nice -n 10 python -m bench.perf.gopher_vector_envs --num-envs 16 --steps 1000 --repeats 3

Cases (all at ALE v5's settings: frame skip 4, sticky actions 0.25, the minimal action set):

- `sync ram`: `SyncVectorEnv` of `ALE/Gopher-v5` on RAM (128 bytes), what the RAM teacher trains on;
- `sync frames`: `SyncVectorEnv` of `humanlike/Gopher-v0` with `obs_type="frames"` (gymnasium's
  `AtariPreprocessing` and a 4-frame stack, 84x84 grayscale);
- `AtariVectorEnv frames, N threads`: ale-py's C++ batched env with the same preprocessing
  (84x84 grayscale, max-pooled, 4 stacked, no no-op starts, no fire reset, unclipped rewards), on
  1 and on 2 threads. It has no RAM observation (its observations are always images), so on RAM
  only `SyncVectorEnv` can be measured.

Each figure is agent steps per second (games × batched steps / wall seconds) and the process's
CPU seconds per 1,000 agent steps (its threads included). It also reports whether each env
pickles, which a training checkpoint needs (`agents.envs.env_state`).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import ale_py
import cloudpickle
import gymnasium as gym
import numpy as np
from ale_py.vector_env import AtariVectorEnv

import games  # noqa: F401  (registers humanlike/Gopher-v0)
from games import gopher

gym.register_envs(ale_py)


@dataclass(frozen=True)
class Case:
    name: str
    make: Callable[[int], gym.vector.VectorEnv]


def sync_ram(num_envs: int) -> gym.vector.VectorEnv:
    return gym.make_vec(
        "ALE/Gopher-v5", num_envs=num_envs, vectorization_mode="sync", obs_type="ram"
    )


def sync_frames(num_envs: int) -> gym.vector.VectorEnv:
    return gym.make_vec(
        "humanlike/Gopher-v0", num_envs=num_envs, vectorization_mode="sync", obs_type="frames"
    )


def atari_vector(num_threads: int) -> Callable[[int], gym.vector.VectorEnv]:
    def make(num_envs: int) -> gym.vector.VectorEnv:
        return AtariVectorEnv(
            "gopher",
            num_envs,
            num_threads=num_threads,
            repeat_action_probability=gopher.STICKY_ACTION_PROBABILITY,
            frameskip=gopher.AGENT_FRAME_SKIP,
            stack_num=gopher.FRAME_STACK,
            img_height=gopher.FRAME_SIZE,
            img_width=gopher.FRAME_SIZE,
            noop_max=0,
            use_fire_reset=False,
            reward_clipping=False,
            max_num_frames_per_episode=gopher.ALE_MAX_FRAMES,
        )

    return make


CASES = (
    Case("sync ram", sync_ram),
    Case("sync frames", sync_frames),
    Case("AtariVectorEnv frames, 1 thread", atari_vector(1)),
    Case("AtariVectorEnv frames, 2 threads", atari_vector(2)),
)


def measure(case: Case, num_envs: int, steps: int, seed: int) -> tuple[float, float]:
    """(agent steps per wall second, CPU seconds per 1,000 agent steps) of `steps` batched
    steps of random actions after a reset."""
    envs = case.make(num_envs)
    rng = np.random.default_rng(seed)
    num_actions = int(envs.single_action_space.n)  # type: ignore[attr-defined]
    actions = rng.integers(0, num_actions, size=(steps, num_envs), dtype=np.int64)
    envs.reset(seed=seed)
    wall, cpu = time.perf_counter(), time.process_time()
    for step in range(steps):
        envs.step(actions[step])
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    envs.close()
    agent_steps = steps * num_envs
    return agent_steps / wall, 1000.0 * cpu / agent_steps


def pickles(case: Case, num_envs: int) -> str:
    envs = case.make(num_envs)
    try:
        cloudpickle.loads(cloudpickle.dumps(envs))
        return "yes"
    except Exception as error:  # what a checkpoint would hit, reported, not raised
        return f"no ({type(error).__name__})"
    finally:
        envs.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=1000, help="batched steps per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    rates: dict[str, list[float]] = {case.name: [] for case in CASES}
    costs: dict[str, list[float]] = {case.name: [] for case in CASES}
    for repeat in range(args.repeats):
        for case in CASES:
            rate, cost = measure(case, args.num_envs, args.steps, seed=repeat)
            rates[case.name].append(rate)
            costs[case.name].append(cost)
            print(f"repeat {repeat + 1} {case.name}: {rate:,.0f} steps/s, {cost:.3f} CPU s/1k")

    baseline = statistics.median(rates["sync ram"])
    print()
    print(
        "| env | observation | agent steps/s (median) | repeats | CPU s per 1,000 steps "
        "(median) | vs sync ram | pickles |"
    )
    print("|---|---|---|---|---|---|---|")
    for case in CASES:
        median = statistics.median(rates[case.name])
        repeats = ", ".join(f"{rate:,.0f}" for rate in rates[case.name])
        observation = "RAM (128)" if "ram" in case.name else "4×84×84"
        print(
            f"| {case.name} | {observation} | {median:,.0f} | {repeats} | "
            f"{statistics.median(costs[case.name]):.3f} | {median / baseline:.2f}× | "
            f"{pickles(case, args.num_envs)} |"
        )


if __name__ == "__main__":
    main()
