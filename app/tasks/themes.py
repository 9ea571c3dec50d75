"""The `comment_themes` job kind: a closed study's comments grouped into themes tied to the
behaviour statistics of the clips they speak of (`app.study.themes`, docs/study.md "Comment
themes").

`{"study": SLUG}`, refused until the study is closed (its result names each source's comments,
as the results do). The job reads the panel's comments, embeds them with the model of the
optional `themes` extra (`agents.themes.load_embedder`; without the extra it fails saying so),
groups them (`agents.themes.theme_comments`), measures the game's behaviour statistics
(`agents.behaviour.episode_statistics`) on the window of each judged clip (the states its frames
show), and stores `app.study.themes.themes_result` as its result, which the results page and
themes.csv read. A clip whose episode has no recorded steps left has no values.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pydantic import Field

from agents.themes import load_embedder, theme_comments
from app.demos import DemoError
from app.jobs.kinds import JobContext, JobKind, JobParams, Seed
from app.study.studies import get_study
from app.study.themes import KIND, study_clips, study_comments, themes_result
from app.tasks.common import jsonable, load_episodes
from app.tasks.judge import closed_study
from games import GAMES

if TYPE_CHECKING:
    from sqlalchemy.orm import Session


class CommentThemesParams(JobParams):
    study: str = Field(min_length=1, max_length=128)
    """The closed study's slug."""
    seed: Seed = 0
    """Of the k-means of the comments that fit no behaviour."""


def check_comment_themes(session: Session, params: CommentThemesParams) -> None:
    closed_study(
        session, params.study, "its comment themes are made once it is closed (they are per source)"
    )


def run_comment_themes(context: JobContext, params: CommentThemesParams) -> dict[str, Any]:
    from agents.behaviour import episode_statistics, statistics_of

    context.progress.update(phase="comments", done=0, total=3, unit="stages")
    with context.session_factory() as session:
        study = get_study(session, params.study)
        comments = study_comments(session, study)
        labels = {source.id: source.name for source in study.sources}
        clips = [
            (clip.token, labels[clip.source_id], clip.episode_id, clip.start_step)
            for clip in study_clips(session, study)
        ]
        game = study.game
        window = max(2, round(study.clip_seconds * GAMES[game].fps))
    embed = load_embedder()
    context.progress.update(phase="themes", done=1, total=3, unit="stages")
    themes = theme_comments([comment.text for comment in comments], game, embed, seed=params.seed)
    context.progress.update(phase="behaviour", done=2, total=3, unit="stages")
    episode_ids = sorted({str(episode) for _, _, episode, _ in clips if episode is not None})
    try:
        episodes = {episode.id: episode for episode in load_episodes(context, game, episode_ids)}
    except DemoError as error:  # no clip's episode has steps left
        context.log(f"no behaviour statistics: {error}")
        episodes = {}
    values: dict[str, dict[str, list[float]]] = {}
    for token, _, episode_id, start in clips:
        episode = episodes.get(str(episode_id))
        if episode is None or start >= len(episode):
            continue
        stop = min(len(episode), start + window - 1)
        measured = episode_statistics(episode, start=start, stop=stop)
        values[token] = {name: [float(v) for v in series] for name, series in measured.items()}
    units = {statistic.name: statistic.unit for statistic in statistics_of(game)}
    with context.session_factory() as session:
        study = get_study(session, params.study)
        result = themes_result(
            study, comments, themes, {token: label for token, label, _, _ in clips}, values, units
        )
    context.progress.update(phase="behaviour", done=3, total=3, unit="stages")
    context.log(f"{len(comments)} comments in {len(themes)} themes")
    return dict(jsonable(result))


COMMENT_THEMES = JobKind(
    KIND,
    CommentThemesParams,
    run_comment_themes,
    uses_torch=True,
    check=check_comment_themes,
    description="a closed study's comments grouped into themes (sentence embeddings anchored on "
    "the behaviour statistics), each tied to the behaviour of its clips",
)
