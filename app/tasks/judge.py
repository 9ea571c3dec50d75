"""The `judge` job kind: the machine judge (`agents.judge.judge_sources`) and the behaviour
distances (`agents.behaviour.behaviour_distances`) of some sources against human demos.

- The human demos: `demos.*` (source default `human`), frozen at submission as every kind's.
- The sources: `policies` (ids, each rolled out for `episodes` episodes with
  `agents.demonstrations.record_policy`, seeds `seed`, `seed + 1`, ...), `bots` (names, rolled
  out with `record_bot` on the same seeds) and `selections` (label → a demo selection of
  recorded episodes, each frozen at submission into explicit episode ids). At least two in all:
  each source is scored by judges trained against the others only.
- `study` (a study's slug) instead: the study's human sources' episodes are the human demos and
  each other judged source (attention checks left out) is a selection of exactly its episodes,
  under its label, all frozen at submission; `window_s` defaults to the study's clip length. The
  study's results page shows this job's rates beside the panel's (docs/study.md).

The result gives, per source, P(judged human) with its bootstrap interval, the pairwise rate,
the held-out humans' rate under the same judges and the held-out accuracy, the distances per
behaviour statistic and each statistic's distribution (`Distribution.summary`: quantiles and
histogram; the human demos' under `human`), computed here so that a results page only reads
them. The CSVs go to `artifacts/judge/job-{id}/`: `{game}-judge.csv` (a row per source) and
`{game}-behaviour.csv` (a row per source and statistic).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import Field, model_validator
from sqlalchemy.orm import Session

from agents.control_rate import judged_frame_skip, rate_env
from agents.csv_cells import safe_cell
from app.demos import DemoSelection, resolve_demos
from app.jobs.kinds import (
    FieldError,
    JobContext,
    JobKind,
    JobParams,
    JobParamsError,
    JobStopped,
    Seed,
)
from app.models import Study, StudyStatus
from app.study.judging import BEHAVIOUR_COLUMNS, behaviour_cells, study_sources
from app.study.studies import StudyError, get_study
from app.tasks.common import (
    GameName,
    check_bot,
    check_policy,
    job_demonstrations,
    jsonable,
    load_episodes,
    load_policy_of,
    refuse,
)
from app.tasks.evaluation import env_kwargs
from games import GAMES

if TYPE_CHECKING:
    from agents.demonstrations import Demonstrations

ALL_STATUSES = ["completed", "interrupted", "abandoned", "running"]
HUMAN = "human"
STUDY_OPEN = "study_open"
"""The code that starts the refusal of a study's judge before the study is closed."""


class JudgeParams(JobParams):
    game: GameName = "apple"
    demos: DemoSelection | None = None
    """The human demos (default: `{"source": "human"}`; set from the study with `study`)."""
    policies: list[int] = Field(default_factory=list)
    """Policy ids to roll out and judge (label `policy {id}`)."""
    bots: list[str] = Field(default_factory=list)
    """Scripted players to roll out and judge (label `bot {name}`)."""
    selections: dict[str, DemoSelection] = Field(default_factory=dict)
    """Recorded episodes to judge, by label."""
    study: str | None = Field(default=None, max_length=128)
    """A study's slug: judge exactly its sources' episodes (no other source may be given)."""
    episodes: int = Field(default=10, gt=0, le=10_000)
    """Episodes of every rolled-out source (policies, bots)."""
    window_s: float | None = Field(default=None, gt=0)
    """The judge's window (default: the study's clip length, else the game's, 15 s Apple and
    Gopher, 30 s racer)."""
    folds: int = Field(default=2, ge=2, le=100)
    bootstrap: int = Field(default=200, ge=1, le=100_000)
    seed: Seed = 0
    synthetic: bool = True
    """Also learn machine play from the synthetic machines made of the human demos (timing
    resampled, holds shuffled, reactions removed; `agents.judge.synthetic_machines`), and report
    how each is judged, so that a source that jitters is never judged human for want of a
    jittering machine in the pool. With it, one source may be judged alone."""

    @model_validator(mode="after")
    def _sources(self) -> JudgeParams:
        if len(set(self.policies)) != len(self.policies):
            raise FieldError("policies", "a policy is listed twice")
        if len(set(self.bots)) != len(self.bots):
            raise FieldError("bots", "a bot is listed twice")
        for label in self.selections:
            if not label.strip() or label == HUMAN:
                raise FieldError("selections", f"a source may not be called {label!r}")
        clash = set(self.selections) & set(self.labels()[: len(self.policies) + len(self.bots)])
        if clash:
            raise FieldError("selections", f"labels used twice: {sorted(clash)}")
        if self.study is None:
            if self.demos is None:
                self.demos = DemoSelection(source=["human"])
            needed = 1 if self.synthetic else 2
            if len(self.labels()) < needed:
                raise FieldError(
                    "policies",
                    "judge at least one source (policies, bots, selections)"
                    if self.synthetic
                    else "judge at least two sources (policies, bots, selections), or set "
                    "synthetic",
                )
        return self

    def labels(self) -> list[str]:
        return [
            *(policy_label(policy) for policy in self.policies),
            *(bot_label(bot) for bot in self.bots),
            *self.selections,
        ]


