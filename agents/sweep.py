"""The α sweep of the paper's Fig. 4 and 6: one student per α, each evaluated, as a CSV and a PNG.

For every α of the grid (α = 0, behaviour cloning, is always included: it is the BC reference
line), a student is distilled from the same demonstrations and teacher (`agents.distill`), saved
as a policy file, and scored over `num_episodes` episodes (`agents.evaluate`). The results go to

- `<name>.csv`: one row per α with the columns of `SWEEP_COLUMNS` (the paper's Max, Min,
  Average, Std, plus the student's test accuracy and training seconds);
- `<name>.png`: average score (± std band) against α, with horizontal reference lines for the
  demonstrator, the DQN teacher and BC;
- `students/<name>-alpha-<α>.pt`: the students.

`smallest_alpha_beating` picks the representative hybrid as the paper did: the smallest α of the
grid whose average beats the demonstrator's.
"""

from __future__ import annotations

import csv
import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402

from agents.demonstrations import Demonstrations  # noqa: E402
from agents.distill import DistillConfig, train  # noqa: E402
from agents.evaluate import evaluate_policy  # noqa: E402
from agents.policy import Policy, save_policy  # noqa: E402

SWEEP_COLUMNS = (
    "alpha",
    "episodes",
    "max",
    "min",
    "average",
    "std",
    "test_accuracy",
    "train_seconds",
    "policy_file",
)


@dataclass
class SweepResult:
    rows: list[dict[str, Any]]
    csv_path: Path
    png_path: Path
    students: dict[float, Policy]


def run_sweep(
    demos: Demonstrations,
    teacher: Policy,
    alphas: Sequence[float],
    *,
    out_dir: str | Path,
    references: Mapping[str, float],
    distill_config: DistillConfig | None = None,
    num_episodes: int = 400,
    name: str = "alpha-sweep",
    evaluation: Mapping[str, Any] | None = None,
) -> SweepResult:
    """Train and score one student per α (see the module docstring).

    `references` maps a label to an average score drawn as a reference line (e.g.
    `{"demonstrator": 19.3, "DQN": 41.8}`; BC is added from the α = 0 student). `evaluation`
    holds extra keyword arguments of `agents.evaluate.evaluate_policy` (env_id, score, num_envs,
    seed, env_kwargs, ...)."""
    if len(alphas) == 0:
        raise ValueError("the α grid is empty")
    base_config = distill_config or DistillConfig()
    out_dir = Path(out_dir)
    grid = sorted({0.0, *(float(alpha) for alpha in alphas)})
    rows: list[dict[str, Any]] = []
    students: dict[float, Policy] = {}
    for alpha in grid:
        config = dataclasses.replace(base_config, alpha=alpha)
        result = train(config, demos, teacher=teacher)
        student, history = result.policy, result.curve
        policy_file = save_policy(student, out_dir / "students" / f"{name}-alpha-{alpha:.2f}.pt")
        summary = evaluate_policy(student, teacher.game, num_episodes, **dict(evaluation or {}))
        rows.append(
            {
                "alpha": alpha,
                **summary.as_row(),
                "test_accuracy": max(row["test_accuracy"] for row in history),
                "train_seconds": history[-1]["seconds"],
                "policy_file": str(policy_file.relative_to(out_dir)),
            }
        )
        students[alpha] = student
    csv_path = write_sweep_csv(rows, out_dir / f"{name}.csv")
    lines = {**references, "BC": rows[0]["average"]}
    png_path = plot_sweep(rows, lines, out_dir / f"{name}.png", title=f"{teacher.game}: score vs α")
    return SweepResult(rows=rows, csv_path=csv_path, png_path=png_path, students=students)


def write_sweep_csv(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=SWEEP_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return path


def plot_sweep(
    rows: Sequence[Mapping[str, Any]],
    references: Mapping[str, float],
    path: str | Path,
    title: str,
) -> Path:
    """Average score (± std) against α with one dashed horizontal line per reference."""
    alphas = np.array([row["alpha"] for row in rows])
    averages = np.array([row["average"] for row in rows])
    stds = np.array([row["std"] for row in rows])
    figure, axes = plt.subplots(figsize=(6, 4), dpi=100)
    axes.plot(alphas, averages, marker="o", color="black", label="hybrid student")
    axes.fill_between(alphas, averages - stds, averages + stds, color="black", alpha=0.1)
    colors = plt.cm.tab10.colors  # type: ignore[attr-defined]
    for (label, value), color in zip(references.items(), colors, strict=False):
        axes.axhline(value, linestyle="--", color=color, label=f"{label} ({value:.2f})")
    axes.set_xlabel("trade-off α (0 = behaviour cloning, 1 = teacher only)")
    axes.set_ylabel("average score")
    axes.set_title(title)
    axes.legend(fontsize="small")
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    plt.close(figure)
    return path


def smallest_alpha_beating(
    rows: Sequence[Mapping[str, Any]], average: float
) -> Mapping[str, Any] | None:
    """The row of the smallest α whose average score is above `average`, or None."""
    beating = [row for row in rows if row["average"] > average]
    return min(beating, key=lambda row: row["alpha"]) if beating else None
