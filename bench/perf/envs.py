"""Environment speed, side by side with its peer in one run, and the Apple calibration.

1. Batched envs: steps/s of each game's `vector_entry_point` env (4,096 games) against
   `gymnasium.vector.SyncVectorEnv` over the single env (fewer games and steps, since it is about
   a thousand times slower; both are reported per game-step), several repeats, medians, ratio.
   One row per entry of `VECTOR_CASES`; a game with a batched env adds its case there.
2. Streaming cost: the play env's step + render + JPEG encode (OpenCV, quality 80) per frame, for
   every game in `games.GAMES`: what the streaming session pays each tick.
3. `--calibrate`: Apple's two bots over `--episodes` episodes (mean, std, min, max of the
   score), Gopher's heuristic bot against random play, and the racer's `humanlike` and `fast`
   drivers over `--racer-episodes` episodes (the paper's 5 s window score); the figures
   docs/games.md quotes. Every score is the game's own `GameSpec.score`.

    python -m bench.perf.envs                 # speed tables (about a minute)
    python -m bench.perf.envs --calibrate     # plus the bots' scores

NumPy's element-wise operations run on one thread, so the batched figures are one core's.
Every figure is given in wall time and in this process's CPU time: on a shared machine the CPU
time is the code's own cost, the wall time adds the time other work held the core. Every
measurement is bounded by a fixed number of steps; run it with `nice` on a shared machine.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import gymnasium as gym
import numpy as np

import games
from games import GAMES, gopher


@dataclass(frozen=True)
class VectorCase:
    """One batched env against SyncVectorEnv over its single env."""

    env_id: str
    num_envs: int = 4096
    steps: int = 300
    sync_num_envs: int = 16
    sync_steps: int = 300


VECTOR_CASES: dict[str, VectorCase] = {
    "apple": VectorCase("humanlike/Apple-v0"),
    "racer": VectorCase("humanlike/Racer-v0"),
}


class _Clock:
    """Wall time and this process's CPU time of a block. On a shared machine the CPU time is
    the code's own cost; the wall time adds the time other work held the core."""

    def __enter__(self) -> _Clock:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self._wall
        self.cpu = time.process_time() - self._cpu


def _steps_per_second(env: gym.vector.VectorEnv, steps: int, seed: int) -> tuple[float, float]:
    """(wall, CPU) game-steps per second of `steps` batched steps on random actions."""
    env.action_space.seed(seed)
    action_pool = [env.action_space.sample() for _ in range(32)]
    env.reset(seed=seed)
    with _Clock() as clock:
        for step in range(steps):
            env.step(action_pool[step % len(action_pool)])
    game_steps = env.num_envs * steps
    return game_steps / clock.wall, game_steps / clock.cpu


def bench_vector(case: VectorCase, repeats: int) -> dict[str, float]:
    """Medians over repeats, batched and SyncVectorEnv interleaved so both see the same load."""
    batched = gym.make_vec(
        case.env_id, num_envs=case.num_envs, vectorization_mode="vector_entry_point"
    )
    sync = gym.make_vec(case.env_id, num_envs=case.sync_num_envs, vectorization_mode="sync")
    batched_runs, sync_runs = [], []
    for repeat in range(repeats):
        batched_runs.append(_steps_per_second(batched, case.steps, seed=repeat))
        sync_runs.append(_steps_per_second(sync, case.sync_steps, seed=repeat))
    batched.close()
    sync.close()
    batched_wall, batched_cpu = (
        statistics.median(runs) for runs in zip(*batched_runs, strict=True)
    )
    sync_wall, sync_cpu = (statistics.median(runs) for runs in zip(*sync_runs, strict=True))
    return {
        "batched_wall": batched_wall,
        "batched_cpu": batched_cpu,
        "sync_wall": sync_wall,
        "sync_cpu": sync_cpu,
        "ratio_wall": batched_wall / sync_wall,
        "ratio_cpu": batched_cpu / sync_cpu,
    }


def bench_frame_cost(name: str, frames: int, repeats: int) -> tuple[float, float]:
    """Medians over repeats of the (wall, CPU) ms per play-env step + render + JPEG encode."""
    env = GAMES[name].make_play_env()
    env.action_space.seed(0)
    runs = []
    for repeat in range(repeats):
        env.reset(seed=repeat)
        actions = [env.action_space.sample() for _ in range(frames)]
        with _Clock() as clock:
            for action in actions:
                _, _, terminated, truncated, _ = env.step(action)
                frame = env.render()
                cv2.imencode(".jpg", frame[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 80])
                if terminated or truncated:
                    env.reset()
        runs.append((clock.wall * 1000 / frames, clock.cpu * 1000 / frames))
    env.close()
    wall, cpu = (statistics.median(values) for values in zip(*runs, strict=True))
    return wall, cpu