def policy_label(policy_id: int) -> str:
    return f"policy {policy_id}"


def bot_label(bot: str) -> str:
    return f"bot {bot}"


def frozen_selection(game: str, episode_ids: list[Any]) -> DemoSelection:
    """A selection of exactly these recorded episodes."""
    return DemoSelection(
        game=game,
        source=[],
        status=ALL_STATUSES,  # type: ignore[arg-type]
        episodes=[str(episode_id) for episode_id in episode_ids],
        exclude_practice=False,
    )


def _freeze(session: Session, game: str, label: str, selection: DemoSelection) -> DemoSelection:
    probe = JudgeParams.model_construct(game=game, demos=selection)
    try:
        ids = resolve_demos(session, probe)
    except JobParamsError as error:  # it names demos: name the selection instead
        message = "; ".join(text for _, text in error.problems) or str(error)
        raise refuse(f"selections.{label}", message) from None
    return frozen_selection(game, ids)


def closed_study(session: Session, slug: str, why: str) -> Study:
    """The study `slug` of a job's `study` parameter, refused (naming `study`, the message
    starting `study_open:` and ending `why`) unless it is closed."""
    try:
        study = get_study(session, slug)
    except StudyError as error:
        raise refuse("study", error.message) from None
    if study.status != StudyStatus.CLOSED:
        raise refuse("study", f"{STUDY_OPEN}: study {study.name!r} is {study.status.value}; {why}")
    return study


def check_judge(session: Session, params: JudgeParams) -> None:
    """References exist; `selections` and the study's episodes frozen into explicit ids."""
    if params.study is not None:
        given = [
            name for name in ("demos", "policies", "bots", "selections") if getattr(params, name)
        ]
        if given:
            raise refuse("study", f"a study's judge takes its sources from it, not {given}")

        # The result names each source's rates and episodes: while the panel is still blind,
        # that would show the experimenter everything per source (docs/study.md, "Double-blind
        # rules"), so a study's judge waits for the close.
        study = closed_study(
            session, params.study, "its judge runs once it is closed (its per-source results "
            "would unblind the experimenters)",
        )  # fmt: skip
        if "game" in params.model_fields_set and params.game != study.game:
            raise refuse("game", f"study {study.name!r} is of {study.game!r}")
        params.game = study.game
        human, machines = study_sources(study)
        empty = [name for name, ids in machines.items() if not ids]
        if not human or empty:
            missing = (["the human sources"] if not human else []) + empty
            raise refuse("study", f"no recorded episodes for {', '.join(missing)}")
        if len(machines) < 2:
            raise refuse("study", "the judge needs at least two machine sources")
        params.demos = frozen_selection(study.game, human)
        params.selections = {
            name: frozen_selection(study.game, ids) for name, ids in machines.items()
        }
        if params.window_s is None:
            params.window_s = float(study.clip_seconds)
        return
    for bot in params.bots:
        check_bot(params.game, bot, "bots")
    for policy in params.policies:
        check_policy(session, policy, params.game, "policies")
    params.selections = {
        label: _freeze(session, params.game, label, selection)
        for label, selection in params.selections.items()
    }


