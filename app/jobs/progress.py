"""A job's progress report: the one JSON shape stored on `jobs.progress`.

    {
      "fraction": 0.42,               # of the whole job, 0..1
      "phase": "α = 0.5",             # what it does now: "training", "teacher", "evaluation"
      "done": 420000, "total": 1000000,
      "unit": "env_steps",            # or "epochs", "episodes"
      "steps_per_second": 6800.0,     # env steps per second of the phase, or null
      "curve": [                      # learning-curve points of every phase so far, oldest first
        {"phase": "training", "env_steps": 20000, "mean_return": 3.1, ...},
        {"phase": "α = 0.5", "epoch": 3, "test_accuracy": 0.41, ...}
      ]
    }

A point carries `env_steps` (RL trainers) or `epoch` (the supervised learners), then the metrics
the trainer logged with it. The curve keeps at most `MAX_CURVE_POINTS` points: once full, every
second point is dropped and only every second new one is kept from then on, so the points stay
evenly spread over the run; the newest point is always the last.

`ProgressReporter.stage(phase, start, end)` is the callback a trainer's `progress=` takes
(`agents.training.Progress` in, a report out), with the trainer's own fraction mapped onto the
[start, end] part of the job; `update(...)` reports any other unit of work (episodes played).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from agents.training import Progress

MAX_CURVE_POINTS = 500
CURVE_KEYS = {"env_steps": "env_steps", "epochs": "epoch", "episodes": "episode"}

TrainerProgressCallback = Callable[["Progress"], None]


def _json_number(value: Any) -> Any:
    """A float as JSON can hold it (NaN and infinities become null)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "item"):  # a NumPy or torch scalar
        return _json_number(value.item())
    return value


class ProgressReporter:
    """Builds the progress report of one job and hands each new one to `report`."""

    def __init__(
        self, report: Callable[[dict[str, Any]], None], max_points: int = MAX_CURVE_POINTS
    ) -> None:
        self.report = report
        self.max_points = max(2, max_points)
        self._curve: list[dict[str, Any]] = []
        self._stride = 1
        self._seen = 0
        self._latest: dict[str, Any] | None = None

    @property
    def curve(self) -> list[dict[str, Any]]:
        """The kept points, the newest point last."""
        if self._latest is not None and (not self._curve or self._curve[-1] is not self._latest):
            return [*self._curve, self._latest]
        return list(self._curve)

    def _add_point(self, point: dict[str, Any]) -> None:
        self._latest = point
        if self._seen % self._stride == 0:
            self._curve.append(point)
            if len(self._curve) >= self.max_points:
                self._curve = self._curve[::2]
                self._stride *= 2
        self._seen += 1

    def update(
        self,
        *,
        phase: str,
        done: float,
        total: float,
        unit: str,
        fraction: float | None = None,
        steps_per_second: float | None = None,
        point: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Report `done` of `total` `unit`s in `phase` (fraction of the job: done / total unless
        given); `point` joins the curve, tagged with the phase."""
        if point is not None:
            entry: dict[str, Any] = {"phase": phase}
            key = CURVE_KEYS.get(unit, unit)
            if "env_steps" not in point and "epoch" not in point:
                entry[key] = _json_number(done)
            entry.update({name: _json_number(value) for name, value in point.items()})
            self._add_point(entry)
        if fraction is None:
            fraction = done / total if total > 0 else 1.0
        report = {
            "fraction": round(min(1.0, max(0.0, float(fraction))), 6),
            "phase": phase,
            "done": _json_number(done),
            "total": _json_number(total),
            "unit": unit,
            "steps_per_second": _json_number(steps_per_second),
            "curve": self.curve,
        }
        self.report(report)
        return report

    def stage(
        self, phase: str | None = None, start: float = 0.0, end: float = 1.0
    ) -> TrainerProgressCallback:
        """The callback for a trainer's `progress=`: its fraction becomes start..end of the job;
        the phase is `phase`, else the trainer's own (`Progress.phase`)."""

        def on_progress(progress: Progress) -> None:
            self.update(
                phase=phase if phase is not None else progress.phase,
                done=progress.done,
                total=progress.total,
                unit=progress.unit,
                fraction=start + (end - start) * progress.fraction,
                steps_per_second=progress.steps_per_second,
                point=progress.point,
            )

        return on_progress
