"""Apple's data-size curves: a distilled student's gap to its demonstrator against the number
of demo frames, for demonstrator styles of different habits
(`games.apple.bots.DEMONSTRATOR_STYLES`).

`run` records each style's `max(sizes)` frames once (episode k seeded `DEMO_SEED + k`, so a
smaller size is a prefix of a larger one, `first_frames`), scores the demonstrator on fresh
episodes, and for every size and α trains a student on the first `frames` frames
(`agents.distill`, the discrete pipeline's students) and scores it on the pipeline's evaluation
seed. Each row is appended to the CSV as it finishes (`COLUMNS`), so a stopped grid goes on
where it stopped (`measured`). The curves measured are docs/results/apple-data-sizes.csv, from
which `agents.pipelines.data_sizes` reads the demo frames a student needs; the script is
`bench/paper/imitation_data_sizes.py`.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from agents import distill
from agents.demonstrations import Demonstrations, record_bot
from agents.distill import DistillConfig
from agents.evaluate import evaluate_policy, summarize_demonstrations
from agents.pipelines.discrete import DEMONSTRATOR_SEED, EVAL_SEED, teacher_temperature
from agents.policy import Policy
from games import GAMES
from games.apple.bots import DEMONSTRATOR_STYLES

DEMO_SEED = 50_000
"""Apart from the pipeline's demo, demonstrator and evaluation seeds."""
COLUMNS = (
    "style",
    "alpha",
    "frames",
    "episodes",
    "epochs",
    "average",
    "std",
    "demonstrator_average",
    "demonstrator_std",
    "gap",
    "test_accuracy",
    "train_seconds",
)


def epochs_for(frames: int, full_epochs_frames: int, epochs: int = 100) -> int:
    """`epochs` up to `full_epochs_frames` frames, then as many as make the same updates."""
    if frames <= full_epochs_frames:
        return epochs
    return max(1, math.ceil(epochs * full_epochs_frames / frames))


def first_frames(demos: Demonstrations, frames: int) -> Demonstrations:
    """The first whole episodes holding `frames` frames, the last one cut to fit."""
    kept = []
    left = frames
    for episode in demos:
        if left <= 0:
            break
        if len(episode) > left:
            episode = dataclasses.replace(
                episode,
                observations=episode.observations[: left + 1],
                actions=episode.actions[:left],
                rewards=episode.rewards[:left],
                terminations=episode.terminations[:left],
                truncations=episode.truncations[:left],
                infos=episode.infos[:left],
                extras={name: values[:left] for name, values in episode.extras.items()},
                score=None,
            )
        kept.append(episode)
        left -= len(episode)
    return Demonstrations(tuple(kept))


def record_style(style: str, frames: int) -> Demonstrations:
    """`frames` demo frames of the style, from seed `DEMO_SEED` on (the same prefix at any
    size)."""
    spec = dataclasses.replace(GAMES["apple"], bots={style: DEMONSTRATOR_STYLES[style]})
    return record_bot(spec, style, num_steps=frames, seed=DEMO_SEED)


def score_style(style: str, episodes: int) -> tuple[float, float]:
    """The style's average and std on `episodes` episodes of the pipeline's demonstrator
    seed."""
    spec = dataclasses.replace(GAMES["apple"], bots={style: DEMONSTRATOR_STYLES[style]})
    summary = summarize_demonstrations(
        record_bot(spec, style, num_episodes=episodes, seed=DEMONSTRATOR_SEED)
    )
    return summary.average, summary.std


def append_row(path: Path, row: dict[str, object]) -> None:
    """Add one row to the curves' CSV, its header first when the file is new."""
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def measured(path: Path) -> set[tuple[str, float, int]]:
    """The (style, α, frames) rows `path` already holds: a rerun after a stop skips them."""
    if not path.exists():
        return set()
    with path.open() as handle:
        return {
            (row["style"], float(row["alpha"]), int(row["frames"]))
            for row in csv.DictReader(handle)
        }


def run(
    styles: Sequence[str],
    alphas: Sequence[float],
    sizes: Sequence[int],
    *,
    teacher: Policy | None,
    episodes: int,
    demonstrator_episodes: int,
    full_epochs_frames: int,
    csv_path: Path,
    log: Callable[[str], None] | None = None,
) -> None:
    """Measure the rows of the grid (`styles` × `alphas` × `sizes`) that `csv_path` lacks,
    appending each as it finishes; `log` receives a line per demonstrator and per student.
    Epochs: 100 up to `full_epochs_frames` frames, then as many as make the same updates
    (`epochs_for`). An α above 0 learns from `teacher` (an Apple DQN policy)."""
    if teacher is None and any(alpha > 0 for alpha in alphas):
        raise ValueError("an α above 0 needs a teacher (an Apple DQN policy)")
    say = log or (lambda line: None)
    done = measured(csv_path)
    for style in styles:
        if all((style, alpha, frames) in done for alpha in alphas for frames in sizes):
            continue
        started = time.perf_counter()
        demos = record_style(style, max(sizes))
        demonstrator, demonstrator_std = score_style(style, demonstrator_episodes)
        say(f"{style}: demonstrator {demonstrator:.2f} ± {demonstrator_std:.2f}")
        for alpha in alphas:
            for frames in sorted(sizes):
                if (style, alpha, frames) in done:
                    continue
                subset = first_frames(demos, frames)
                temperature = 1.0
                if teacher is not None and alpha > 0:
                    temperature = teacher_temperature(teacher, subset.transitions().observations)
                config = DistillConfig(
                    alpha=alpha,
                    temperature=temperature,
                    epochs=epochs_for(frames, full_epochs_frames),
                    device="cpu",
                )
                result = distill.train(config, subset, teacher=teacher if alpha > 0 else None)
                summary = evaluate_policy(
                    result.policy, "apple", episodes, num_envs=min(100, episodes), seed=EVAL_SEED
                )
                gap = (summary.average - demonstrator) / demonstrator
                append_row(
                    csv_path,
                    {
                        "style": style,
                        "alpha": alpha,
                        "frames": subset.num_steps,
                        "episodes": len(subset),
                        "epochs": config.epochs,
                        "average": round(summary.average, 3),
                        "std": round(summary.std, 3),
                        "demonstrator_average": round(demonstrator, 3),
                        "demonstrator_std": round(demonstrator_std, 3),
                        "gap": round(gap, 4),
                        "test_accuracy": round(
                            max(row["test_accuracy"] for row in result.curve), 4
                        ),
                        "train_seconds": round(result.curve[-1]["seconds"], 1),
                    },
                )
                say(
                    f"{style} α={alpha:g} {subset.num_steps} frames, {config.epochs} epochs: "
                    f"{summary.average:.2f} ± {summary.std:.2f} ({gap:+.1%}), "
                    f"{time.perf_counter() - started:.0f} s so far"
                )