def _row(
    label: str,
    kind: str,
    judgement: Any,
    distances: dict[str, Any],
    behaviour: dict[str, dict[str, Any]],
) -> dict[str, Any]:
    return {
        "source": label,
        "kind": kind,
        "episodes": judgement.episodes,
        "windows": judgement.windows,
        "rate": judgement.rate,
        "interval": list(judgement.interval),
        "pairwise": judgement.pairwise,
        "mean_probability": judgement.mean_probability,
        "human_rate": judgement.human_rate,
        "human_interval": list(judgement.human_interval),
        "accuracy": judgement.accuracy,
        "accuracy_interval": list(judgement.accuracy_interval),
        "trained_against": list(judgement.trained_against),
        "distances": {
            name: {
                "wasserstein": d.wasserstein,
                "wasserstein_interval": list(d.wasserstein_interval),
                "jensen_shannon": d.jensen_shannon,
                "jensen_shannon_interval": list(d.jensen_shannon_interval),
                "source_mean": d.source_mean,
                "human_mean": d.human_mean,
            }
            for name, d in distances.items()
        },
        "behaviour": behaviour,
    }


CSV_COLUMNS = (
    "source", "kind", "episodes", "windows", "rate", "rate_low", "rate_high", "pairwise",
    "mean_probability", "human_rate", "human_low", "human_high",
)  # fmt: skip
"""The judge CSV's first columns; `w_<statistic>` and `js_<statistic>` follow for every
behaviour statistic of the game."""


