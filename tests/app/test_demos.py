"""Demo selection and the Minari and .npz exports, on SQLite and PostgreSQL.

Episodes are recorded through the real path (a `PlaySession` and the `Recorder`), so the
exports read what the service writes.
"""

from __future__ import annotations

import asyncio
import io
import os
import zipfile
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import minari
import numpy as np
import pytest
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from agents.demonstrations import record_bot
from app.db import make_session_factory
from app.demos import (
    DemoError,
    export_minari,
    export_npz,
    load_demonstrations,
    load_demos,
    select_episodes,
)
from app.models import AuditLog, Participant
from app.play.actors import Actor, BotActor, HumanActor
from app.play.recorder import Recorder, interrupt_orphaned_episodes
from app.play.session import FastClock, PlaySession
from games import GAMES
from tests.conftest import Account

APPLE = GAMES["apple"]
STEPS = round(APPLE.fps * APPLE.duration_s)


def record(
    factory: sessionmaker[Session], actors_and_seeds: list[tuple[Actor, int, int | None]]
) -> list[str]:
    recorder = Recorder(factory, server_instance="test", flush_interval_s=0.05)
    recorder.start()

    async def play() -> list[str]:
        ids = []
        for actor, seed, participant_id in actors_and_seeds:
            session = PlaySession(
                APPLE, actor, recorder, seed=seed, participant_id=participant_id, clock=FastClock()
            )
            session.start()
            await session.done.wait()
            ids.append(session.episode_id)
        return ids

    try:
        return asyncio.run(play())
    finally:
        recorder.stop()


def human(keys: list[str]) -> HumanActor:
    actor = HumanActor(APPLE)
    actor.set_input(1, keys, None, seen=0)
    return actor


@pytest.fixture
def recorded(migrated_engine: Engine) -> tuple[sessionmaker[Session], dict[str, str], int]:
    factory = make_session_factory(migrated_engine)
    with factory() as session:
        participant = Participant(token_hash="x" * 64, consent_at=datetime.now(UTC))
        session.add(participant)
        session.commit()
        participant_id = participant.id
    human_id, bot_id = record(
        factory,
        [(human(["ArrowRight"]), 21, participant_id), (BotActor(APPLE, "humanlike", 22), 22, None)],
    )
    return factory, {"human": human_id, "bot": bot_id}, participant_id


def test_selection_filters_by_source_status_participant_and_dates(
    recorded: tuple[sessionmaker[Session], dict[str, str], int],
) -> None:
    factory, ids, participant_id = recorded
    with factory() as session:
        assert [e.id for e in select_episodes(session, "apple", sources=["human"])] == [
            ids["human"]
        ]
        assert [e.id for e in select_episodes(session, "apple", sources=["bot"])] == [ids["bot"]]
        assert len(select_episodes(session, "apple")) == 2
        by_participant = select_episodes(session, "apple", participant_ids=[participant_id])
        assert [e.id for e in by_participant] == [ids["human"]]
        assert select_episodes(session, "apple", statuses=["abandoned"]) == []
        tomorrow = datetime.now(UTC) + timedelta(days=1)
        assert select_episodes(session, "apple", started_after=tomorrow) == []
        assert len(select_episodes(session, "apple", started_before=tomorrow)) == 2
        assert select_episodes(session, "gopher") == []
        with pytest.raises(DemoError, match="unknown game"):
            select_episodes(session, "chess")
        with pytest.raises(DemoError, match="EpisodeSource"):
            select_episodes(session, "apple", sources=["robot"])


def test_npz_export_has_n_plus_one_observations_and_separate_flags(
    recorded: tuple[sessionmaker[Session], dict[str, str], int], tmp_path: Path
) -> None:
    factory, ids, _ = recorded
    with factory() as session:
        demos = load_demos(session, select_episodes(session, "apple"))
    path = export_npz(demos, tmp_path / "demos")
    assert path.name == "demos.npz"
    data = np.load(path)
    assert list(data["episode_lengths"]) == [STEPS, STEPS]
    assert data["observations"].shape == (2 * (STEPS + 1), 8)
    assert data["actions"].shape == (2 * STEPS,) and data["actions"].dtype == np.int64
    assert list(data["seeds"]) == [21, 22]
    assert list(data["sources"]) == ["human", "bot"]
    assert list(data["episode_ids"]) == [ids["human"], ids["bot"]]
    assert not data["terminations"].any()
    assert data["truncations"].sum() == 2 and data["truncations"][STEPS - 1]
    # The human held ArrowRight the whole time: action 5, the avatar's x grows then stays.
    assert set(data["actions"][:STEPS]) == {5}
    xs = data["observations"][: STEPS + 1, 0]
    assert xs[-1] > xs[0] and np.all(np.diff(xs) >= 0)
    assert data["scores"][1] == float(data["rewards"][STEPS:].sum())


