"""`humanlike bot record` plays a scripted bot through the play session and stores it as `bot`;
`humanlike export demos` then finds it under source bot only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import Engine, select

from app.cli import main
from app.db import make_session_factory
from app.models import Episode, EpisodeSource, EpisodeStatus, Step
from app.settings import get_settings
from tests.artifact_support import stored_path
from tests.console_support import add_untrained_policy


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


def test_a_trained_policy_records_as_source_policy_with_its_id(
    configured: Engine, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from agents.policy import load_policy

    policy_id = add_untrained_policy(configured, get_settings())

    command = ["bot", "record", "--game", "apple", "--policy-id", str(policy_id)]
    assert main([*command, "--episodes", "1", "--seed", "9"]) == 0
    assert "of policy 'untrained' (source policy)" in capsys.readouterr().out
    with make_session_factory(configured)() as session:
        (episode,) = session.scalars(select(Episode)).all()
        steps = session.scalars(select(Step).order_by(Step.index).limit(50)).all()
    assert (episode.source, episode.policy_id, episode.bot_name) == (
        EpisodeSource.POLICY,
        policy_id,
        None,
    )
    assert episode.status == EpisodeStatus.COMPLETED and episode.seed == 9
    loaded = load_policy(stored_path(get_settings(), "policies/untrained.pt"))
    for step in steps:
        observation = np.frombuffer(step.observation, dtype=episode.observation_dtype)
        assert step.action == int(loaded.act(observation))

    assert main(["bot", "record", "--game", "gopher", "--policy-id", str(policy_id)]) == 1
    assert "plays 'apple', not 'gopher'" in capsys.readouterr().err