def write_judge_csv(rows: list[dict[str, Any]], statistics: list[str], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = [*CSV_COLUMNS, *(f"w_{s}" for s in statistics), *(f"js_{s}" for s in statistics)]
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            cells: dict[str, Any] = {
                **{name: row[name] for name in CSV_COLUMNS if name in row},
                "rate_low": row["interval"][0],
                "rate_high": row["interval"][1],
                "human_low": row["human_interval"][0],
                "human_high": row["human_interval"][1],
            }
            for name in statistics:
                distance = row["distances"].get(name, {})
                cells[f"w_{name}"] = distance.get("wasserstein")
                cells[f"js_{name}"] = distance.get("jensen_shannon")
            writer.writerow([_cell(cells.get(column)) for column in columns])
    return path


def write_behaviour_csv(result: dict[str, Any], path: Path) -> Path:
    """One row per source (the human demos first, as `human`) and statistic: `source, kind`,
    then `BEHAVIOUR_COLUMNS`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = ["source", "kind", *BEHAVIOUR_COLUMNS]
    human = result["human"]["behaviour"]
    rows = [
        {"source": HUMAN, "kind": HUMAN, **behaviour_cells(name, human[name], None)}
        for name in result["statistics"]
    ]
    for row in result["sources"]:
        rows += [
            {
                "source": row["source"],
                "kind": row["kind"],
                **behaviour_cells(name, row["behaviour"][name], row["distances"].get(name)),
            }
            for name in result["statistics"]
        ]
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for cells in rows:
            writer.writerow([_cell(cells.get(column)) for column in columns])
    return path


def _cell(value: Any) -> Any:
    """A value as its CSV cell: empty for a missing or non-finite figure, text made safe to
    open in a spreadsheet (`agents.csv_cells.safe_cell`: a label may start with `=`)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return safe_cell(value)


def run_judge(context: JobContext, params: JudgeParams) -> dict[str, Any]:
    from agents.behaviour import behaviour, behaviour_distances, statistics_of
    from agents.demonstrations import Demonstrations, record_bot, record_policy
    from agents.judge import WINDOW_S, at_agent_rate, judge_sources

    game = params.game
    human = job_demonstrations(context, game)
    policies = {policy: load_policy_of(context, policy) for policy in params.policies}
    frame_skip = judged_frame_skip(game, policies.values())
    _, bot_env_kwargs = rate_env(GAMES[game].env_id, frame_skip, env_kwargs(game))
    plan: list[tuple[str, str, Any]] = [
        *((policy_label(p), "policy", p) for p in params.policies),
        *((bot_label(b), "bot", b) for b in params.bots),
        *((label, "demos", selection) for label, selection in params.selections.items()),
    ]
    sources: dict[str, Demonstrations] = {}
    total = len(plan) + 1
    for done, (label, kind, subject) in enumerate(plan):
        if context.should_stop():
            raise JobStopped
        context.progress.update(phase="rollouts", done=done, total=total, unit="sources")
        if kind == "policy":
            sources[label] = record_policy(
                policies[subject],
                GAMES[game].env_id,
                params.episodes,
                seed=params.seed,
                env_kwargs=env_kwargs(game) or None,
                policy_id=subject,
            )
        elif kind == "bot":
            rollout = record_bot(
                GAMES[game],
                subject,
                num_episodes=params.episodes,
                seed=params.seed,
                env_kwargs=bot_env_kwargs,
            )
            # On the game's env at the judge's rate, as its policies play.
            sources[label] = (
                Demonstrations(
                    tuple(
                        dataclasses.replace(
                            episode, metadata={**episode.metadata, "frame_skip": frame_skip}
                        )
                        for episode in rollout
                    )
                )
                if game == "gopher"
                else rollout
            )
        else:
            sources[label] = load_episodes(context, game, list(subject.episodes))
    # Gopher's people and play-session recordings (60 steps/s) at the rate its policies act.
    human = at_agent_rate(human, frame_skip)
    sources = {label: at_agent_rate(demos, frame_skip) for label, demos in sources.items()}
    context.progress.update(phase="judge", done=len(plan), total=total, unit="sources")
    window_s = WINDOW_S[game] if params.window_s is None else params.window_s
    report = judge_sources(
        human,
        sources,
        window_s=window_s,
        folds=params.folds,
        bootstrap=params.bootstrap,
        seed=params.seed,
        synthetic=params.synthetic,
    )
    rows = []
    for label, kind, subject in plan:
        distances = behaviour_distances(
            sources[label], human, bootstrap=params.bootstrap, seed=params.seed
        )
        summaries = {name: d.summary() for name, d in behaviour(sources[label]).items()}
        row = _row(label, kind, report.judgements[label], distances, summaries)
        if kind in ("policy", "bot"):
            row[kind] = subject
        rows.append(row)
    if context.should_stop():
        raise JobStopped
    human_rates = [row["human_rate"] for row in rows]
    statistics = [statistic.name for statistic in statistics_of(game)]
    prefix = f"judge/job-{context.job_id}"
    store = context.artifacts
    csv_name = f"{prefix}/{game}-judge.csv"
    behaviour_name = f"{prefix}/{game}-behaviour.csv"
    result = jsonable(
        {
            "game": game,
            "study": params.study,
            "window_s": report.window_s,
            "frame_skip": frame_skip,
            "folds": params.folds,
            "bootstrap": params.bootstrap,
            "seed": params.seed,
            "episodes": params.episodes,
            "human": {
                "episodes": len(human),
                "rate": sum(human_rates) / len(human_rates),
                "rates": {row["source"]: row["human_rate"] for row in rows},
                "behaviour": {name: d.summary() for name, d in behaviour(human).items()},
            },
            "sources": rows,
            "synthetic": [
                {
                    key: value
                    for key, value in dataclasses.asdict(judgement).items()
                    if key != "trained_against"
                }
                for name, judgement in report.judgements.items()
                if name not in sources
            ],
            "statistics": statistics,
            "csv": csv_name,
        }
    )
    with store.staging(prefix) as folder:
        write_judge_csv(rows, statistics, folder / f"{game}-judge.csv")
        write_behaviour_csv(result, folder / f"{game}-behaviour.csv")
    result["csv_file"] = str(store.local_path(csv_name).resolve())
    result["behaviour_csv"] = behaviour_name
    result["behaviour_csv_file"] = str(store.local_path(behaviour_name).resolve())
    context.progress.update(phase="judge", done=total, total=total, unit="sources")
    context.log(f"judge written to {csv_name}")
    return result


JUDGE = JobKind(
    "judge",
    JudgeParams,
    run_judge,
    uses_torch=True,
    check=check_judge,
    description="the machine judge's P(judged human) and the behaviour distances of some "
    "sources (policies, bots, recorded episodes, a study's sources) against human demos",
)