def _play_episode(
    env: gym.Env, choose_action: Callable[[Any, dict[str, Any]], Any], seed: int
) -> tuple[list[float], list[dict[str, Any]]]:
    observation, info = env.reset(seed=seed)
    rewards, infos = [], []
    done = False
    while not done:
        observation, reward, terminated, truncated, info = env.step(
            choose_action(observation, info)
        )
        rewards.append(reward)
        infos.append(info)
        done = terminated or truncated
    return rewards, infos


def bot_scores(game: str, bot_name: str, episodes: int) -> list[float]:
    """Scores of a game's bot playing the play env through the key map, seeds 0..episodes-1."""
    spec = GAMES[game]
    env, bot, key_map = spec.make_play_env(), spec.bots[bot_name](), spec.make_key_map()
    scores = []
    for seed in range(episodes):
        bot.reset(seed=seed)
        key_map.reset()
        episode = _play_episode(env, lambda obs, info: key_map(bot.held_keys(obs, info)), seed)
        scores.append(spec.score(*episode))
    env.close()
    return scores


def random_scores(game: str, episodes: int) -> list[float]:
    spec = GAMES[game]
    env = spec.make_play_env()
    scores = []
    for seed in range(episodes):
        env.action_space.seed(seed)
        episode = _play_episode(env, lambda obs, info: env.action_space.sample(), seed)
        scores.append(spec.score(*episode))
    env.close()
    return scores


def _summary(scores: list[float]) -> str:
    return (
        f"{np.mean(scores):.2f} | {np.std(scores):.2f} | {min(scores):.0f} | {max(scores):.0f} "
        f"| {len(scores)}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", type=int, default=900, help="frames per frame-cost repeat")
    parser.add_argument("--calibrate", action="store_true", help="also measure the bots' scores")
    parser.add_argument("--episodes", type=int, default=100, help="Apple episodes per bot")
    parser.add_argument("--gopher-episodes", type=int, default=10)
    parser.add_argument("--racer-episodes", type=int, default=30)
    args = parser.parse_args()

    print(f"gymnasium {gym.__version__}, numpy {np.__version__}, {args.repeats} repeats")
    print("\nBatched env vs SyncVectorEnv, game-steps/s (wall / CPU time), medians:")
    print("\n| game | batched (N) | SyncVectorEnv (N) | ratio |")
    print("|---|---|---|---|")
    for name, case in VECTOR_CASES.items():
        result = bench_vector(case, args.repeats)
        print(
            f"| {name} | {result['batched_wall']:,.0f} / {result['batched_cpu']:,.0f} "
            f"({case.num_envs}) | {result['sync_wall']:,.0f} / {result['sync_cpu']:,.0f} "
            f"({case.sync_num_envs}) | {result['ratio_wall']:,.0f}x / "
            f"{result['ratio_cpu']:,.0f}x |"
        )

    print("\n| game | step + render + JPEG q80, ms/frame (wall / CPU) | frame size |")
    print("|---|---|---|")
    for name in sorted(games.GAMES):
        env = GAMES[name].make_play_env()
        env.reset(seed=0)
        height, width, _ = env.render().shape
        env.close()
        wall, cpu = bench_frame_cost(name, args.frames, args.repeats)
        print(f"| {name} | {wall:.3f} / {cpu:.3f} | {width}x{height} |")

    if args.calibrate:
        print("\n| game | player | mean | std | min | max | episodes |")
        print("|---|---|---|---|---|---|---|")
        for bot_name in ("optimal", "humanlike"):
            scores = bot_scores("apple", bot_name, args.episodes)
            print(f"| apple | {bot_name} | {_summary(scores)} |")
        gopher_frames = int(gopher.PLAY_DURATION_S * gopher.FPS)
        print(f"(gopher episodes end at game over or {gopher_frames} frames)")
        heuristic = bot_scores("gopher", "heuristic", args.gopher_episodes)
        print(f"| gopher | heuristic | {_summary(heuristic)} |")
        print(f"| gopher | random | {_summary(random_scores('gopher', args.gopher_episodes))} |")
        for bot_name in ("humanlike", "fast"):
            scores = bot_scores("racer", bot_name, args.racer_episodes)
            print(f"| racer | {bot_name} | {_summary(scores)} |")


if __name__ == "__main__":
    main()
