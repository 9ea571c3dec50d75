"""`humanlike bot record` plays a scripted bot through the play session and stores it as `bot`;
`humanlike export demos` then finds it under source bot only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import Engine, select

from app.cli import main
from app.db import make_session_factory
from app.models import Episode, EpisodeSource, EpisodeStatus
from app.settings import get_settings


@pytest.fixture
def configured(
    migrated_engine: Engine, db_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Engine:
    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", db_url)
    monkeypatch.setenv("HUMANLIKE_DATA_DIR", str(tmp_path / "data"))
    get_settings.cache_clear()
    return migrated_engine


def test_bot_record_stores_bot_episodes_never_taken_for_human(
    configured: Engine, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(["bot", "record", "--game", "apple", "--bot", "humanlike", "--episodes", "2"])
    assert status == 0
    assert "recorded 2 apple episodes of bot 'humanlike'" in capsys.readouterr().out
    with make_session_factory(configured)() as session:
        episodes = session.scalars(select(Episode).order_by(Episode.seed)).all()
    assert [episode.seed for episode in episodes] == [0, 1]
    for episode in episodes:
        assert (episode.source, episode.bot_name) == (EpisodeSource.BOT, "humanlike")
        assert episode.status == EpisodeStatus.COMPLETED and episode.steps == 900
        assert episode.participant_id is None and episode.score is not None

    human_out = tmp_path / "human.npz"
    assert main(["export", "demos", "--game", "apple", "--source", "human", "--format", "npz",
                 "--out", str(human_out)]) == 1  # fmt: skip
    assert "no episode matches" in capsys.readouterr().err
    assert not human_out.exists()

    bot_out = tmp_path / "bot.npz"
    assert main(["export", "demos", "--game", "apple", "--source", "bot", "--format", "npz",
                 "--out", str(bot_out)]) == 0  # fmt: skip
    data = np.load(bot_out)
    assert list(data["sources"]) == ["bot", "bot"]
    assert list(data["scores"]) == [episode.score for episode in episodes]


def test_an_unknown_bot_is_refused_naming_the_known_ones(
    configured: Engine, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bot", "record", "--game", "apple", "--bot", "nobody", "--episodes", "1"]) == 1
    assert "'humanlike'" in capsys.readouterr().err
