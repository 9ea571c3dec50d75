"""Imitation across demonstrators and data sizes on Apple: BC's and a hybrid's gap to the
demonstrator against the number of demo frames, for demonstrator styles of different habits.

    nice -n 10 python -m bench.paper.imitation_data_sizes --styles humanlike,hesitant --alphas 0
    nice -n 10 python -m bench.paper.imitation_data_sizes --styles humanlike --alphas 0.2 \
        --teacher artifacts/reproductions/job-1/dqn.pt

The grid is `agents.pipelines.data_size_curves.run`: each style of
`games.apple.bots.DEMONSTRATOR_STYLES` (the `humanlike` bot with other reaction delay, dead
zone, axis habit, aim noise and hesitation) recorded once, a student trained on the first
`frames` frames for every size and α (the Apple table's students: MLP [256, 256], dropout 0.5,
Adam 1e-4, batch 64), scored on `--episodes` episodes (seed 20,000, the pipeline's).

Epochs: 100 (the paper's) up to `--full-epochs-frames` frames (default 32,000: every size of
the grid), then fewer, so that no student makes more updates than one of 100 epochs on that many
frames. A cap below the largest size saves CPU but measures the update budget, not the data:
with the cap at 8,000 frames, BC of the `humanlike` bot scored 11.7 at 16,000 frames and 12.7
at 32,000, against 17.1 and 17.7 with 100 epochs (docs/results.md).

Rows are appended to `--csv` (one per style, α and size) as they finish, so a stopped run keeps
what it measured and a rerun with the same `--csv` measures only the rows it lacks;
`--plot-only` redraws the figure from the whole CSV.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from agents.pipelines.data_size_curves import run  # noqa: E402
from agents.policy import load_policy  # noqa: E402
from bench.paths import RESULTS_DIR  # noqa: E402
from games.apple.bots import DEMONSTRATOR_STYLES  # noqa: E402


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--styles", default="humanlike,hesitant", help=f"of {sorted(DEMONSTRATOR_STYLES)}"
    )
    parser.add_argument("--alphas", default="0", help="comma-separated α; α > 0 needs --teacher")
    parser.add_argument("--sizes", default="2000,4000,8000,16000,32000")
    parser.add_argument("--teacher", type=Path, help="an Apple DQN policy file")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--demonstrator-episodes", type=int, default=100)
    parser.add_argument("--full-epochs-frames", type=int, default=32_000)
    parser.add_argument("--csv", type=Path, default=RESULTS_DIR / "apple-data-sizes.csv")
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
        unknown = sorted(set(styles) - set(DEMONSTRATOR_STYLES))
        if unknown:
            parser.error(f"unknown style(s) {unknown}; known: {sorted(DEMONSTRATOR_STYLES)}")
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
            log=lambda line: print(line, flush=True),
        )
    print(f"plot: {plot(args.csv, png_path)}")


if __name__ == "__main__":
    main()
