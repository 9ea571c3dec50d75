"""Clip rendering benchmark: replay + render and H.264 encoding of one study clip per game.

    python -m bench.perf.clips --repeats 5 [--write]

For each game a bot plays one episode on the play env (seed 0, as `record_demos` would record
it), then `app.study.clips` makes the study's clip of it (the paper's length: 15 s Apple and
Gopher, 30 s racer; the game's default clip size and frame rate) `--repeats` times. Reported,
medians over the repeats:

- replay + render: the replay from the seed to the window's end (observations checked against
  the recording), the game's renderer on each window state and the letterbox fit;
- encode: `encode_mp4` of those frames (libx264 veryfast CRF 23, one thread);
- total: `render_clip` end to end, as the `render_clips` job runs it (also as wall time).

Times are CPU seconds of the process (`time.process_time`), so a busy machine does not
inflate them.

Everything runs on one core: the encoder has one thread, the rest is one Python thread (run it
under `taskset -c 0` to pin it). `--write` puts the table in docs/benchmarks.md (`## Clips`).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from agents.demonstrations import Episode
from app.study.clips import (
    STUDY_CLIP_SECONDS,
    choose_window,
    clip_frames,
    default_format,
    encode_mp4,
    render_clip,
)
from bench.doc_sections import publish
from bench.paths import BENCHMARKS_MD
from games import GAMES

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

BOTS = {"apple": "humanlike", "gopher": "heuristic", "racer": "humanlike"}


def bot_episode(game: str, seed: int = 0) -> Episode:
    """One episode of the game's bot on the play env, recorded as the session records it."""
    spec = GAMES[game]
    env = spec.make_play_env()
    observation, info = env.reset(seed=seed)
    bot = spec.bots[BOTS[game]]()
    bot.reset(seed)
    key_map = spec.make_key_map()
    observations, actions, rewards = [observation], [], []
    for _ in range(round(spec.fps * spec.duration_s)):
        action = key_map(bot.held_keys(observation, info))
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    env.close()
    steps = len(actions)
    truncations = np.zeros(steps, dtype=bool)
    truncations[-1] = True
    return Episode(
        id=f"bench-{game}",
        game=game,
        source="bot",
        observations=np.stack(observations),
        actions=np.asarray(actions),
        rewards=np.asarray(rewards),
        terminations=np.zeros(steps, dtype=bool),
        truncations=truncations,
        seed=seed,
    )


def measure(game: str, repeats: int, out_dir: Path) -> dict[str, float | int | str]:
    episode = bot_episode(game)
    clip = default_format(game)
    start = choose_window(len(episode.actions), clip.window_steps(GAMES[game]), 0)
    render_s, encode_s, total_s, total_wall_s = [], [], [], []
    for repeat in range(repeats):
        began = time.process_time()
        frames = list(clip_frames(episode, clip, start))
        rendered = time.process_time()
        encode_mp4(frames, out_dir / f"{game}-{repeat}.mp4", clip.width, clip.height, clip.fps)
        encoded = time.process_time()
        render_s.append(rendered - began)
        encode_s.append(encoded - rendered)
        began, began_wall = time.process_time(), time.perf_counter()
        render_clip(
            episode,
            out_dir / f"{game}-total-{repeat}.mp4",
            clip_seconds=clip.clip_seconds,
            width=clip.width,
            height=clip.height,
            fps=clip.fps,
        )
        total_s.append(time.process_time() - began)
        total_wall_s.append(time.perf_counter() - began_wall)
    size = (out_dir / f"{game}-0.mp4").stat().st_size
    return {
        "game": game,
        "seconds": STUDY_CLIP_SECONDS[game],
        "frames": clip.frames,
        "size": f"{clip.width}x{clip.height}@{clip.fps}",
        "render": statistics.median(render_s),
        "encode": statistics.median(encode_s),
        "total": statistics.median(total_s),
        "wall": statistics.median(total_wall_s),
        "kib": size / 1024,
    }


def table(rows: list[dict[str, float | int | str]], repeats: int) -> str:
    lines = [
        "`python -m bench.perf.clips --repeats "
        f"{repeats} --write` ({platform.processor() or platform.machine()}, one core: one "
        "encoder thread, one Python thread; medians of the repeats). One study clip of a bot "
        "episode per game, the game's default clip size and rate. Times are CPU seconds of the "
        "process (what one core spends, whatever else the machine runs); the wall time of "
        "the whole clip is beside them (load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores when measured). Replay + render "
        "includes checking every replayed observation against the recording.",
        "",
        "| game | clip | frames | size | replay + render | encode | total | total, wall | file |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['game']} | {row['seconds']:.0f} s | {row['frames']} | {row['size']} | "
            f"{row['render']:.2f} s | {row['encode']:.2f} s | {row['total']:.2f} s | "
            f"{row['wall']:.2f} s | {row['kib']:.0f} KiB |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--games", nargs="+", default=["apple", "gopher", "racer"])
    parser.add_argument("--write", action="store_true", help="update docs/benchmarks.md")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as scratch:
        rows = [measure(game, args.repeats, Path(scratch)) for game in args.games]
    text = table(rows, args.repeats)
    publish(BENCHMARKS_MD, "Clips", text, write=args.write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
