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

import numpy as np

from agents.csv_cells import safe_cell
from agents.demonstrations import Demonstrations
from agents.distill import DistillConfig, train
from agents.evaluate import ScoreSummary, evaluate_policy
from agents.pipelines.common import PipelineStopped, check_stop, phase_progress
from agents.policy import Policy, save_policy
from agents.training import ProgressCallback, StopCallback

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


def alpha_phase(alpha: float) -> str:
    """The progress phase of the student of `alpha`."""
    return f"α = {alpha:g}"


@dataclass(frozen=True)
class SweepRow:
    """One student of the sweep: its α, its score row and how its training went."""

    alpha: float
    summary: ScoreSummary
    test_accuracy: float
    """The best test accuracy over its epochs (the kept student's)."""
    train_seconds: float
    policy_file: str
    """Relative to the sweep's `out_dir`."""

    @property
    def average(self) -> float:
        return self.summary.average

    def csv_row(self) -> dict[str, Any]:
        """The row of the CSV, keyed by `SWEEP_COLUMNS`."""
        return {
            "alpha": self.alpha,
            **self.summary.as_row(),
            "test_accuracy": self.test_accuracy,
            "train_seconds": self.train_seconds,
            "policy_file": self.policy_file,
        }


@dataclass
class SweepResult:
    rows: list[SweepRow]
    """One per α, in increasing α; the first is BC (α = 0)."""
    csv_path: Path
    png_path: Path
    students: dict[float, Policy]
    distill_config: DistillConfig
    """The students' settings (α aside)."""

    @property
    def bc(self) -> SweepRow:
        return self.rows[0]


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
    progress: ProgressCallback | None = None,
    should_stop: StopCallback | None = None,
) -> SweepResult:
    """Train and score one student per α (see the module docstring).

    `references` maps a label to an average score drawn as a reference line (e.g.
    `{"demonstrator": 19.3, "DQN": 41.8}`; BC is added from the α = 0 student). `evaluation`
    holds extra keyword arguments of `agents.evaluate.evaluate_policy` (env_id, score, num_envs,
    seed, env_kwargs, ...). Each student's epochs are reported to `progress` in the phase
    "α = <α>"; `should_stop` is handed to each student's training, and a stopped sweep raises
    `PipelineStopped`."""
    if len(alphas) == 0:
        raise ValueError("the α grid is empty")
    base_config = distill_config or DistillConfig()
    out_dir = Path(out_dir)
    grid = sorted({0.0, *(float(alpha) for alpha in alphas)})
    rows: list[SweepRow] = []
    students: dict[float, Policy] = {}
    for alpha in grid:
        phase = alpha_phase(alpha)
        check_stop(should_stop, phase)
        config = dataclasses.replace(base_config, alpha=alpha)
        result = train(
            config,
            demos,
            teacher=teacher,
            progress=phase_progress(progress, phase),
            should_stop=should_stop,
        )
        if result.stopped:
            raise PipelineStopped(phase)
        student, history = result.policy, result.curve
        policy_file = save_policy(student, out_dir / "students" / f"{name}-alpha-{alpha:.2f}.pt")
        summary = evaluate_policy(student, teacher.game, num_episodes, **dict(evaluation or {}))
        rows.append(
            SweepRow(
                alpha=alpha,
                summary=summary,
                test_accuracy=max(row["test_accuracy"] for row in history),
                train_seconds=history[-1]["seconds"],
                policy_file=str(policy_file.relative_to(out_dir)),
            )
        )
        students[alpha] = student
    csv_path = write_sweep_csv(rows, out_dir / f"{name}.csv")
    lines = {**references, "BC": rows[0].average}
    png_path = plot_sweep(rows, lines, out_dir / f"{name}.png", title=f"{teacher.game}: score vs α")
    return SweepResult(
        rows=rows,
        csv_path=csv_path,
        png_path=png_path,
        students=students,
        distill_config=base_config,
    )


def write_sweep_csv(rows: Sequence[SweepRow], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=SWEEP_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({column: safe_cell(value) for column, value in row.csv_row().items()})
    return path


def plot_sweep(
    rows: Sequence[SweepRow],
    references: Mapping[str, float],
    path: str | Path,
    title: str,
) -> Path:
    """Average score (± std) against α with one dashed horizontal line per reference."""
    # Matplotlib's object API, imported here: no pyplot, so no backend to choose and no global
    # figure state (a worker thread may plot), and a process that never plots never loads it.
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    alphas = np.array([row.alpha for row in rows])
    averages = np.array([row.summary.average for row in rows])
    stds = np.array([row.summary.std for row in rows])
    figure = Figure(figsize=(6, 4), dpi=100)
    axes = figure.subplots()
    axes.plot(alphas, averages, marker="o", color="black", label="hybrid student")
    axes.fill_between(alphas, averages - stds, averages + stds, color="black", alpha=0.1)
    colors = colormaps["tab10"].colors  # type: ignore[attr-defined]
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
    return path


def smallest_alpha_beating(rows: Sequence[SweepRow], average: float) -> SweepRow | None:
    """The row of the smallest α whose average score is above `average`, or None."""
    beating = [row for row in rows if row.average > average]
    return min(beating, key=lambda row: row.alpha) if beating else None
