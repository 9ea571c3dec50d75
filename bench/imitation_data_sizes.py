"""Imitation across demonstrators and data sizes on Apple: BC's and a hybrid's gap to the
demonstrator against the number of demo frames, for demonstrator styles of different habits.

    nice -n 10 python -m bench.imitation_data_sizes --styles humanlike,hesitant --alphas 0
    nice -n 10 python -m bench.imitation_data_sizes --styles humanlike --alphas 0.2 \
        --teacher artifacts/reproductions/job-1/dqn.pt

Each style is the `humanlike` bot (`games.apple.HumanlikeBot`) with other settings of its own
parameters (`STYLES`: reaction delay, dead zone, how often it closes one axis first, aim noise,
hesitation). For every style it records `max(frames)` demo frames once (episode k seeded
`DEMO_SEED + k`, so a smaller size is a prefix of a larger one), scores the demonstrator on
`--demonstrator-episodes` fresh episodes, and for every size and α trains a student on the
first `frames` frames (`agents.distill`, the Apple table's students: MLP [256, 256], dropout
0.5, Adam 1e-4, batch 64) and scores it on `--episodes` episodes (seed 20,000, the pipeline's).

Epochs: 100 (the paper's) up to `--full-epochs-frames` frames (default 32,000: every size of
the grid), then fewer, so that no student makes more updates than one of 100 epochs on that many
frames (`epochs_for`). A cap below the largest size saves CPU but measures the update budget,
not the data: with the cap at 8,000 frames, BC of the `humanlike` bot scored 11.7 at 16,000
frames and 12.7 at 32,000, against 17.1 and 17.7 with 100 epochs (docs/results.md).

Rows are appended to `--csv` (one per style, α and size, `COLUMNS`) as they finish, so a stopped
run keeps what it measured and a rerun with the same `--csv` measures only the rows it lacks;
`--plot-only` redraws the figure from the whole CSV.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from agents import distill  # noqa: E402
from agents.demonstrations import Demonstrations, record_bot  # noqa: E402
from agents.distill import DistillConfig  # noqa: E402
from agents.evaluate import evaluate_policy, summarize_demonstrations  # noqa: E402
from agents.pipelines.discrete import (  # noqa: E402
    DEMONSTRATOR_SEED,
    EVAL_SEED,
    teacher_temperature,
)
from agents.policy import Policy, load_policy  # noqa: E402
from games import GAMES  # noqa: E402
from games.apple import HumanlikeBot  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FIGURES = ROOT / "docs" / "results"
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


class HesitantBot(HumanlikeBot):
    """Slow to react (400-600 ms), closes one axis first on nine apples of ten, a wide dead
    zone, hesitates twice as often."""

    REACTION_STEPS = (12, 18)
    ONE_AXIS_FIRST_PROBABILITY = 0.9
    DEAD_ZONE_PX = 6.0
    HESITATION_PROBABILITY = 0.04


class JitteryBot(HumanlikeBot):
    """Quick (100-200 ms) but imprecise: twice the aim noise, no axis habit, never hesitates."""

    REACTION_STEPS = (3, 6)
    AIM_NOISE_PX = 16.0
    ONE_AXIS_FIRST_PROBABILITY = 0.0
    HESITATION_PROBABILITY = 0.0


STYLES: dict[str, type[HumanlikeBot]] = {
    "humanlike": HumanlikeBot,
    "hesitant": HesitantBot,
    "jittery": JitteryBot,
}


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
    spec = dataclasses.replace(GAMES["apple"], bots={style: STYLES[style]})
    return record_bot(spec, style, num_steps=frames, seed=DEMO_SEED)


def score_style(style: str, episodes: int) -> tuple[float, float]:
    spec = dataclasses.replace(GAMES["apple"], bots={style: STYLES[style]})
    summary = summarize_demonstrations(
        record_bot(spec, style, num_episodes=episodes, seed=DEMONSTRATOR_SEED)
    )
    return summary.average, summary.std


def append_row(path: Path, row: dict[str, object]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def plot(csv_path: Path, png_path: Path) -> Path:
    with csv_path.open() as handle:
        rows = list(csv.DictReader(handle))
    figure, axes = plt.subplots(figsize=(7, 4.5))
    curves = sorted({(row["style"], float(row["alpha"])) for row in rows})
    styles = sorted({style for style, _ in curves})
    colours = {style: f"C{index}" for index, style in enumerate(styles)}
    for style, alpha in curves:
        points = sorted(
            (int(row["frames"]), 100 * float(row["gap"]))
            for row in rows
            if row["style"] == style and float(row["alpha"]) == alpha
        )
        label = f"{style}, {'BC' if alpha == 0 else f'hybrid α = {alpha:g}'}"
        axes.plot(
            [frames for frames, _ in points],
            [gap for _, gap in points],
            marker="o",
            color=colours[style],
            linestyle="-" if alpha == 0 else "--",
            label=label,
        )
    axes.axhspan(-15, 15, color="grey", alpha=0.15, label="within 15 % of the demonstrator")
    axes.axhline(0, color="black", linewidth=0.8)
    axes.set_xscale("log", base=2)
    axes.set_xlabel("demo frames (100 epochs each)")
    axes.set_ylabel("student − demonstrator (% of the demonstrator)")
    axes.set_title("Apple: imitation against demo frames")
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(png_path, dpi=100)
    plt.close(figure)
    return png_path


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
) -> None:
    done = measured(csv_path)
    for style in styles:
        if all((style, alpha, frames) in done for alpha in alphas for frames in sizes):
            continue
        started = time.perf_counter()
        demos = record_style(style, max(sizes))
        demonstrator, demonstrator_std = score_style(style, demonstrator_episodes)
        print(f"{style}: demonstrator {demonstrator:.2f} ± {demonstrator_std:.2f}", flush=True)
        for alpha in alphas:
            for frames in sorted(sizes):
                if (style, alpha, frames) in done:
                    continue
                subset = first_frames(demos, frames)
                temperature = 1.0
                if alpha > 0:
                    assert teacher is not None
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
                print(
                    f"{style} α={alpha:g} {subset.num_steps} frames, {config.epochs} epochs: "
                    f"{summary.average:.2f} ± {summary.std:.2f} ({gap:+.1%}), "
                    f"{time.perf_counter() - started:.0f} s so far",
                    flush=True,
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--styles", default="humanlike,hesitant", help=f"of {sorted(STYLES)}")
    parser.add_argument("--alphas", default="0", help="comma-separated α; α > 0 needs --teacher")
    parser.add_argument("--sizes", default="2000,4000,8000,16000,32000")
    parser.add_argument("--teacher", type=Path, help="an Apple DQN policy file")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--demonstrator-episodes", type=int, default=100)
    parser.add_argument("--full-epochs-frames", type=int, default=32_000)
    parser.add_argument("--csv", type=Path, default=FIGURES / "apple-data-sizes.csv")
    parser.add_argument("--plot-only", action="store_true", help="only redraw the figure")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: run one process per style to use more cores; several "
        "multi-threaded processes on a shared machine spin against each other)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    png_path = args.csv.with_suffix(".png")
    if not args.plot_only:
        styles = [style for style in args.styles.split(",") if style]
        unknown = sorted(set(styles) - set(STYLES))
        if unknown:
            parser.error(f"unknown style(s) {unknown}; known: {sorted(STYLES)}")
        alphas = [float(alpha) for alpha in args.alphas.split(",")]
        if any(alpha > 0 for alpha in alphas) and args.teacher is None:
            parser.error("an α above 0 needs --teacher (an Apple DQN policy file)")
        teacher = load_policy(args.teacher, game="apple") if args.teacher else None
        run(
            styles,
            alphas,
            [int(size) for size in args.sizes.split(",")],
            teacher=teacher,
            episodes=args.episodes,
            demonstrator_episodes=args.demonstrator_episodes,
            full_epochs_frames=args.full_epochs_frames,
            csv_path=args.csv,
        )
    print(f"plot: {plot(args.csv, png_path)}")


if __name__ == "__main__":
    main()
