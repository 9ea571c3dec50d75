"""Helpers of the study tests: a study made through the API, its clips stood in for by rows.

`make_study(client, **overrides)` posts a study (Human + a bot + a policy by default) and
returns its JSON body. `add_clips(engine, slug, per_source)` gives every source recorded
episodes with known scores and `per_source` clip rows (each a small file under the artifacts
directory), as the render pipeline would, so a study can be opened without rendering.
`open_study(client, engine, slug)` does both and opens it.
"""

from __future__ import annotations

import io
import secrets
from typing import Any

from sqlalchemy import Engine, select

from app.artifacts import artifact_store
from app.db import make_session_factory
from app.models import Clip, Episode, EpisodeSource, EpisodeStatus, Policy, Study
from app.settings import Settings

FAKE_MP4 = b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00mp42isom" + b"\x00" * 2000


def add_policy(engine: Engine, game: str = "apple", name: str = "student") -> int:
    with make_session_factory(engine)() as session:
        policy = Policy(name=name, game=game, algorithm="bc", path=f"policies/{name}.pt")
        session.add(policy)
        session.commit()
        return policy.id


def study_body(policy_id: int, **overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "slug": "apple-pilot",
        "title": "Apple pilot",
        "game": "apple",
        "design": "single",
        "clip_seconds": 15,
        "clips_per_source": 2,
        "practice": False,
        "seed": 7,
        "target_participants": 50,
        "completion_code": "C0DE42",
        "consent_text": "You agree to take part.",
        "instructions": "Watch each clip, then say who played.",
        "sources": [
            {"label": "Human", "kind": "human", "demos": {"source": "human"}},
            {"label": "DQN", "kind": "policy", "policy": policy_id},
            {"label": "Scripted", "kind": "bot", "bot": "optimal"},
        ],
    }
    body.update(overrides)
    return body


def add_clips(
    engine: Engine, slug: str, settings: Settings, per_source: int | None = None
) -> list[int]:
    """Episodes (scores 10, 20, ... per source) and clip rows for every source of `slug`, each
    clip's bytes in the artifact store `settings` configure."""
    store = artifact_store(settings, engine)
    clip_ids = []
    with make_session_factory(engine)() as session:
        study = session.scalars(select(Study).where(Study.name == slug)).one()
        count = per_source or study.clips_per_source
        for index, source in enumerate(study.sources):
            episode_ids = []
            for number in range(count):
                episode = Episode(
                    game=study.game,
                    game_version="1",
                    seed=number,
                    source=source.source,
                    bot_name=source.bot_name,
                    policy_id=source.policy_id,
                    status=EpisodeStatus.COMPLETED,
                    score=float(10 * (index + 1) + number),
                    steps=450,
                    fps=15,
                )
                session.add(episode)
                session.flush()
                episode_ids.append(episode.id)
                token = secrets.token_urlsafe(16)
                store.put_stream(f"clips/{token}.mp4", io.BytesIO(FAKE_MP4))
                clip = Clip(
                    token=token,
                    study_id=study.id,
                    source_id=source.id,
                    episode_id=episode.id,
                    frames=225,
                    path=f"clips/{token}.mp4",
                )
                session.add(clip)
                session.flush()
                clip_ids.append(clip.id)
            source.episode_ids = episode_ids
        session.commit()
    return clip_ids


def human_episode(engine: Engine, game: str = "apple") -> str:
    with make_session_factory(engine)() as session:
        episode = Episode(
            game=game,
            game_version="1",
            source=EpisodeSource.HUMAN,
            status=EpisodeStatus.COMPLETED,
            score=5.0,
            steps=10,
        )
        session.add(episode)
        session.commit()
        return episode.id


def render_real_clips(
    settings: Any, engine: Engine, slug: str, *, width: int = 64, height: int = 64
) -> None:
    """Real clips for every source of `slug` (a draft of `study_body`'s three sources, or any
    study of Apple whose sources are human, bot or policy): `clips_per_source` bot episodes per
    source recorded by `record_demos`, relabelled as the source's (a person's, the policy's),
    then cut by the `render_clips` job at `width × height`."""
    from app.jobs.submit import run_job_in_process, submit_job
    from app.models import JobStatus
    from app.tasks import KINDS

    sessions = make_session_factory(engine)

    def run(kind: str, **params: Any) -> dict[str, Any]:
        with sessions() as session:
            job = submit_job(session, KINDS, kind, params)
            session.commit()
            job_id = job.id
        finished = run_job_in_process(settings, KINDS, job_id)
        assert finished.status == JobStatus.SUCCEEDED, finished.error
        return dict(finished.result or {})

    with sessions() as session:
        study = session.scalars(select(Study).where(Study.name == slug)).one()
        plan = [
            (source.id, source.source, source.bot_name or "humanlike", source.policy_id)
            for source in study.sources
        ]
        game, count = study.game, study.clips_per_source
    recorded: dict[int, list[str]] = {}
    for index, (source_id, _, bot, _) in enumerate(plan):
        result = run("record_demos", game=game, bot=bot, episodes=count, seed=100 + index)
        recorded[source_id] = list(result["episode_ids"])
    with sessions() as session:
        study = session.scalars(select(Study).where(Study.name == slug)).one()
        for source_id, kind, _, policy_id in plan:
            for episode_id in recorded[source_id]:
                episode = session.get_one(Episode, episode_id)
                if kind != EpisodeSource.BOT:
                    episode.source = kind
                    episode.bot_name = None
                    episode.policy_id = policy_id
                    episode.flags = {}
        for source in study.sources:
            source.episode_ids = recorded[source.id]
        session.commit()
    run("render_clips", study=slug, width=width, height=height)