def test_minari_export_loads_with_minari(
    recorded: tuple[sessionmaker[Session], dict[str, str], int], tmp_path: Path
) -> None:
    factory, ids, participant_id = recorded
    with factory() as session:
        demos = load_demos(session, select_episodes(session, "apple", sources=["human"]))
    out = tmp_path / "minari"
    dataset_id = export_minari(demos, out)
    assert dataset_id == "humanlike/apple-human-v0"
    assert "MINARI_DATASETS_PATH" not in os.environ
    os.environ["MINARI_DATASETS_PATH"] = str(out)
    try:
        dataset = minari.load_dataset(dataset_id)
        (episode,) = list(dataset.iterate_episodes())
        (metadata,) = list(dataset.storage.get_episode_metadata([0]))
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    assert (dataset.total_episodes, dataset.total_steps) == (1, STEPS)
    assert episode.observations.shape == (STEPS + 1, 8)
    assert episode.actions.shape == (STEPS,)
    assert not episode.terminations.any() and episode.truncations[-1]
    assert metadata["seed"] == 21
    assert metadata["humanlike_episode_id"] == ids["human"]
    assert (metadata["source"], metadata["participant_id"]) == ("human", participant_id)
    with pytest.raises(DemoError, match="exists"):
        export_minari(demos, out)


def test_a_selection_loads_as_the_demonstrations_a_trainer_takes(
    recorded: tuple[sessionmaker[Session], dict[str, str], int],
) -> None:
    factory, ids, participant_id = recorded
    with factory() as session:
        demos = load_demonstrations(session, select_episodes(session, "apple"))
        with pytest.raises(DemoError, match="no episode"):
            load_demonstrations(session, select_episodes(session, "gopher"))
    assert demos.game == "apple" and demos.episode_ids == [ids["human"], ids["bot"]]
    human, bot = demos
    assert (human.source, human.seed, bot.source, bot.seed) == ("human", 21, "bot", 22)
    assert human.metadata == {"status": "completed", "participant_id": participant_id, "fps": 30}
    assert bot.metadata["participant_id"] is None
    assert set(human.extras) == {"input_ids", "seen_seqs", "wall_times"}
    assert (human.extras["input_ids"] == 1).all() and len(human.extras["wall_times"]) == STEPS
    assert bot.score == float(bot.rewards.sum()) and demos.scores() == [human.score, bot.score]
    frames = demos.transitions()
    assert frames.observations.shape == (2 * STEPS, 8) and frames.actions.shape == (2 * STEPS,)


def test_bot_rollouts_made_in_process_export_too(tmp_path: Path) -> None:
    demos = record_bot(APPLE, "humanlike", num_episodes=1, seed=4)
    data = np.load(export_npz(demos, tmp_path / "bot.npz"))
    assert list(data["episode_lengths"]) == [STEPS] and list(data["sources"]) == ["bot"]
    assert not data["input_ids"].any() and np.isnan(data["wall_times"]).all()
    assert list(data["seeds"]) == [4] and data["scores"][0] == demos[0].score


def test_an_interrupted_episode_exports_one_step_less_and_ends_truncated(
    migrated_engine: Engine, tmp_path: Path
) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="dead", flush_interval_s=0.05)
    recorder.start()

    async def play_part() -> str:
        session = PlaySession(APPLE, human(["ArrowUp"]), recorder, seed=3)
        session.start()
        await asyncio.sleep(0.5)
        # Returning cancels the game loop, as a dying process would: no end is ever recorded.
        return session.episode_id

    episode_id = asyncio.run(play_part())
    recorder.stop()
    interrupt_orphaned_episodes(factory, "restarted")
    with factory() as session:
        (episode,) = select_episodes(session, "apple", statuses=["interrupted"])
        (demo,) = load_demos(session, [episode])
    assert episode.id == episode_id and episode.final_observation is None
    assert len(demo) == episode.steps - 1
    assert demo.observations.shape == (episode.steps, 8)
    assert demo.truncations[-1] and not demo.terminations.any()
    with pytest.raises(DemoError, match="no episode"):
        export_npz([], tmp_path / "empty.npz")


def test_experimenters_download_demos_and_strangers_cannot(
    recorded: tuple[sessionmaker[Session], dict[str, str], int],
    client: Any,
    experimenter_user: Account,
    login: Callable[[Any, Account], None],
) -> None:
    factory, ids, _ = recorded
    url = "/api/demos/export?game=apple&source=bot"
    assert client.get(url).status_code == 401
    login(client, experimenter_user)
    response = client.get(url + "&format=npz")
    assert response.status_code == 200, response.text
    assert response.headers["content-disposition"].endswith('.npz"')
    data = np.load(io.BytesIO(response.content))
    assert list(data["episode_ids"]) == [ids["bot"]]
    response = client.get(url + "&format=minari")
    assert response.status_code == 200, response.text
    names = zipfile.ZipFile(io.BytesIO(response.content)).namelist()
    assert any(name.startswith("humanlike/apple-bot-v0/") for name in names), names
    assert client.get(url + "&status=abandoned").json()["error"]["code"] == "no_demos"
    assert client.get("/api/demos/export?game=chess").status_code == 400
    with factory() as session:
        audits = session.scalars(select(AuditLog).where(AuditLog.action == "demos.export")).all()
    assert [audit.detail["format"] for audit in audits] == ["npz", "minari"]
