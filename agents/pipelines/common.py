"""What both pipelines share: phases of progress, stopping between stages, the paper's checks."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import platform
from dataclasses import dataclass
from pathlib import Path

import scipy.stats

from agents.evaluate import ScoreSummary
from agents.training import Progress, ProgressCallback, StopCallback, stop_requested


class PipelineStopped(Exception):
    """`should_stop` answered True: the pipeline ended during (or before) `phase`."""

    def __init__(self, phase: str) -> None:
        super().__init__(f"stopped in phase {phase!r}")
        self.phase = phase


def phase_progress(progress: ProgressCallback | None, phase: str) -> ProgressCallback | None:
    """`progress`, with every report's phase replaced by `phase` (the pipeline's stage)."""
    if progress is None:
        return None
    report = progress

    def renamed(update: Progress) -> None:
        report(dataclasses.replace(update, phase=phase))

    return renamed


def check_stop(should_stop: StopCallback | None, phase: str) -> None:
    """Raise `PipelineStopped` before `phase` when a stop was asked for."""
    if stop_requested(should_stop):
        raise PipelineStopped(phase)


def report_evaluation(
    progress: ProgressCallback | None, done: int, total: int, phase: str = "evaluation"
) -> None:
    """One evaluated agent of `total`, as a `Progress` in unit "agents"."""
    if progress is not None:
        progress(Progress(done=done, total=total, phase=phase, unit="agents"))


@dataclass(frozen=True)
class AgentScore:
    """One row of the paper's table: an agent and its score over the scored episodes."""

    agent: str
    """Its role: "demonstrator", "teacher", "bc", "hybrid" (discrete), "teacher_demos", "gail"
    (racer)."""
    summary: ScoreSummary
    alpha: float | None = None
    """A student's α, None for the demonstrator and the teacher."""


@dataclass(frozen=True)
class WelchTest:
    """Welch's t-test of two score rows: the difference of their averages (first − second), t and
    its two-sided p-value."""

    difference: float
    t: float
    p_value: float

    @property
    def significant(self) -> bool:
        """At the 0.05 level."""
        return self.p_value < 0.05


def welch_test(first: ScoreSummary, second: ScoreSummary) -> WelchTest:
    """Welch's t-test from the summaries (their population standard deviations turned into
    sample ones)."""

    def sample_std(summary: ScoreSummary) -> float:
        return float(summary.std * (summary.episodes / max(summary.episodes - 1, 1)) ** 0.5)

    result = scipy.stats.ttest_ind_from_stats(
        first.average, sample_std(first), first.episodes,
        second.average, sample_std(second), second.episodes,
        equal_var=False,
    )  # fmt: skip
    return WelchTest(first.average - second.average, float(result.statistic), float(result.pvalue))


@dataclass(frozen=True)
class ShapeCheck:
    """One claim of the paper's ordering, whether this run bears it out, and the Welch test of
    the two rows it compares."""

    name: str
    """A stable key, e.g. "teacher_above_hybrid"."""
    claim: str
    """The claim in words, e.g. "DQN average > hybrid average"."""
    holds: bool
    welch: WelchTest | None = None
    """None when one of the two rows is missing (e.g. no α beat the demonstrator)."""


@dataclass(frozen=True)
class SeedInterval:
    """The mean of one agent's per-seed averages and its confidence interval across seeds."""

    seeds: int
    mean: float
    sd: float
    """Sample standard deviation of the per-seed averages."""
    low: float
    high: float
    """The Student-t interval of the mean at `confidence`: seeds are the repeats, so the
    interval says how far another five seeds' mean may land, not how episodes vary."""
    confidence: float = 0.95


def seed_interval(averages: list[float], confidence: float = 0.95) -> SeedInterval:
    """The mean over seeds of `averages` (one per seed) with its t interval; one seed has no
    interval, which is an error rather than a zero width. Two agents' means over seeds are
    compared by `welch_test` of their `summarize_scores(averages)` (the seeds as its episodes)."""
    if len(averages) < 2:
        raise ValueError(f"an interval across seeds needs at least 2 seeds, got {len(averages)}")
    summary = scipy.stats.describe(averages)
    sd = float(summary.variance) ** 0.5
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2, len(averages) - 1)) * sd
    half /= len(averages) ** 0.5
    mean = float(summary.mean)
    return SeedInterval(len(averages), mean, sd, mean - half, mean + half, confidence)


RESULT_PACKAGES = ("torch", "numpy", "gymnasium", "ale-py", "pygame", "scipy")
"""The installed distributions a reproduction's scores depend on."""


def software_versions() -> dict[str, str]:
    """What a result was computed with: Python, the machine and CPU model, and the version of
    each of `RESULT_PACKAGES` ("absent" where one is not installed). At one install the
    pipelines are bitwise repeatable; across installs the students' scores moved by about the
    spread between seeds (docs/results.md), so a result names its install."""
    versions = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu": cpu_model(),
    }
    for package in RESULT_PACKAGES:
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = "absent"
    return versions


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name from Linux's `/proc/cpuinfo` (the standard library's
    `platform.processor()` is empty on Linux), else `platform.processor()` or "unknown"."""
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
